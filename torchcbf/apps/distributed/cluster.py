"""Connecting to a Ray cluster, or starting one on this machine."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from torchcbf.errors import ConfigurationError

__all__ = ["LOCAL", "cluster", "require_ray"]

#: the ``--ray`` address that starts a cluster on this machine's CPUs
LOCAL = "local"


def require_ray():
    """The ``ray`` module, or a :class:`ConfigurationError` naming the extra.

    Example:
        >>> from torchcbf.apps.distributed import require_ray
        >>> require_ray().__name__  # doctest: +SKIP
        'ray'
    """
    try:
        import ray
    except ImportError as e:
        raise ConfigurationError(
            'the Ray backend needs ray: pip install -e ".[ray]"'
        ) from e
    return ray


def _runtime_env(ship_code: bool) -> dict:
    """What every worker gets besides the task arguments: one intra-op thread
    (each task is one CPU), and with ``ship_code`` this checkout's
    ``torchcbf`` source, so that remote workers run the driver's code (they
    still need torch, MuJoCo and the other dependencies installed)."""
    env: dict = {"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}}
    if ship_code:
        import torchcbf

        env["py_modules"] = [str(Path(torchcbf.__file__).parent)]
    return env


@contextmanager
def cluster(
    address: str | None,
    *,
    num_cpus: int | None = None,
    ship_code: bool = False,
) -> Iterator[object]:
    """Run a block connected to Ray; yields the ``ray`` module.

    Args:
        address: ``"local"``: start a cluster on this machine (``num_cpus``,
            default every core) and stop it afterwards; ``"auto"`` or
            ``"HOST:PORT"``: connect to a running cluster (``ray start
            --head``); ``None``: use the connection this process already has
            (a test's ``ray.init(num_cpus=2)``).
        num_cpus: CPUs of a local cluster.
        ship_code: ship this checkout's ``torchcbf`` to the workers
            (``runtime_env`` ``py_modules``), for a cluster whose nodes have the
            dependencies but not this version of the package.

    Raises:
        ConfigurationError: ray missing, ``address=None`` without a
            connection, or no cluster at ``address``.

    Example:
        >>> from torchcbf.apps.distributed import cluster
        >>> with cluster("local", num_cpus=2) as ray:  # doctest: +SKIP
        ...     ray.cluster_resources()["CPU"]
        2.0
    """
    ray = require_ray()
    if address is None:
        if not ray.is_initialized():
            raise ConfigurationError(
                "expected a Ray connection (ray.init) or an `address`"
            )
        yield ray
        return
    if ray.is_initialized():
        raise ConfigurationError("this process is already connected to Ray")
    env = _runtime_env(ship_code)
    if address == LOCAL:
        ray.init(
            num_cpus=num_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            runtime_env=env,
        )
    else:
        try:
            ray.init(address=address, runtime_env=env)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise ConfigurationError(
                f"cannot connect to the Ray cluster at `--ray` {address!r} "
                f"(start one with `ray start --head`, or use --ray local): {e}"
            ) from e
    try:
        yield ray
    finally:
        ray.shutdown()
