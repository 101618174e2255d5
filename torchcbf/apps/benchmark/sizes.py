"""The problem sizes and repeat counts of one benchmark run."""

from __future__ import annotations

from dataclasses import dataclass, replace

from torchcbf.errors import ConfigurationError

__all__ = ["BenchmarkSizes"]


@dataclass(frozen=True)
class BenchmarkSizes:
    """Problem sizes and repeat counts of one benchmark run.

    Attributes:
        filter_steps: B = 1 filter steps timed (median and p99).
        filter_batches: batch sizes of the batched Panda filter.
        qp_batches: batch sizes of the QP backend comparison.
        sim_envs: numbers of MuJoCo environments of the closed loop.
        sim_horizon: simulated seconds per closed-loop run (the real-time
            section's batched loop too).
        realtime_horizon: simulated seconds of the real-time section's
            ``N = 1`` loop (at 1 kHz).
        gp_queries: query-point counts of the GP comparison.
        peer_batches: batch sizes of the peer problem (1 is timed per state).
        gp_points: ``M``, the GP's data size.
        repeats: most repeats of one batched timing.
        min_repeats: fewest repeats of one batched timing.
        budget_s: wall seconds one batched timing aims at (bounded by the repeats).
        warmup: untimed calls before each timing.
        seed: seed of every random draw.
        compiled: also time ``filter.compile()`` / ``panda.compile()``.
        exported: also time ``filter.export()`` (AOTInductor, one per shape).
        export_chunk: the chunked exported rows use ``export(chunk=...)`` for
            batches above it (and divisible by it).
        startup_repeats: fresh interpreters timed per start-up row.

    Example:
        >>> from torchcbf.apps.benchmark.sizes import BenchmarkSizes
        >>> sizes = BenchmarkSizes(peer_batches=(1, 64))
        >>> sizes.filter_steps, sizes.peer_batches, sizes.compiled
        (1000, (1, 64), True)
        >>> quick = sizes.quick()  # the ``--quick`` run
        >>> quick.filter_steps, quick.sim_envs, quick.qp_batches, quick.compiled
        (200, (1, 16), (1, 256), False)
        >>> BenchmarkSizes(repeats=0)
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: expected `repeats` >= 1
    """

    filter_steps: int = 1000
    filter_batches: tuple[int, ...] = (64, 1024, 4096)
    qp_batches: tuple[int, ...] = (1, 256, 4096)
    sim_envs: tuple[int, ...] = (1, 16, 256)
    sim_horizon: float = 0.2
    realtime_horizon: float = 2.0
    gp_queries: tuple[int, ...] = (1, 256, 4096)
    peer_batches: tuple[int, ...] = (1, 64, 1024, 4096)
    gp_points: int = 400
    repeats: int = 50
    min_repeats: int = 3
    budget_s: float = 1.0
    warmup: int = 2
    seed: int = 0
    compiled: bool = True
    exported: bool = True
    export_chunk: int = 1024
    startup_repeats: int = 5

    def __post_init__(self) -> None:
        for name in (
            "filter_steps",
            "gp_points",
            "repeats",
            "min_repeats",
            "export_chunk",
            "startup_repeats",
        ):
            if getattr(self, name) < 1:
                raise ConfigurationError(f"expected `{name}` >= 1")
        for name in (
            "filter_batches",
            "qp_batches",
            "sim_envs",
            "gp_queries",
            "peer_batches",
        ):
            if any(int(b) < 1 for b in getattr(self, name)):
                raise ConfigurationError(f"expected every entry of `{name}` >= 1")
        if not self.sim_horizon > 0 or not self.budget_s > 0:
            raise ConfigurationError("expected `sim_horizon` and `budget_s` > 0")
        if not self.realtime_horizon > 0:
            raise ConfigurationError("expected `realtime_horizon` > 0")

    def quick(self) -> BenchmarkSizes:
        """Fewer steps, a shorter closed loop without N = 256, no QP batch above
        256 (qpth takes seconds there), less repetition, no torch.compile or
        export."""
        return replace(
            self,
            filter_steps=200,
            sim_envs=tuple(n for n in self.sim_envs if n <= 16),
            sim_horizon=0.05,
            realtime_horizon=min(self.realtime_horizon, 0.1),
            qp_batches=tuple(b for b in self.qp_batches if b <= 256),
            repeats=10,
            budget_s=0.3,
            startup_repeats=min(self.startup_repeats, 3),
            compiled=False,
            exported=False,
        )
