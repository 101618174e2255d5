"""Fixtures shared by every test directory.

Shared test code reaches the tests as fixtures: ``assert_close``,
``pick_feasible_infeasible`` and ``tol`` (implemented in tests/helpers.py) and
``toys``, the toy systems, stub GPs and Panda set-up of
tests/barriers/barrier_toys.py. Code used by one directory only stays a
module next to its tests (tests/qp/problems.py, tests/methods/method_cases.py).
"""

import sys
from pathlib import Path

import pytest
import torch

# Still needed by the test modules that import ``helpers`` directly (tests/apps,
# tests/tuning, tests/sim, tests/experiments, tests/test_input_validation.py);
# drop it once they take the fixtures below.
sys.path.insert(0, str(Path(__file__).parent))

import helpers  # noqa: E402
from barriers import barrier_toys  # noqa: E402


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
