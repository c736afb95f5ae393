"""The loop's typed records (pipelines.optimization.record): what is written reads back, what is not refused."""

from __future__ import annotations

import json
import math

import pytest

from pipelines.optimization.record import (
    LoopDesign,
    Proposal,
    Solve,
    Verdict,
    history,
    reference_solve,
    round_designs,
)


def _design(k: int) -> LoopDesign:
    unit = (0.25 * k, 0.5)
    proposal = Proposal(unit, {"ring.a": 1.0 + k, "ring.b": 2.0}, member=None if k == 0 else k, sampled={"f": 1.5},
                        predicted={"f": 1.4}, predicted_feasible=True, weights=(0.3, 0.7),
                        prediction={"f": {"mean": [1.4], "raw_std": [0.1]}}, problem=None)  # fmt: skip
    solve = Solve(k != 2, (f"id{k}",), {"f": [1.0 + k], "g": [2.0]}, {"f": [[0.5, 0.25]], "g": [[0.0, 1.0]]})
    verdict = Verdict({"f": 1.0 + k}, k == 0, k != 2, 0.0 if k == 0 else math.inf if k == 2 else 0.1, {"g_max": -0.5})
    return LoopDesign(unit, solve, verdict, proposal, solved=k != 1)


def test_every_type_reads_back_what_it_writes_through_json():
    record = {"reference": Solve(True, ("r",), {"f": [3.0], "g": [2.0]}).to_json(),
              "rounds": [{"designs": [_design(0).to_json(), _design(1).to_json()]},
                         {"designs": [_design(2).to_json()]}]}  # fmt: skip
    again = json.loads(json.dumps(record))  # as loop.json holds it (inf included)
    assert history(again) == [_design(0), _design(1), _design(2)]
    assert [len(r) for r in round_designs(again)] == [2, 1]
    assert reference_solve(again) == Solve(True, ("r",), {"f": [3.0], "g": [2.0]})


def test_a_record_of_before_the_per_constraint_violations_reads_back_without_them():
    entry = _design(0).to_json()
    del entry["verified"]["violations"]
    (design,) = history({"rounds": [{"designs": [entry]}]})
    assert design.verdict.violations == {}
    assert design.verdict.objectives == {"f": 1.0}  # the missing key is not taken for an objective


@pytest.mark.parametrize(
    ("damage", "where"),
    [
        (lambda r: r["rounds"][1]["designs"][0].pop("verified"), "round 1, design 0"),
        (lambda r: r["rounds"][0]["designs"][1].update(unit="x"), "round 0, design 1"),
        (lambda r: r["rounds"][0].update(designs=[None]), "round 0, design 0"),
        (lambda r: r["rounds"].__setitem__(1, "a round"), "round 1, design 0"),
        (lambda r: r["rounds"][1].update(designs=5), "round 1"),
        (lambda r: r["rounds"][0].update(designs="two designs"), "round 0"),
    ],
)
def test_a_damaged_design_is_refused_by_where_it_stands(damage, where):
    record = {
        "rounds": [{"designs": [_design(0).to_json(), _design(1).to_json()]}, {"designs": [_design(2).to_json()]}]
    }
    damage(record)
    with pytest.raises(ValueError, match=f"the loop record's {where} is not allowed: (expected an entry the loop|its "
                                         "designs are)"):  # fmt: skip
        history(record)


@pytest.mark.parametrize("reference", [None, {"ids": ["r"]}, "reference", {"ok": True, "ids": 3}])
def test_a_damaged_reference_is_refused(reference):
    with pytest.raises(ValueError, match="the loop record's reference is not allowed"):
        reference_solve({"reference": reference})
