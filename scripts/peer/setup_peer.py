"""Build the CBFpy peer's environment, ``.peer-venv/`` (git-ignored).

    python scripts/peer/setup_peer.py          # or: make peer-venv

A virtual environment of its own, so that JAX never enters torchcbf's: CBFpy
0.1.0 with a CPU JAX and the QP solver it calls (qpax), pinned, from the
package registry. ``scripts/peer/cbfpy_peer.py`` runs in it; the benchmark's
peer section (``torchcbf/apps/benchmark/peer.py``) launches that script with
this environment's python. Re-running it rebuilds the environment from scratch.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

#: What the peer runs on; JAX and jaxlib move together (cbfpy 0.1.0 asks only
#: for ``jax`` and ``qpax``, unpinned).
PINS = (
    "cbfpy==0.1.0",
    "jax==0.10.2",
    "jaxlib==0.10.2",
    "qpax==0.1.4",
    "numpy==2.4.6",
)


def build(target: Path) -> Path:
    """Create ``target`` afresh with :data:`PINS`; return its python."""
    if target.exists():
        shutil.rmtree(target)
    venv.EnvBuilder(with_pip=True, clear=True).create(target)
    python = target / "bin" / "python"
    pip = [
        str(python),
        "-m",
        "pip",
        "install",
        "--quiet",
        "--disable-pip-version-check",
    ]
    subprocess.run([*pip, *PINS], check=True)
    subprocess.run(
        [
            str(python),
            "-c",
            "import cbfpy, jax, qpax; print('cbfpy peer ready:', jax.__version__)",
        ],
        check=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu", "JAX_ENABLE_X64": "1"},
    )
    return python


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--target",
        type=Path,
        default=ROOT / ".peer-venv",
        help="where to build the environment (default: .peer-venv at the repository root)",
    )
    args = parser.parse_args(argv)
    build(args.target)
    return 0


if __name__ == "__main__":
    sys.exit(main())
