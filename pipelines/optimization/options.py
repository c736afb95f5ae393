"""The settings of a loop (:class:`LoopOptions`, checked when made) and the parsing of a
`--constraint` (pipelines.optimization.loop)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

from pipelines.optimization.problem import DEFAULT_OBJECTIVES, Constraint, Objective

__all__ = ["MODELS", "LoopOptions", "parse_constraint"]

# The models of the region (LoopOptions.model): Gaussian processes (surrogate.region_gp) or the
# cross-validated MLP ensemble (surrogate.scalar_ensemble).
MODELS = ("gp", "ensemble")


@dataclass(frozen=True)
class LoopOptions:
    """Settings of a loop: ``budget`` solver runs of new designs (the reference not counted),
    ``batch`` designs a round (None: the number of workers), ``initial`` designs of the first trust
    region solved before the first model (None: as many as the dataset lacks of d + 2 usable rows,
    d the number of design variables), ``candidates`` random designs each chosen design is the best
    of; ``constraints`` None for the defaults (the default design's verified values);
    ``operating`` as `--operating` items; ``model`` of the region (MODELS); ``max_epochs`` of each
    fit of the ensemble; ``gradients``: every run also computes the solver's derivatives (its
    tangent, docs/model.md 3.9.8, in a dataset with sensitivities), and the round's first designs
    are the next points of SQPs on the solver's values and gradients (pipelines.optimization.sqp:
    one objective's, or the walk along the front of two), the others as without."""

    budget: int = 20
    batch: int | None = None
    initial: int | None = None
    candidates: int = 2048
    seed: int = 0
    objectives: tuple[Objective, ...] = DEFAULT_OBJECTIVES
    constraints: tuple[Constraint, ...] | None = None
    operating: tuple[str, ...] = ()
    workers: int | None = None
    max_epochs: int = 2000
    model: str = "gp"
    gradients: bool = False

    def __post_init__(self) -> None:
        for name, least in (("budget", 1), ("candidates", 1), ("max_epochs", 1), ("seed", 0)):
            _check_integer(name, getattr(self, name), least)
        for name in ("batch", "initial", "workers"):
            if getattr(self, name) is not None:
                _check_integer(name, getattr(self, name), 0 if name == "initial" else 1)
        if not isinstance(self.gradients, bool):
            raise ValueError(f"gradients = {self.gradients!r} is not allowed: expected True or False")
        if self.model not in MODELS:
            raise ValueError(f"model = {self.model!r} is not allowed: expected one of {', '.join(MODELS)}")
        if not 1 <= len(self.objectives) <= 2:
            raise ValueError(f"objectives = {[o.name for o in self.objectives]} is not allowed: expected one or two")
        if len({o.name for o in self.objectives}) != len(self.objectives):
            raise ValueError(f"objectives repeat an output: {', '.join(o.name for o in self.objectives)}")

    def settings(self) -> dict[str, Any]:
        """What a resumed loop must share with the first run (the number of workers may change)."""
        data = asdict(self)
        data.pop("workers")
        return json.loads(json.dumps(data, default=lambda value: getattr(value, "value", str(value))))


def _check_integer(name: str, value: Any, least: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise ValueError(f"{name} = {value!r} is not allowed: expected an integer >= {least}")


def parse_constraint(text: str) -> Constraint:
    """``NAME<=VALUE`` or ``NAME>=VALUE`` (the output's SI unit) as a Constraint."""
    for operator, kind in (("<=", "max"), (">=", "min")):
        name, sep, value = text.partition(operator)
        if sep:
            try:
                return Constraint(name.strip(), float(value), kind)
            except ValueError as error:
                raise ValueError(f"--constraint {text!r}: {error}") from None
    raise ValueError(f"--constraint {text!r} is not allowed: expected NAME<=VALUE or NAME>=VALUE")
