"""Fixtures shared by every test directory.

Shared test code reaches the tests as fixtures: ``assert_close``,
``pick_feasible_infeasible`` and ``tol`` (implemented in tests/helpers.py) and
``toys``, the toy systems, stub GPs and Panda set-up of
tests/barriers/barrier_toys.py. Code used by one directory only stays a
module next to its tests (tests/qp/problems.py, tests/methods/method_cases.py).
"""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch


def _load(name: str, relative: str):
    """A module of shared test code, loaded from its file (no ``sys.path``
    entry: the tests reach it through the fixtures below)."""
    spec = importlib.util.spec_from_file_location(
        name, Path(__file__).parent / relative
    )
    module = importlib.util.module_from_spec(spec)
    # registered under its name: dynamo (compile/export tests) and pickling
    # look a function's module up in sys.modules
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


helpers = _load("torchcbf_test_helpers", "helpers.py")
barrier_toys = _load("torchcbf_test_barrier_toys", "barriers/barrier_toys.py")


@pytest.fixture
def seed():
    torch.manual_seed(0)
    return 0


@pytest.fixture(scope="session")
def assert_close():
    """:func:`helpers.assert_close`: ``max |actual - expected| <= tol`` with
    the named tolerances of :data:`helpers.TOL`."""
    return helpers.assert_close


@pytest.fixture(scope="session")
def tol():
    """The named tolerances (``"exact"``, ``"tight"``, ``"fd"``, ``"qp"``)."""
    return dict(helpers.TOL)


@pytest.fixture(scope="session")
def pick_feasible_infeasible():
    """:func:`helpers.pick_feasible_infeasible`: indices of feasible, then
    infeasible, states under a filter."""
    return helpers.pick_feasible_infeasible


@pytest.fixture(scope="session")
def toys():
    """The toy systems (``Integrator1D``, ``DoubleIntegrator2D``), stub GPs
    (``StubGP``, ``stub_mean``, ``PandaGP``) and Panda set-up
    (``random_panda_states``, ``panda_barriers``, ``PANDA_ETA``)."""
    return barrier_toys
