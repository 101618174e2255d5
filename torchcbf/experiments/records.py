"""The results JSON of a long run: written atomically, and whatever happens,
with the run's status and wall time."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["recorded_run", "write_json"]


def write_json(path: Path, result: dict) -> None:
    """Write ``result`` to ``path`` through a temporary file, so that a reader
    (or an interrupted run) never sees half a file."""
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, path)


@contextmanager
def recorded_run(path: Path, result: dict, start: float) -> Iterator[dict]:
    """Run the body; ``result["status"]`` becomes ``"complete"``,
    ``"interrupted"`` on Ctrl-C or ``"failed"`` (with ``result["error"]``) on
    an error (both re-raised), and ``result`` is written to ``path`` with
    ``result["timings"]["total_seconds"]`` since ``start`` in every case, so
    a run that stopped keeps what it finished."""
    try:
        yield result
        result["status"] = "complete"
    except KeyboardInterrupt:
        result["status"] = "interrupted"
        raise
    except Exception as e:
        result["status"] = "failed"
        result["error"] = f"{type(e).__name__}: {e}"
        raise
    finally:
        result["timings"]["total_seconds"] = time.perf_counter() - start
        write_json(path, result)
