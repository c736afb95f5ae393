"""The proposer contract (pipelines.optimization.proposer): every implementation passes the same suite.

The suite drives each proposer on an analytic problem (a quadratic bowl of the ring variables'
unit cube, its minimum inside) through :func:`drive`, with a verifier that fails one design in
seven, and checks what the contract promises: proposals inside the space, the budget kept, the
same designs from the same seed, failed designs taken in their stride, progress on the bowl.
"""

from __future__ import annotations

import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from pipelines.optimization.problem import Constraint, Objective, ring_space
from pipelines.optimization.proposer import CallbackProposer, OptunaProposer, Proposer, SearchProposer, drive
from pipelines.optimization.record import LoopDesign, Solve
from pipelines.optimization.verdicts import judge
from tests.support import script

RING = ring_space().variables
CENTRE = np.linspace(0.3, 0.7, len(RING))  # the bowl's minimum (unit cube)
OBJECTIVES = (Objective("fmep_total"),)
# A bound on an output that the bowl's minimum meets (1 + its first coordinate, 1.3 there): the
# verdicts carry a violation, and half the cube is feasible.
CONSTRAINTS = (Constraint("moft_min_upper", 1.5, "max"),)


def _verify(proposals, failed_every=7):
    """The analytic "solver": fmep_total the bowl's value, the four constrained outputs 1 plus a
    coordinate each; every ``failed_every``-th design (by a hash of its point, so the same design
    always fails) fails."""
    designs = []
    for p in proposals:
        unit = np.asarray(p.unit)
        ok = int(abs(hash(p.unit)) % failed_every) != 0
        values = {"fmep_total": float(1.0 + np.sum((unit - CENTRE) ** 2))}
        values |= {name: 1.0 + float(unit[k]) for k, name in enumerate(CONSTRAINED)}
        solve = Solve(ok, (), {name: [value if ok else math.nan] for name, value in values.items()})
        designs.append(LoopDesign(p.unit, solve, judge(solve, OBJECTIVES, CONSTRAINTS), p, solved=True))
    return designs


CONSTRAINED = ("moft_min_upper", "moft_min_lower", "contact_pressure_max", "oil_left_downstroke")


def _random_sampler(seed, budget):
    import optuna

    return OptunaProposer(optuna.samplers.RandomSampler(seed=seed), RING, OBJECTIVES, member="random")


def _tpe_sampler(seed, budget):
    import optuna

    return OptunaProposer(optuna.samplers.TPESampler(seed=seed, n_startup_trials=5), RING, OBJECTIVES,
                          enqueue=[{v.path: v.default for v in RING}], member="tpe")  # fmt: skip


def _cobyqa(seed, budget):
    """scipy's COBYQA from a seeded start, calling its objective itself: the callback proposer."""
    from scipy.optimize import minimize

    start = np.random.default_rng(seed).uniform(0.1, 0.9, len(RING))

    def run(verified):
        def objective(u):
            (design,) = verified(np.clip(u, 0.0, 1.0)[None, :])
            return design.verdict.objectives["fmep_total"] if design.verdict.ok else 10.0

        minimize(objective, start, method="COBYQA", bounds=[(0.0, 1.0)] * len(RING), options={"maxfev": budget})

    return CallbackProposer(run, RING, member="cobyqa")


class _BowlSurrogate:
    """A surrogate that knows the bowl (the search's interface: space, scalar_names, predict)."""

    space = ring_space()
    scalar_names = ("fmep_total", *CONSTRAINED)

    def predict(self, values):
        unit = np.column_stack([v.to_unit(values[:, k]) for k, v in enumerate(self.space.variables)])
        mean = {"fmep_total": 1.0 + np.sum((unit - CENTRE) ** 2, axis=1)}
        mean |= {name: 1.0 + unit[:, k] for k, name in enumerate(CONSTRAINED)}
        return SimpleNamespace(mean=mean, std={name: np.full(len(values), 1e-3) for name in mean})


def _surrogate_search(seed, budget):
    from pipelines.optimization.problem import parse_operating

    surrogate = _BowlSurrogate()
    return SearchProposer(surrogate, operating=parse_operating([], surrogate.space), constraints=CONSTRAINTS,
                          objectives=OBJECTIVES, n_trials=600, seed=seed)  # fmt: skip


def _botorch(method):
    def make(seed, budget):
        bench = script("benchmarks/bench_optimize_efficiency.py", "_bench_efficiency")
        return bench._BotorchProposer(seed, budget, RING, ("fmep_total",), method, 2)

    return make


# Each proposer, the runs the suite gives it (the BoTorch arms' GP fits are slow: their default
# design, ten Sobol' points and a round or two of the model), and the best bowl value its method
# reaches in them (the bowl's minimum is 1; the suite prints seed 1's, ad hoc runs of seeds 1 to 3
# in this suite's setup printed): random sampling 1.29-1.46,
# TPE 1.05-1.25 from the default design's 1.2467 (its bits, and so its designs, follow the CPU
# kernels numpy was given: the suite's pinned ones keep seed 1 at the default), COBYQA 1.22-1.34
# from a random start at 1.85-2.55 (still in its first model's 2 r + 1 points), the surrogate's
# search of 600 trials 1.018-1.026 (it knows the bowl); the bounds leave 0.05 to 0.15 to spare.
# The BoTorch arms only need to beat the Sobol' points' typical best.
FACTORIES = {
    "optuna random": (_random_sampler, 40, 1.6),
    "optuna tpe": (_tpe_sampler, 40, 1.3),
    "callback cobyqa": (_cobyqa, 40, 1.5),
    "surrogate search": (_surrogate_search, 12, 1.1),
    "botorch qlognei": (_botorch("qlognei"), 15, 1.6),
    "botorch scbo": (_botorch("scbo"), 13, 1.6),
}
# qLogNEI's acquisition optimisation takes a minute over the suite: a slow validation.
SLOW = {"botorch qlognei"}


@pytest.fixture(params=[pytest.param(name, marks=pytest.mark.slow) if name in SLOW else name
                        for name in sorted(FACTORIES)])  # fmt: skip
def named(request):
    return request.param, *FACTORIES[request.param]


def _driven(factory, seed, budget, batch=2):
    proposer = factory(seed, budget)
    try:
        return drive(proposer, _verify, budget=budget, batch=batch, first=1)
    finally:
        if hasattr(proposer, "close"):
            proposer.close()


def test_every_proposer_is_one(named):
    _, factory, budget, _ = named
    proposer = factory(0, budget)
    assert isinstance(proposer, Proposer)
    if hasattr(proposer, "close"):
        proposer.close()


def test_proposals_lie_in_the_space_and_the_budget_is_kept(named):
    _, factory, budget, _ = named
    designs = _driven(factory, 0, budget)
    assert 0 < len(designs) <= budget
    paths = [v.path for v in RING]
    for design in designs:
        unit = np.asarray(design.unit)
        assert np.all((unit >= 0.0) & (unit <= 1.0)), design.unit
        ring = design.proposal.ring
        assert list(ring) == paths
        for v in RING:  # within the bounds but for the round-off of the unit cube's map
            slack = 1e-12 * (v.high - v.low)
            assert v.low - slack <= ring[v.path] <= v.high + slack, (v.path, ring[v.path])
        # unit point and ring values name the same design (log-scaled variables included)
        np.testing.assert_allclose([v.to_unit(np.array([ring[v.path]]))[0] for v in RING], unit, atol=1e-12)


def test_the_same_seed_gives_the_same_designs(named):
    _, factory, budget, _ = named
    first, again = _driven(factory, 3, budget), _driven(factory, 3, budget)
    assert [d.unit for d in first] == [d.unit for d in again]


def test_failed_designs_are_taken_in_their_stride_and_the_bowl_is_descended(named, report):
    name, factory, budget, reaches = named
    designs = _driven(factory, 1, budget)
    if name != "surrogate search":  # the search learns nothing from the solver: nothing of it to fail
        assert any(not d.verdict.ok for d in designs)  # the verifier failed some: the proposer went on
    assert len({d.unit for d in designs}) > len(designs) // 2  # it does not propose one design again and again
    best = min(d.verdict.objectives["fmep_total"] for d in designs if d.verdict.ok)
    report(f"proposer {name}: best bowl value in {budget} runs (seed 1; minimum 1)", best)
    assert best < reaches, best


def test_drive_asks_first_then_batches_and_never_passes_the_budget():
    class Counting:
        def __init__(self):
            self.asked, self.told = [], []

        def ask(self, count):
            self.asked.append(count)
            return _random_sampler(len(self.asked), 0).ask(5)  # more than asked: drive keeps to the budget

        def tell(self, designs):
            self.told.append(len(designs))

    counting = Counting()
    designs = drive(counting, _verify, budget=12, batch=3, first=1)
    assert len(designs) == 12
    assert counting.asked == [1, 3, 2]  # the first alone, then batches, the last what the budget leaves
    assert counting.told == [5, 5, 2]  # a block of five is solved whole where the budget allows
    with pytest.raises(ValueError, match="batch 0"):
        drive(counting, _verify, budget=3, batch=0)


def test_drive_refuses_a_verifier_that_loses_designs():
    with pytest.raises(RuntimeError, match="verify gave 1 designs for 2 proposals"):
        drive(_random_sampler(0, 4), lambda proposals: _verify(proposals[:1]), budget=4, batch=2)


def test_the_optuna_proposer_tells_constraints_and_failures_as_optuna_reads_them():
    import optuna

    proposer = _random_sampler(0, 30)
    drive(proposer, _verify, budget=30, batch=3)
    trials = proposer.study.trials
    failed = [t for t in trials if t.state == optuna.trial.TrialState.FAIL]
    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert failed
    assert complete
    for trial in complete:  # the verdict's relative violation of moft_min_upper <= 1.5
        assert trial.constraints == {CONSTRAINTS[0].label: pytest.approx((1.0 + trial_unit(trial)[0] - 1.5) / 1.5)}


def trial_unit(trial):
    return [v.to_unit(np.array([trial.params[v.path]]))[0] for v in RING]


def test_a_callback_optimiser_s_error_reaches_the_caller_and_close_ends_a_waiting_one():
    def broken(verified):
        verified(np.full((1, len(RING)), 0.5))
        raise ArithmeticError("the optimiser broke")

    with pytest.raises(ArithmeticError, match="the optimiser broke"):
        drive(CallbackProposer(broken, RING), _verify, budget=10, batch=1)

    def endless(verified):
        while True:
            verified(np.full((1, len(RING)), 0.5))

    before = threading.active_count()
    proposer = CallbackProposer(endless, RING)
    assert len(drive(proposer, _verify, budget=3, batch=1)) == 3
    proposer.close()
    assert threading.active_count() == before
