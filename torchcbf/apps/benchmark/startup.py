"""Section 0: start-up, the wall time of fresh processes (``import torchcbf``,
the first use of the filter, ``torchcbf --help``) and the heavy modules they
import."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from torchcbf.apps.benchmark.sizes import BenchmarkSizes

__all__ = ["HEAVY_MODULES", "section_startup"]

# Imports that take seconds and that neither ``import torchcbf``, printing help
# nor the eager filter needs (compile/export and the Panda's kinematic chain do).
HEAVY_MODULES = ("torch._dynamo", "pytorch_kinematics")

# Run in a fresh interpreter: ``code``, then one JSON line naming the heavy
# modules it imported.
_MODULES_PROBE = (
    "import json, sys\n{code}\n"
    f"print(json.dumps([m for m in {HEAVY_MODULES!r} if m in sys.modules]))"
)


def _help_command() -> tuple[list[str], str]:
    """The ``torchcbf`` entry point next to this interpreter (as a user runs it),
    else the module it calls; and how to name it in the results (no paths)."""
    script = Path(sys.executable).with_name("torchcbf")
    if script.is_file():
        return [str(script), "--help"], "torchcbf --help"
    module = [sys.executable, "-m", "torchcbf.cli", "--help"]
    return module, "python -m torchcbf.cli --help"


def _process_wall(argv: list[str], n: int) -> dict:
    """Wall seconds of ``n`` fresh processes of ``argv`` (each must succeed)."""
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        done = subprocess.run(argv, capture_output=True, text=True, check=False)
        times.append(time.perf_counter() - t0)
        if done.returncode != 0:
            raise RuntimeError(
                f"start-up row {argv[1:]!r} exited {done.returncode}: {done.stderr}"
            )
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "n": n,
    }


def _heavy_imports(code: str) -> list[str]:
    """The :data:`HEAVY_MODULES` that a fresh interpreter running ``code`` imports."""
    probe = _MODULES_PROBE.format(code=code)
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def section_startup(sizes: BenchmarkSizes, log) -> dict:
    """Wall time of fresh processes: the interpreter alone, ``import torchcbf``,
    the first use of the filter (which imports torch) and ``torchcbf --help``."""
    n = sizes.startup_repeats
    py = sys.executable
    help_argv, help_name = _help_command()
    rows = {
        "python": ([py, "-c", "pass"], "python -c pass"),
        "import_torchcbf": ([py, "-c", "import torchcbf"], "import torchcbf"),
        "import_filter": (
            [py, "-c", "import torchcbf; torchcbf.SafetyFilter"],
            "import torchcbf; torchcbf.SafetyFilter",
        ),
        "help": (help_argv, help_name),
    }
    out: dict = {"what": "wall seconds of a fresh process (median of n)"}
    for key, (argv, name) in rows.items():
        log(f"start-up: {name}")
        out[key] = {"command": name, **_process_wall(argv, n)}
    out["heavy_modules_imported"] = {
        "import torchcbf": _heavy_imports("import torchcbf"),
        "import torchcbf; torchcbf.SafetyFilter": _heavy_imports(
            "import torchcbf; torchcbf.SafetyFilter"
        ),
    }
    return out
