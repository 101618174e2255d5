"""The benchmark's cell section: 42 rows, and its JSON (the run is slow)."""

from __future__ import annotations

import pytest
import torch

import torchcbf as tc
from torchcbf.apps.benchmark.cell import cell_filter, cell_robot, section_cell
from torchcbf.apps.benchmark.panda import panda_gp
from torchcbf.apps.benchmark.sizes import BenchmarkSizes


def test_the_cell_has_the_issue_s_42_rows():
    gp = panda_gp(tc.robots.Panda(), 20, torch.Generator().manual_seed(0))
    filt = cell_filter(cell_robot(), gp)
    method = filt.constraint_modules[0]
    assert method.num_rows == 7 * 4 + 14 and filt.step_compilable()
    assert (
        method.row_names[0].endswith("|ball") and method.row_names[-1] == "q6_min"
    )  # joints 0 … 6


@pytest.mark.slow
def test_section_records_eager_rows_and_the_closed_loop():
    sizes = BenchmarkSizes(
        filter_steps=5,
        filter_batches=(8,),
        sim_envs=(2,),
        sim_horizon=0.005,
        repeats=2,
        min_repeats=1,
        budget_s=0.1,
        exported=False,
        compiled=False,
    )
    gen = torch.Generator().manual_seed(1)
    ctx = {"gp": panda_gp(tc.robots.Panda(), 20, gen)}
    out = section_cell(sizes, ctx, gen, lambda msg: None)
    assert out["config"]["rows"] == 42 and out["feasible_fraction"] == 1.0
    assert out["eager"]["B1"]["n"] == 5
    assert out["eager"]["batched"]["8"]["states_per_s"] > 0
    assert out["closed_loop"]["2"]["n_steps"] == 5


def test_only_runs_the_named_sections_and_refuses_unknown_names():
    from torchcbf.apps.benchmark.run import SECTION_NAMES, check_sections
    from torchcbf.cli import build_parser
    from torchcbf.errors import ConfigurationError

    assert check_sections(["cell", "gp"]) == ("cell", "gp")
    with pytest.raises(ConfigurationError, match="unknown benchmark section.*cel"):
        check_sections(["cel"])
    bench = build_parser()._subparsers._group_actions[0].choices["benchmark"]
    only = next(a for a in bench._actions if a.dest == "only")
    for name in SECTION_NAMES:  # the help lists every section
        assert name in only.help
