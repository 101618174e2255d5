"""``method_from_name`` (torchcbf/methods/names.py): every name builds its
class with the options passed, and passes the shared method case."""

from __future__ import annotations

import pytest
from method_cases import F64, ConstraintMethodCases, PlanarGP, disc

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf.classk import Linear
from torchcbf.errors import ConfigurationError

CLASSES = {
    "hocbf": tm.HOCBF,
    "gp-hocbf": tm.GPHOCBF,
    "gp-rhocbf": tm.GPRHOCBF,
    "issf-hocbf": tm.ISSfHOCBF,
    "gp-p-hocbf": tm.GPPHOCBF,
}


def _build(name, toys, dtype=F64, h=disc, **kw):
    kw = {
        "alphas": (Linear(1.0, learnable=True), 2.0),
        "eta_bar": 0.3,
        "epsilon": tb.ExpEpsilon(1.0, 1.0, learnable=True),
    } | kw
    return tm.method_from_name(
        name, h, toys.DoubleIntegrator2D(), PlanarGP(dtype), **kw
    )


class TestMethodFromName(ConstraintMethodCases):
    # the classes built here are gradchecked, compiled and exported in their
    # own modules (test_hocbf, test_robust, test_gp_p_hocbf)
    gradcheck = False
    fast_paths = False

    @pytest.fixture(params=tm.METHOD_NAMES)
    def make(self, request, toys):
        def make(dtype=F64, h=disc):
            return _build(request.param, toys, dtype, h)

        return make


def test_names_list_every_class():
    assert set(tm.METHOD_NAMES) == set(CLASSES)
    assert all(CLASSES[name].name == name for name in tm.METHOD_NAMES)


@pytest.mark.parametrize("name", tm.METHOD_NAMES)
def test_each_name_builds_its_class_with_the_options(name, toys):
    m = _build(name, toys, validate=False, chain="generic")
    assert type(m) is CLASSES[name] and m.name == name
    assert m.validate is False and m.chain_path == "generic"
    assert m.relative_degree == 2
    # the spelling is forgiving: case and underscores
    alias = _build(name.upper().replace("-", "_"), toys)
    assert type(alias) is CLASSES[name]
    if name == "gp-p-hocbf":
        assert m.shrink_order == 1
        assert _build(name, toys, shrink_order=0).shrink_order == 0
    if name in ("issf-hocbf", "gp-p-hocbf"):
        assert isinstance(m.epsilon, tb.ExpEpsilon)
    if m.uses_gp:
        assert isinstance(m.gp, PlanarGP)


def test_missing_gp_or_eta_bar(toys):
    sys = toys.DoubleIntegrator2D()
    tm.method_from_name("hocbf", disc, sys, alphas=(1.0, 2.0))  # needs neither
    for name in tm.METHOD_NAMES[1:]:
        with pytest.raises(ConfigurationError, match="needs `gp`"):
            tm.method_from_name(name, disc, sys, alphas=(1.0, 2.0))
    gp = PlanarGP()
    for name in ("gp-hocbf", "issf-hocbf"):  # η̄ optional
        tm.method_from_name(name, disc, sys, gp, alphas=(1.0, 2.0))
    for name in ("gp-rhocbf", "gp-p-hocbf"):
        with pytest.raises(ConfigurationError, match="needs `eta_bar`"):
            tm.method_from_name(name, disc, sys, gp, alphas=(1.0, 2.0))
    with pytest.raises(ConfigurationError, match="unknown constraint method"):
        tm.method_from_name("cbf", disc, sys, gp, alphas=(1.0, 2.0))
