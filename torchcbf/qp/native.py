"""The many-row QP's active-set loop as a compiled CPU op.

``active_set.cpp`` (next to this file) is the loop of
:mod:`torchcbf.qp.many_rows`, step for step, with each element iterating on
its own until it is done: no masked rounds over the whole batch, no copies of
its state. It registers ``torch.ops.torchcbf.active_set``, which eager code,
``torch.compile`` and AOTInductor libraries call alike (a library reaches it
through torch's dispatcher, so this module must have loaded it in the process
that runs the library: :func:`load` does, and the export and compile entry
points call it).

It is compiled at its first use on a machine (with the C++ compiler that
``torch.compile`` needs too; about 10 s on a 2-core AMD EPYC) into a cache
directory (:func:`_cache_dir`), keyed by the source, torch's version, the
compiler and the flags, and loaded from there afterwards.
Where it cannot be built, the torch loop of :mod:`~torchcbf.qp.many_rows`
answers instead (the same method, slower at large batches) and a
:class:`~torchcbf.errors.FallbackWarning` says why, once per process;
:func:`status` says which loop runs. This module is the one place that
choice is made.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch

from torchcbf.errors import FallbackWarning

__all__ = ["active_set_op", "is_op", "load", "status"]

SOURCE = Path(__file__).with_name("active_set.cpp")
#: Optimisation flags of the build (part of the cache key).
FLAGS = ("-O3", "-std=c++17", "-fPIC", "-shared", "-fopenmp")

#: The op's name (in an exported library's list of external calls).
OP_NAME = "torchcbf::active_set"

# what load() found: the op, or why there is none
_loaded: dict = {"op": None, "error": None}


def _cache_dir() -> Path:
    """``$TORCHCBF_NATIVE_CACHE``, else ``torchcbf_native`` in inductor's
    cache directory (``$TORCHINDUCTOR_CACHE_DIR``, default
    ``/tmp/torchinductor_<user>``): next to the compiled code of exports,
    so that an empty inductor cache is a cold start for both."""
    env = os.environ.get("TORCHCBF_NATIVE_CACHE")
    if env:
        return Path(env)
    inductor = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if not inductor:
        from torch._inductor.runtime.cache_dir_utils import (  # noqa: PLC0415
            default_cache_dir,
        )

        inductor = default_cache_dir()
    return Path(inductor) / "torchcbf_native"


def _command(target: Path) -> list[str]:
    from torch.utils import cpp_extension  # noqa: PLC0415 (only when building)

    compiler = shlex.split(os.environ.get("CXX", "c++"))
    abi = f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}"
    includes = [f"-isystem{p}" for p in cpp_extension.include_paths()]
    libs = cpp_extension.library_paths()
    links = [f"-L{p}" for p in libs] + [f"-Wl,-rpath,{p}" for p in libs]
    return [
        *compiler,
        *FLAGS,
        abi,
        *includes,
        str(SOURCE),
        "-o",
        str(target),
        *links,
        "-lc10",
        "-ltorch_cpu",
    ]


def _library_path() -> Path:
    """Where the build of this source, torch and flags lives."""
    key = hashlib.sha256()
    key.update(SOURCE.read_bytes())
    key.update(torch.__version__.encode())
    key.update(" ".join(FLAGS).encode())
    key.update(os.environ.get("CXX", "c++").encode())
    return _cache_dir() / f"active_set_{key.hexdigest()[:16]}.so"


def _build(target: Path) -> None:
    """Compile the op into ``target`` (written whole, then renamed, so that
    processes building at once never load a partial file)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        partial = Path(tmp) / target.name
        done = subprocess.run(_command(partial), capture_output=True, text=True)
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise RuntimeError(f"the C++ build failed ({last})")
        os.replace(partial, target)


def load():
    """Build (first use on a machine) and load the op; the op, or ``None``
    where it cannot be (a :class:`FallbackWarning` says why, once)."""
    if _loaded["op"] is not None or _loaded["error"] is not None:
        return _loaded["op"]
    try:
        path = _library_path()
        if not path.is_file():
            _build(path)
        torch.ops.load_library(str(path))
        op = torch.ops.torchcbf.active_set
        torch.library.register_fake("torchcbf::active_set")(_fake)
    except (OSError, RuntimeError, subprocess.SubprocessError) as e:
        _loaded["error"] = str(e)
        warnings.warn(
            f"torchcbf's compiled active-set loop is unavailable ({e}); the "
            f"many-row QP runs its torch loop instead (the same answers, "
            f"slower at large batches)",
            FallbackWarning,
            stacklevel=2,
        )
        return None
    _loaded["op"] = op
    return op


def _fake(z_nom, A, b, lb, ub, tol, skip, q_rows, slots, rounds, every, indep, ratio):
    """The op's outputs' shapes and dtypes, for tracing."""
    N, n = z_nom.shape
    wide = z_nom.new_empty(N, slots)
    flag = z_nom.new_empty(N, dtype=torch.bool)
    return (
        z_nom.new_empty(N, n),
        z_nom.new_empty(N, slots, dtype=torch.long),
        z_nom.new_empty(N, slots, dtype=torch.bool),
        wide,
        z_nom.new_empty(N, dtype=torch.long),
        flag,
        flag.clone(),
        flag.clone(),
        wide.clone(),
    )


def active_set_op(like: torch.Tensor):
    """The op for tensors like ``like``, or ``None`` (the torch loop):
    tensors off the CPU, or an op that could not be built. Inside a trace
    it is never built (only read: :func:`load` runs before tracing)."""
    if like.device.type != "cpu":
        return None
    if torch.compiler.is_compiling():
        return _loaded["op"]
    return load()


def is_op(target) -> bool:
    """Whether a graph node's ``target`` is this op."""
    return str(target).startswith("torchcbf.active_set")


def status() -> str:
    """``"compiled"`` (the op is loaded), ``"torch loop"`` (with the reason)
    or ``"not loaded yet"``."""
    if _loaded["op"] is not None:
        return "compiled"
    if _loaded["error"] is not None:
        return f"torch loop ({_loaded['error']})"
    return "not loaded yet"
