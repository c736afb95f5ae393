"""The loop's record of a design, typed: what chose it, what the model predicted, what the solver said.

At rest the loop's record is JSON (``loop.json``, or a study's user attribute: plain objects, as
every earlier record); in memory a design is one of these frozen types, read with ``from_json``
and written back with ``to_json`` under the same keys, so that a record of an earlier version
resumes unchanged. As Optuna's ``FrozenTrial`` to a trial:

- :class:`Solve`: a design's solver runs at the loop's operating points (the dataset's row ids,
  each output's values per point, the solver's derivatives where it ran with them);
- :class:`Verdict`: what those values say against the problem (the objectives, the violation,
  feasibility: pipelines.optimization.verdicts.judge);
- :class:`Proposal`: a design chosen for the solver, before its solve (what chose it, the
  model's prediction there);
- :class:`LoopDesign`: a verified design of the loop's history, its proposal (None for the
  reference, the default design) with its solve and verdict.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["LoopDesign", "Proposal", "Solve", "Verdict", "history", "reference_solve", "round_designs"]

_SOLVE_KEYS = ("ok", "ids", "gradients")
_VERDICT_KEYS = ("feasible", "ok", "violation", "violations")
_OPTIONAL = ("weights", "prediction", "problem")


@dataclass(frozen=True)
class Solve:
    """A design's solver runs at the loop's operating points, in the points' order.

    ``values``: {output: (value per point,) [its units]}; ``gradients``: {output: (per point, (d
    output / d variable per ring variable,) [its units over the variable's])} where the solver
    ran with its sensitivities, else None; ``ok``: every run succeeded and converged.
    """

    ok: bool
    ids: tuple[str, ...]
    values: Mapping[str, Sequence[float]]
    gradients: Mapping[str, Sequence[Sequence[float]]] | None = None

    def to_json(self) -> dict[str, Any]:
        gradients = {} if self.gradients is None else {"gradients": self.gradients}
        return {"ok": self.ok, "ids": list(self.ids), **self.values, **gradients}

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> Solve:
        values = {k: v for k, v in entry.items() if k not in _SOLVE_KEYS}
        return cls(bool(entry["ok"]), tuple(entry.get("ids", ())), values, entry.get("gradients"))


@dataclass(frozen=True)
class Verdict:
    """What a solve says against the problem: each objective's mean over the points [its units],
    ``violation`` (the sum of the positive relative violations at the worst point; inf when a solve
    failed), ``feasible`` (``ok`` and no violation), ``ok`` (every solve converged) and
    ``violations`` {constraint label: its relative violation at its worst point, <= 0 met} (what
    Optuna's constraints read; empty in records written before it was kept)."""

    objectives: Mapping[str, float]
    feasible: bool
    ok: bool
    violation: float
    violations: Mapping[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {**self.objectives, "feasible": self.feasible, "ok": self.ok, "violation": self.violation,
                "violations": dict(self.violations)}  # fmt: skip

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> Verdict:
        objectives = {k: float(v) for k, v in entry.items() if k not in _VERDICT_KEYS}
        return cls(objectives, bool(entry["feasible"]), bool(entry["ok"]), float(entry["violation"]),
                   dict(entry.get("violations", {})))  # fmt: skip


@dataclass(frozen=True)
class Proposal:
    """A design chosen for the solver, before its solve.

    ``unit`` (r,): its point in the unit cube of the ring variables; ``ring``: {path: value [its
    units]}; ``member``: what chose it (pipelines.optimization.members: None the model's mean, an
    int a member's Thompson draw, or a code); ``sampled``: the objectives of the draw that chose
    it, ``predicted``: the model's mean of each (both empty without a model); ``predicted_feasible``:
    whether the draw met every constraint (None without a model); ``weights`` (m,): the
    scalarisation's; ``prediction``: {output: {"mean", "raw_std": per point}} before the solve
    (pipelines.optimization.acquisition.recorded_prediction); ``problem``: the label of the SQP
    problem that asked for it.
    """

    unit: tuple[float, ...]
    ring: Mapping[str, float]
    member: int | str | None = None
    sampled: Mapping[str, float] = field(default_factory=dict)
    predicted: Mapping[str, float] = field(default_factory=dict)
    predicted_feasible: bool | None = None
    weights: tuple[float, ...] | None = None
    prediction: Mapping[str, Mapping[str, Sequence[float]]] | None = None
    problem: str | None = None

    def to_json(self) -> dict[str, Any]:
        entry = {"unit": list(self.unit), "ring": dict(self.ring), "member": self.member,
                 "sampled": dict(self.sampled), "predicted": dict(self.predicted),
                 "predicted_feasible": self.predicted_feasible}  # fmt: skip
        for name in _OPTIONAL:
            if (value := getattr(self, name)) is not None:
                entry[name] = list(value) if name == "weights" else value
        return entry

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> Proposal:
        weights = entry.get("weights")
        return cls(tuple(map(float, entry["unit"])), dict(entry["ring"]), entry.get("member"),
                   dict(entry.get("sampled", {})), dict(entry.get("predicted", {})), entry.get("predicted_feasible"),
                   None if weights is None else tuple(weights), entry.get("prediction"),
                   entry.get("problem"))  # fmt: skip


@dataclass(frozen=True)
class LoopDesign:
    """A verified design of the loop's history: ``proposal`` (None for the reference, the default
    design), its ``unit`` point (r,), ``solve`` and ``verdict``, and ``solved``: whether it was a new
    solver run (False where the dataset held its rows, and for the reference)."""

    unit: tuple[float, ...]
    solve: Solve
    verdict: Verdict
    proposal: Proposal | None = None
    solved: bool = False

    @property
    def member(self) -> int | str | None:
        """What chose it (:class:`Proposal`), None for the reference."""
        return None if self.proposal is None else self.proposal.member

    @property
    def prediction(self) -> Mapping[str, Any] | None:
        """The model's prediction before its solve, where a model chose it or judged it."""
        return None if self.proposal is None else self.proposal.prediction

    def to_json(self) -> dict[str, Any]:
        """The round design's entry of the record: the proposal's keys and ``ids``, ``solved``,
        ``verified`` (the verdict), ``solver`` (the solve's values) and ``gradients``."""
        proposal = {} if self.proposal is None else self.proposal.to_json()
        return proposal | {"ids": list(self.solve.ids), "solved": self.solved, "verified": self.verdict.to_json(),
                           "solver": dict(self.solve.values), "gradients": self.solve.gradients}  # fmt: skip

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> LoopDesign:
        verdict = Verdict.from_json(entry["verified"])
        solve = Solve(verdict.ok, tuple(entry.get("ids", ())), entry["solver"], entry.get("gradients"))
        return cls(tuple(map(float, entry["unit"])), solve, verdict, Proposal.from_json(entry),
                   bool(entry.get("solved", False)))  # fmt: skip


def history(record: Mapping[str, Any]) -> list[LoopDesign]:
    """Every verified design of a loop ``record``'s finished rounds, in the order it verified them.
    Raises ValueError, naming the round and design, for an entry the loop did not write (a record
    edited or damaged by hand)."""
    return [design for designs in round_designs(record) for design in designs]


def round_designs(record: Mapping[str, Any]) -> list[list[LoopDesign]]:
    """The verified designs of each finished round of a loop ``record`` (:func:`history`'s, by round)."""
    rounds = []
    for number, entry in enumerate(record.get("rounds", [])):
        entries = entry.get("designs", []) if isinstance(entry, Mapping) else [None]
        if not isinstance(entries, list):  # a number, a string or an object of designs: none the loop wrote
            raise ValueError(f"the loop record's round {number} is not allowed: its designs are "
                             f"{type(entries).__name__}, expected the list the loop wrote")  # fmt: skip
        rounds.append([_read(LoopDesign.from_json, design, f"round {number}, design {index}")
                       for index, design in enumerate(entries)])  # fmt: skip
    return rounds


def reference_solve(record: Mapping[str, Any]) -> Solve:
    """The solve of a loop ``record``'s reference (the default design); ValueError for one the loop did not write."""
    return _read(Solve.from_json, record.get("reference"), "reference")


def _read(read: Any, entry: Any, where: str) -> Any:
    """``read(entry)``, its failures on a malformed entry as one ValueError naming ``where``."""
    try:
        return read(entry)
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise ValueError(
            f"the loop record's {where} is not allowed: expected an entry the loop wrote ({error!r}), not one "
            "edited or damaged by hand"
        ) from None
