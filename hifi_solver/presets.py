"""Named case presets: changes to the default case for a study, each with its source.

A preset is a set of field changes (dotted paths, as :meth:`SimulationCase.replace` takes them)
on top of a base case (by default :func:`hifi_solver.case.default_case`), so that a study the
documentation describes is one name away: ``preset_case("paper-reversal")`` in Python,
``tlocr simulate --preset paper-reversal`` on the command line. docs/model.md 6.6 describes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

__all__ = ["PRESETS", "Preset", "preset_case"]


@dataclass(frozen=True)
class Preset:
    """A named set of case changes: what it is for and where its values come from."""

    name: str
    description: str
    source: str
    changes: Mapping[str, Any]


_PAPER_MODEL = MappingProxyType({"interface.friction_sign": "piston", "interface.cavitation": "half_sommerfeld"})

PRESETS: Mapping[str, Preset] = MappingProxyType({
    preset.name: preset
    for preset in (
        Preset(
            "paper-fig7",
            "the paper's model choices for its Figs. 7 and 9: boundary friction against the piston's "
            "motion (eq. 8) and half-Sommerfeld cavitation; everything else the default ring",
            "Söderfjäll et al., eqs. 3 and 8 and the captions of Figs. 7 and 9",
            _PAPER_MODEL,
        ),
        Preset(
            "paper-reversal",
            "paper-fig7 with a ring that crosses its groove and strikes the other flank after each "
            "reversal, which gives the paper's MOFT bump for every u_lim: a stiffer expander and a thin "
            "groove oil; a step tolerance a twentieth of the default's resolves the bounce "
            "(validation/reversal_bump.py)",
            "assumed: the paper gives neither the expander load nor the groove oil; 1400 N/m and "
            "1e-4 Pa s are ours, chosen so that the flank strike happens (docs/model.md 6.6)",
            MappingProxyType({**_PAPER_MODEL, "ring.expander_load": 1400.0, "groove.oil_viscosity": 1e-4,
                              "numerics.step_tolerance": 2.5e-3}),
        ),
    )
})  # fmt: skip


def preset_case(name: str, base: Any = None) -> Any:
    """The case of preset ``name``: its changes applied to ``base`` (default: the default case)."""
    from hifi_solver.case import default_case

    if name not in PRESETS:
        raise ValueError(f"preset = {name!r} is not allowed: expected one of {', '.join(PRESETS)}")
    return (default_case() if base is None else base).replace(**PRESETS[name].changes)
