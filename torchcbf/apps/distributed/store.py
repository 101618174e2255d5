"""Finished batches on disk, one file per batch key: written as each task
finishes, so an interrupted run keeps them; a rerun can resume from them."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from torchcbf.apps.evaluation.batches import Batch

__all__ = ["BatchStore", "fingerprint"]


def fingerprint(study_settings: dict, gps: list[dict], specs: list[dict]) -> str:
    """What a batch's numbers depend on: the settings (but the run's own
    ``dt`` / ``stepper`` / ``workers`` / ``ray`` entries), the groups' GPs and
    the methods, and this package's version."""
    from torchcbf import __version__

    settings = {
        k: v
        for k, v in study_settings.items()
        if k not in ("dt", "stepper", "workers", "ray")
    }
    keep = ("seed", "disturbance_scale", "eta_bar", "rkhs_bound", "transitions")
    blob = json.dumps(
        {
            "version": __version__,
            "settings": settings,
            "gps": [{k: g[k] for k in keep} for g in gps],
            "specs": specs,
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class BatchStore:
    """The finished batches of one evaluation, by key.

    A result ``put`` for a key replaces the one before it (a retried or
    resumed batch is never counted twice), in memory and in ``directory``
    (``<batch name>.json``, written through a temporary file).

    Example:
        >>> import tempfile
        >>> from torchcbf.apps.evaluation.batches import Batch
        >>> from torchcbf.apps.distributed import BatchStore
        >>> d = tempfile.mkdtemp()
        >>> store = BatchStore(d, fingerprint="abc")
        >>> b = Batch(method=0, group=1, chunk=0, start=4, stop=8)
        >>> store.put(b, {"start": 4, "stop": 8, "try": 1})
        >>> store.put(b, {"start": 4, "stop": 8, "try": 2})  # the retry replaces it
        >>> len(store.parts(0)), store.parts(0)[0]["try"]
        (1, 2)
        >>> sorted(BatchStore(d, fingerprint="abc").load())  # a rerun finds it
        [(0, 1, 0)]
        >>> BatchStore(d, fingerprint="other").load()  # other settings: not used
        {}
    """

    def __init__(self, directory: str | Path, *, fingerprint: str) -> None:
        self.directory = Path(directory)
        self.fingerprint = fingerprint
        self._parts: dict[tuple, dict] = {}

    def put(self, batch: Batch, part: dict) -> None:
        self._parts[batch.key] = part
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"{batch.name}.json"
        tmp = path.with_suffix(".json.tmp")
        record = {"fingerprint": self.fingerprint, "key": list(batch.key), "part": part}
        tmp.write_text(json.dumps(record))
        os.replace(tmp, path)

    def load(self) -> dict[tuple, dict]:
        """The batches on disk saved under this fingerprint (now held)."""
        if self.directory.is_dir():
            for path in sorted(self.directory.glob("*.json")):
                try:
                    record = json.loads(path.read_text())
                except (OSError, ValueError):
                    continue
                if record.get("fingerprint") == self.fingerprint:
                    self._parts[tuple(record["key"])] = record["part"]
        return dict(self._parts)

    def has(self, batch: Batch) -> bool:
        return batch.key in self._parts

    def parts(self, method: int) -> list[dict]:
        """Method ``method``'s finished batches."""
        return [p for k, p in self._parts.items() if k[0] == method]
