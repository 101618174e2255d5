"""The docstring examples of the installed ``torchcbf`` package, run as doctests.

(a) Every module's doctests run, one test per module, failing with the doctest
    report. A module whose import needs an optional extra that is not installed
    is skipped (none today); a module of torchcbf's own that fails to import
    fails.
(b) Every public class has an ``Example:`` section with at least one ``>>>``
    line. Public: a class named in some module's ``__all__`` (or in
    ``torchcbf.__all__``) and defined in torchcbf, counted once in the module
    that defines it (so ``torchcbf.robots.Panda`` counts for
    ``torchcbf.robots.panda``, which has no ``__all__``).

The modules are found from the package's files, without importing them, so a
broken module fails its own test and not the collection of the others.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import io
import os
import pkgutil
import re
import types

import pytest
import torch

import torchcbf

OPTIONFLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
# Top-level modules that are not torchcbf's own but that a torchcbf module may
# import only when an optional extra is installed ([rl]: torchcbf.envs; [ray]:
# the Ray backend of the evaluation). `make setup` installs both.
OPTIONAL_EXTRAS: frozenset[str] = frozenset({"gymnasium", "stable_baselines3", "ray"})
# Never imported: running them is running the program.
NOT_IMPORTED = {"__main__"}


def _module_names(path, prefix: str) -> list[str]:
    """Every module under the package ``path`` (recursively), not importing any."""
    names = []
    for info in pkgutil.iter_modules(path, prefix):
        if info.name.rsplit(".", 1)[-1] in NOT_IMPORTED:
            continue
        names.append(info.name)
        if info.ispkg:
            leaf = info.name.rsplit(".", 1)[-1]
            sub = [os.path.join(info.module_finder.path, leaf)]
            names += _module_names(sub, info.name + ".")
    return names


MODULES = ["torchcbf", *sorted(_module_names(torchcbf.__path__, "torchcbf."))]


def _import(name: str):
    """Import ``name``; skip when it needs a missing optional extra."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as err:
        top = (err.name or "").split(".")[0]
        if top in OPTIONAL_EXTRAS:
            pytest.skip(f"{name} needs the optional {top!r}, not installed")
        raise


def test_modules_found():
    # The walk must see the subpackages, not just the top level.
    for name in ("torchcbf.sim.mujoco_loop", "torchcbf.gp.data", "torchcbf.classk"):
        assert name in MODULES
    assert not any(m.endswith("__main__") for m in MODULES)


@pytest.fixture
def restore_torch_state():
    """Examples may seed torch or change its default dtype: undo it after."""
    dtype, rng = torch.get_default_dtype(), torch.get_rng_state()
    yield
    torch.set_default_dtype(dtype)
    torch.set_rng_state(rng)


def _run_doctests(module, name: str) -> tuple[doctest.TestResults, str]:
    """Run every doctest of ``module``: the counts and the failure report."""
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=OPTIONFLAGS)
    report = io.StringIO()
    for test in finder.find(module, name):
        if test.examples:
            runner.run(test, out=report.write)
    return runner.summarize(verbose=False), report.getvalue()


def test_runner_reports_a_wrong_example():
    fake = types.ModuleType("fake", "Doc.\n\n>>> 1 + 1\n3\n>>> [1,  2]\n[1, 2]\n")
    result, report = _run_doctests(fake, "fake")
    assert (result.attempted, result.failed) == (2, 1)  # whitespace normalised
    assert "Expected:\n    3\nGot:\n    2" in report


@pytest.mark.parametrize("name", MODULES)
def test_module_doctests(name, restore_torch_state):
    result, report = _run_doctests(_import(name), name)
    assert result.failed == 0, f"{name}: doctests failed\n{report}"


def _public_classes() -> dict[str, type]:
    """``"module.Class"`` -> class, over every public name of the package."""
    classes: dict[str, type] = {}
    for name in MODULES:
        module = _import(name)
        for attr in getattr(module, "__all__", ()):
            obj = getattr(module, attr, None)
            if inspect.isclass(obj) and obj.__module__.split(".")[0] == "torchcbf":
                classes[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return classes


# An ``Example:`` (or ``Examples:``) heading on a line of its own, then a ``>>>``.
_EXAMPLE = re.compile(r"^\s*Examples?:\s*$(.*?)^\s*>>> ", re.M | re.S)


def test_example_pattern():
    good = "Summary.\n\n    Example:\n        >>> 1 + 1\n        2\n"
    assert _EXAMPLE.search(good)
    assert not _EXAMPLE.search("Summary.\n\n    Example:\n        see the README\n")
    assert not _EXAMPLE.search("Summary.\n\n    >>> 1 + 1\n    2\n")  # no heading
    assert not _EXAMPLE.search("An Example: not a heading.\n    >>> 1\n")


def test_every_public_class_has_an_example():
    classes = _public_classes()
    assert "torchcbf.sim.mujoco_loop.MujocoLoop" in classes  # the walk saw them
    assert "torchcbf.robots.panda.Panda" in classes
    missing = sorted(
        name
        for name, cls in classes.items()
        # a class's own docstring: ``__doc__`` is not inherited
        if not _EXAMPLE.search(cls.__doc__ or "")
    )
    assert not missing, (
        f"{len(missing)} of {len(classes)} public classes have no `Example:` "
        "section with a `>>>` line:\n  " + "\n  ".join(missing)
    )
