"""Tuned parameters: save → load → the same commands; bad files refused."""

from __future__ import annotations

import math

import pytest
import torch

from torchcbf.errors import ConfigurationError, NonFiniteError
from torchcbf.experiments.config import FrankaScenario
from torchcbf.robots import Panda
from torchcbf.tuning import (
    TunedParameters,
    gp_fingerprint,
    load_parameters,
    save_parameters,
)


class _GP:
    def mean(self, x):
        return 0.1 * torch.sin(x[..., 7:] + x[..., :7])


def _commands(params, panda, x, center):
    filt = params.safety_filter(panda, center, 0.02, _GP(), 2.0, panda.torque_limits)
    u_nom = panda.bias(x[:, :7], x[:, 7:]) + 5.0 * torch.ones(
        x.shape[0], 7, dtype=x.dtype
    )
    with torch.no_grad():
        u, info = filt(x, u_nom)
    return u, info


@pytest.mark.parametrize("kind", ["sigmoid", "bounded-exp"])
def test_save_load_gives_the_same_commands(tmp_path, kind):
    panda = Panda()
    cfg = FrankaScenario()
    q = torch.tensor(cfg.q0, dtype=torch.float64) + 0.05 * torch.randn(
        6, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    x = torch.cat([q, 0.3 * torch.ones(6, 7, dtype=torch.float64)], -1)
    center = panda.ee_position(q) + torch.tensor([0.06, 0.0, 0.0], dtype=torch.float64)
    params = TunedParameters(kind)
    with torch.no_grad():  # move away from the start so a load can't pass by luck
        for p in params.parameters():
            p.add_(
                0.1
                * torch.randn(
                    p.shape, dtype=p.dtype, generator=torch.Generator().manual_seed(3)
                )
            )
    u0, info = _commands(params, panda, x, center)
    assert bool(info.active.any())  # the row shapes the command
    path = save_parameters(tmp_path / "tuned.pt", params, fingerprint="abc")
    loaded, blob = load_parameters(path, fingerprint="abc")
    u1, _ = _commands(loaded, panda, x, center)
    assert float((u1 - u0).abs().max()) <= 1e-12
    assert blob["gp_fingerprint"] == "abc"


def test_file_of_another_method_is_refused(tmp_path):
    p = tmp_path / "other.pt"
    torch.save({"method": "gp-rhocbf", "state_dict": {}}, p)
    with pytest.raises(ConfigurationError, match="holds method 'gp-rhocbf'"):
        load_parameters(p)
    torch.save([1, 2], p)
    with pytest.raises(ConfigurationError, match="expected 'gp-p-hocbf-tuned'"):
        load_parameters(p)
    p.write_text("not a torch file")
    with pytest.raises(ConfigurationError, match="cannot read"):
        load_parameters(p)


def test_file_of_another_kind_or_shape_is_refused(tmp_path):
    path = save_parameters(
        tmp_path / "t.pt", TunedParameters("sigmoid"), fingerprint=None
    )
    blob = torch.load(path, weights_only=True)
    blob["state_dict"]["epsilon.log_amplitudes"] = torch.zeros(5, dtype=torch.float64)
    torch.save(blob, path)
    with pytest.raises(
        ConfigurationError,
        match=r"`epsilon.log_amplitudes` has shape \(5,\); expected \(27,\)",
    ):
        load_parameters(path)
    blob["config"] = {"epsilon_kind": "bounded-exp"}
    torch.save(blob, path)
    with pytest.raises(ConfigurationError, match="missing .*lam_raw"):
        load_parameters(path)
    blob["config"] = {"epsilon_kind": "spline"}
    torch.save(blob, path)
    with pytest.raises(ConfigurationError, match="epsilon kind 'spline'"):
        load_parameters(path)


def test_non_finite_parameter_is_refused(tmp_path):
    params = TunedParameters("bounded-exp")
    with torch.no_grad():
        params.alphas[1].log_k.fill_(math.nan)
    path = save_parameters(tmp_path / "t.pt", params, fingerprint=None)
    with pytest.raises(NonFiniteError, match=r"alphas\[1\]\.log_k"):
        load_parameters(path)


def test_checkpoint_of_another_gp_is_refused(tmp_path):
    x = torch.randn(
        20, 14, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    from torchcbf import DisturbanceGP

    gp1 = DisturbanceGP(
        x, 0.1 * x[:, :7], lengthscale=1.0, noise_bound=0.02, rkhs_bound=5.0
    )
    gp2 = DisturbanceGP(
        x, 0.2 * x[:, :7], lengthscale=1.0, noise_bound=0.02, rkhs_bound=5.0
    )
    f1, f2 = gp_fingerprint([(gp1, 1.0)]), gp_fingerprint([(gp2, 1.0)])
    assert f1 != f2 and f1 == gp_fingerprint([(gp1, 1.0)])
    assert gp_fingerprint([(gp1, 1.0)]) != gp_fingerprint([(gp1, 1.5)])
    path = save_parameters(tmp_path / "c.pt", TunedParameters(), fingerprint=f1)
    load_parameters(path, fingerprint=f1)
    with pytest.raises(
        ConfigurationError, match=f"fingerprint '{f1}', not this GP's '{f2}'"
    ):
        load_parameters(path, fingerprint=f2)


def test_bad_settings_are_refused():
    with pytest.raises(ConfigurationError, match="epsilon_kind"):
        TunedParameters("spline")
    with pytest.raises(ConfigurationError, match="gains"):
        TunedParameters(gains=(1.0, 2.0, 3.0))


def test_evaluate_method_needs_a_good_params_file(tmp_path):
    from torchcbf.apps.evaluation import method_specs as _method_specs
    from torchcbf.tuning.params import TunedMethodSpec

    with pytest.raises(ConfigurationError, match=r"needs `params`.*--params"):
        _method_specs("gp-rhocbf,gp-p-hocbf-tuned")
    bad = tmp_path / "bad.pt"
    torch.save({"method": "gp-rhocbf"}, bad)
    with pytest.raises(ConfigurationError, match="holds method 'gp-rhocbf'"):
        _method_specs("gp-p-hocbf-tuned", bad)
    good = save_parameters(tmp_path / "tuned.pt", TunedParameters(), fingerprint=None)
    (spec,) = _method_specs("gp-p-hocbf-tuned", good)
    assert isinstance(spec, TunedMethodSpec) and spec.params == str(good)


def test_a_malformed_configuration_or_state_is_refused(tmp_path):
    path = save_parameters(
        tmp_path / "t.pt", TunedParameters("sigmoid"), fingerprint=None
    )
    blob = torch.load(path, weights_only=True)
    bad = {**blob, "config": {**blob["config"], "foo": 1}}
    torch.save(bad, path)
    with pytest.raises(ConfigurationError, match="does not fit TunedParameters"):
        load_parameters(path)
    key = next(iter(blob["state_dict"]))
    bad = {**blob, "state_dict": {**blob["state_dict"], key: [1.0, 2.0]}}
    torch.save(bad, path)
    with pytest.raises(ConfigurationError, match="not a dict of tensors"):
        load_parameters(path)
