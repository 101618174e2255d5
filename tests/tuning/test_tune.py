"""``run_tuning`` in its quick form: interrupted, resumed, finished; a
checkpoint of other GP data refused."""

from __future__ import annotations

import json
import time

import pytest
import torch

from torchcbf.errors import ConfigurationError
from torchcbf.tuning import load_parameters, save_parameters
from torchcbf.tuning.tune import QUICK, TuneSettings, run_tuning


class _Stop(KeyboardInterrupt):
    pass


@pytest.mark.slow  # about 1.5 min on 2 cores (GP collection and fit, twice)
def test_quick_tune_interrupt_resume_and_outputs(tmp_path):
    def stop(i, record):
        if i == 0:
            raise _Stop

    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        run_tuning(tmp_path, QUICK, progress=False, on_iteration=stop)
    first = time.perf_counter() - t0
    result = json.loads((tmp_path / "tune.json").read_text())
    assert result["status"] == "interrupted"
    assert len(result["log"]) == 1
    params, blob = load_parameters(
        tmp_path / "checkpoint.pt", fingerprint=result["gp_fingerprint"]
    )
    assert blob["meta"]["iteration"] == 0 and blob["optimizer"]["state"]
    assert not (tmp_path / "tuned.pt").exists()

    result = run_tuning(tmp_path, QUICK, progress=False, resume=True)
    assert result["status"] == "complete"
    assert [r["iteration"] for r in result["log"]] == list(range(QUICK.iterations))
    losses = [r["loss"] for r in result["log"]]
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] < losses[0]  # Adam lowers the rollout loss
    for name in ("tuned.pt", "tune.json", "epsilon.png", "loss.png"):
        assert (tmp_path / name).stat().st_size > 0
    tuned, _ = load_parameters(
        tmp_path / "tuned.pt", fingerprint=result["gp_fingerprint"]
    )
    assert result["tuned"]["gains"] == pytest.approx(tuned.gains, rel=1e-12)
    assert result["timings"]["total_seconds"] > 0
    # wall time is recorded, not asserted (a shared machine makes it noisy)
    assert first > 0

    # resuming the finished run is refused, its files kept as they are
    before = {n: (tmp_path / n).read_bytes() for n in ("tuned.pt", "tune.json")}
    with pytest.raises(ConfigurationError, match="nothing to resume"):
        run_tuning(tmp_path, QUICK, progress=False, resume=True)
    assert {n: (tmp_path / n).read_bytes() for n in before} == before

    # a checkpoint made on other GP data is refused on resume
    save_parameters(tmp_path / "checkpoint.pt", params, fingerprint="0123456789abcdef")
    with pytest.raises(ConfigurationError, match="fingerprint '0123456789abcdef'"):
        run_tuning(tmp_path, QUICK, progress=False, resume=True)


def test_settings_are_checked():
    with pytest.raises(ConfigurationError, match="iterations"):
        TuneSettings(iterations=0)
    with pytest.raises(ConfigurationError, match="dt"):
        TuneSettings(dt=-1.0)
    with pytest.raises(ConfigurationError, match="gp_seeds"):
        TuneSettings(gp_seeds=5, scenarios=4)
