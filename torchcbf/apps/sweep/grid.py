"""The sweep's grid: ``"name=v1,v2;name=v1,v2,v3"``, every combination a cell.

A name is a filter parameter of the GP-P-HOCBF methods (a :class:`MethodSpec`
field: ``lam``, ``eps_min``, ``epsilon``, ``shrink_order``; applied to every
``gp-p-hocbf`` method of the sweep), a randomisation setting
(``center_std``, ``q0_std``, ``scale_mode``) or a scalar scenario setting (a
:class:`FrankaScenario` field: ``torque_scale``, ``eps0``, ``kp``, ``kd``,
``obstacle_radius``, ...; not those of :data:`NOT_SWEPT`). Values take the field's type (``none`` for an
optional field). A scenario setting changes the GP data collection too (it is
part of the collection's cache key); a filter parameter does not, so cells
that differ only in filter parameters share their GPs.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

from torchcbf.errors import ConfigurationError
from torchcbf.experiments.config import FrankaScenario, MethodSpec

__all__ = ["METHOD_FIELDS", "RANDOMISATION_FIELDS", "Cell", "parse_grid"]

METHOD_FIELDS = ("lam", "shrink_order", "epsilon", "eps_min")
RANDOMISATION_FIELDS = ("center_std", "q0_std", "scale_mode")
_SCALAR_TYPES = ("float", "int", "str", "float | None", "int | None")


def _field_types(cls, names=None) -> dict[str, str]:
    return {
        f.name: f.type
        for f in dataclasses.fields(cls)
        if f.type in _SCALAR_TYPES and (names is None or f.name in names)
    }


#: Scenario fields an evaluation sets itself (see :func:`_kinds`).
NOT_SWEPT = {
    "seed": "the sweep's --seed",
    "disturbance_scale": "each GP group draws its own (the randomisation's scale range)",
    "horizon": "the episodes' length is the sweep's --horizon",
}


def _kinds() -> dict[str, tuple[str, str]]:
    """Each settable name: ``(where, type)``; ``where`` one of ``"method"``,
    ``"randomisation"``, ``"scenario"``."""
    from torchcbf.experiments.randomisation import Randomisation

    out = {n: ("scenario", t) for n, t in _field_types(FrankaScenario).items()}
    # set elsewhere in an evaluation, so a grid over them would change nothing:
    # the sweep's --seed, each GP group's own disturbance scale (the
    # randomisation's), the episodes' --horizon
    for name in NOT_SWEPT:
        out.pop(name, None)
    r = _field_types(Randomisation, RANDOMISATION_FIELDS)
    out.update({n: ("randomisation", t) for n, t in r.items()})
    m = _field_types(MethodSpec, METHOD_FIELDS)
    out.update({n: ("method", t) for n, t in m.items()})
    return out


def _value(name: str, kind: str, text: str):
    text = text.strip()
    if kind.endswith("| None") and text.lower() == "none":
        return None
    base = kind.split("|")[0].strip()
    try:
        return {"float": float, "int": int, "str": str}[base](text)
    except ValueError as e:
        raise ConfigurationError(f"grid: {name}={text!r} is not a {base}") from e


def parse_grid(text: str) -> dict[str, list]:
    """``"lam=0,50;eps_min=0.05,0.1"`` -> ``{"lam": [0.0, 50.0], "eps_min":
    [0.05, 0.1]}`` (names checked, values typed).

    Example:
        >>> from torchcbf.apps.sweep import parse_grid
        >>> parse_grid("lam=0,50; torque_scale=1,0.3")
        {'lam': [0.0, 50.0], 'torque_scale': [1.0, 0.3]}
        >>> parse_grid("lamda=1")
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: grid: unknown name 'lamda'; ...
    """
    kinds = _kinds()
    grid: dict[str, list] = {}
    for part in (p.strip() for p in text.split(";")):
        if not part:
            continue
        name, sep, values = part.partition("=")
        name = name.strip()
        if not sep or not values.strip():
            raise ConfigurationError(f"grid: expected name=v1,v2,..., got {part!r}")
        if name in NOT_SWEPT:
            raise ConfigurationError(
                f"grid: {name!r} cannot be swept ({NOT_SWEPT[name]}): its cells "
                f"would be the same"
            )
        if name not in kinds:
            raise ConfigurationError(
                f"grid: unknown name {name!r}; expected one of {', '.join(sorted(kinds))}"
            )
        if name in grid:
            raise ConfigurationError(f"grid: {name!r} given twice")
        grid[name] = [_value(name, kinds[name][1], v) for v in values.split(",")]
    if not grid:
        raise ConfigurationError("grid: expected at least one name=values")
    return grid


@dataclass(frozen=True)
class Cell:
    """One combination of the grid's values, and what it changes.

    Example:
        >>> from torchcbf.apps.sweep import Cell, parse_grid
        >>> from torchcbf.experiments.config import FrankaScenario
        >>> from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS
        >>> from torchcbf.experiments.randomisation import Randomisation
        >>> cells = Cell.all(parse_grid("lam=0,50;torque_scale=0.3"))
        >>> [c.label for c in cells]
        ['lam=0.0 torque_scale=0.3', 'lam=50.0 torque_scale=0.3']
        >>> specs = [EVALUATION_METHODS["hocbf"], EVALUATION_METHODS["gp-p-hocbf-bounded"]]
        >>> s, sc, r = cells[1].apply(specs, FrankaScenario(), Randomisation())
        >>> [m.lam for m in s], sc.torque_scale
        ([0.0, 50.0], 0.3)
    """

    values: dict

    @staticmethod
    def all(grid: dict[str, list]) -> list[Cell]:
        names = list(grid)
        return [
            Cell(dict(zip(names, combo, strict=True)))
            for combo in itertools.product(*(grid[n] for n in names))
        ]

    @property
    def label(self) -> str:
        return " ".join(f"{k}={v}" for k, v in self.values.items())

    def apply(self, specs, scenario: FrankaScenario, randomisation):
        """``(specs, scenario, randomisation)`` with the cell's values: filter
        parameters on every ``gp-p-hocbf`` spec (an error if there is none)."""
        kinds = _kinds()
        by = {"method": {}, "scenario": {}, "randomisation": {}}
        for k, v in self.values.items():
            by[kinds[k][0]][k] = v
        if by["method"]:
            if not any(s.kind == "gp-p-hocbf" for s in specs):
                raise ConfigurationError(
                    "grid: filter parameters need a gp-p-hocbf method in `methods`"
                )
            specs = [
                dataclasses.replace(s, **by["method"]) if s.kind == "gp-p-hocbf" else s
                for s in specs
            ]
        scenario = dataclasses.replace(scenario, **by["scenario"])
        randomisation = dataclasses.replace(randomisation, **by["randomisation"])
        return list(specs), scenario, randomisation
