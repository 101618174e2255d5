"""Class-K functions: linear gains, user functions and their validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcbf.classk import ClassK, Linear, as_class_k
from torchcbf.errors import ConfigurationError, NonFiniteError

S = torch.linspace(-3, 3, 25, dtype=torch.float64)


def _cbrt(s):
    return torch.sign(s) * s.abs() ** (1.0 / 3.0)


def test_linear(assert_close):
    a = Linear(2.5)
    assert_close(a(S), 2.5 * S, "exact")
    assert_close(a.inverse(a(S)), S, "exact")
    assert_close(a.derivative(S), torch.full_like(S, 2.5), "exact")
    assert not list(a.parameters())
    assert len(list(Linear(2.5, learnable=True).parameters())) == 1
    assert a(S.float()).dtype == torch.float32


@pytest.mark.parametrize("k", [0.0, -1.0, float("inf"), float("nan")])
def test_linear_rejects_bad_gain(k):
    with pytest.raises(ConfigurationError):
        Linear(k)


def test_numbers_become_linear():
    a = as_class_k(3)
    assert isinstance(a, Linear) and float(a.k) == pytest.approx(3.0)
    with pytest.raises(ConfigurationError, match="alpha"):
        as_class_k(-1.0)
    with pytest.raises(TypeError):
        as_class_k("fast")


def test_from_functions_cubic(assert_close):
    a = ClassK.from_functions(lambda s: s**3, _cbrt)
    assert_close(a(S), S**3, "exact")
    assert_close(a.derivative(S), 3 * S**2, "exact")  # autograd default
    b = ClassK.from_functions(lambda s: s**3, _cbrt, lambda s: 3 * s**2)
    assert_close(b.derivative(S), 3 * S**2, "exact")


@pytest.mark.parametrize(
    "fn, inv, match",
    [
        (lambda s: s + 1.0, lambda s: s - 1.0, "alpha\\(0\\) = 0"),
        (lambda s: -s, lambda s: -s, "increasing"),
        (lambda s: s**2, torch.sqrt, "increasing"),
        (lambda s: 2 * s, lambda s: s, "inverse"),
    ],
)
def test_from_functions_rejects(fn, inv, match):
    with pytest.raises(ConfigurationError, match=match):
        ClassK.from_functions(fn, inv)


def test_subclass_is_checked_when_used():
    class Tanh(ClassK):
        def forward(self, s):
            return torch.tanh(s)

        def inverse(self, s):
            return torch.atanh(s)

    assert as_class_k(Tanh()) is not None

    class Bad(Tanh):
        def forward(self, s):
            return -torch.tanh(s)

    with pytest.raises(ConfigurationError, match="increasing"):
        as_class_k(Bad())


def test_learnable_gain_stays_positive_under_adam():
    a = Linear(2.0, learnable=True)
    opt = torch.optim.Adam(a.parameters(), lr=0.2)
    for _ in range(300):
        opt.zero_grad()
        a.k.backward()  # rewards k → 0 (and past it, were k stored raw)
        opt.step()
        assert float(a.k.detach()) > 0
        a.check()
        a.check_finite()
        assert bool((a.derivative(S) > 0).all())
    assert float(a.k.detach()) < 0.01 * 2.0  # pushed hard against k = 0


def test_check_finite_names_the_gain():
    a = Linear(2.0, learnable=True)
    a.check_finite()
    assert bool(a.all_finite())
    with torch.no_grad():
        a.log_k.fill_(float("nan"))
    assert not bool(a.all_finite())
    with pytest.raises(
        NonFiniteError,
        match=r"`alphas\.1\.log_k` \(it sets k = exp\(log_k\)\) is nan; "
        r"expected a finite value",
    ):
        a.check_finite("alphas.1")
    fixed = Linear(3.0)
    with torch.no_grad():
        fixed.log_k.fill_(float("-inf"))
    with pytest.raises(NonFiniteError, match=r"`alpha\.log_k` .* is -inf"):
        fixed.check_finite()


def test_check_finite_of_a_function_without_parameters():
    a = ClassK.from_functions(lambda s: s**3, _cbrt)
    a.check_finite()
    assert bool(a.all_finite())


def test_tensor_and_numpy_gains():
    # a 0-d tensor or a numpy scalar is a fixed gain; its sign is checked
    # naming the argument; a tensor asking for grad is refused, not frozen
    assert as_class_k(torch.tensor(2.0)).k.item() == pytest.approx(2.0)
    assert as_class_k(np.float32(1.5)).k.item() == pytest.approx(1.5)
    with pytest.raises(ConfigurationError, match="`alphas\\[0\\]` > 0"):
        as_class_k(torch.tensor(-1.0), "alphas[0]")
    k = torch.nn.Parameter(torch.tensor(2.0, dtype=torch.float64))
    with pytest.raises(ConfigurationError, match="requires grad.*learnable=True"):
        as_class_k(k, "alphas[1]")
