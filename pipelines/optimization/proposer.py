"""One contract for whatever chooses the designs the solver checks: ask for designs, tell what the solver said.

Every optimiser of the project proposes designs the same way, as Optuna's ask-and-tell interface
does: ``ask(count)`` gives the next :class:`~pipelines.optimization.record.Proposal` s to solve
(``count`` is how many the caller solves side by side: a proposer whose method takes a block at
once, a first space-filling sample say, may give more, and none once it has nothing left to
try), the caller solves them, and ``tell(designs)`` hands back their verified
:class:`~pipelines.optimization.record.LoopDesign` s in the order asked. :func:`drive` runs the
exchange to a budget of solver runs.

The implementations: the surrogate loop (pipelines.optimization.loop), the NSGA-II search of a
fixed surrogate (:class:`SearchProposer`), any Optuna sampler (:class:`OptunaProposer`), any
optimiser that calls an objective itself, scipy's SLSQP and COBYQA say (:class:`CallbackProposer`),
and the benchmark's BoTorch arms (benchmarks/bench_optimize_efficiency.py). One test suite
(tests/pipelines/optimization/test_proposer.py) holds each of them to the contract; the loop's
own tests drive it through :func:`drive`.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from pipelines.optimization.problem import Objective
from pipelines.optimization.record import LoopDesign, Proposal

__all__ = ["CallbackProposer", "OptunaProposer", "Proposer", "SearchProposer", "drive", "proposal_at"]


@runtime_checkable
class Proposer(Protocol):
    """What chooses the designs to solve (module docstring)."""

    def ask(self, count: int) -> list[Proposal]:
        """The next designs to solve (``count`` side by side; more where the method takes a block, none at its end)."""

    def tell(self, designs: Sequence[LoopDesign]) -> None:
        """The verified designs of the last ask, in its order."""


def drive(proposer: Proposer, verify: Callable[[Sequence[Proposal]], Sequence[LoopDesign]], *, budget: int | None,
          batch: int, first: int | None = None) -> list[LoopDesign]:  # fmt: skip
    """Ask ``proposer`` for designs, ``verify`` them (solve and judge) and tell it, until ``budget``
    designs are verified (None: no limit but the proposer's own) or it proposes none; ``batch``
    designs at a time, ``first`` (default ``batch``) the first time. Returns the verified designs
    in order."""
    if (budget is not None and budget < 0) or batch < 1 or (first is not None and first < 1):
        raise ValueError(f"budget {budget}, batch {batch}, first {first} are not allowed: expected budget >= 0 "
                         "and batches >= 1")  # fmt: skip
    verified: list[LoopDesign] = []
    while budget is None or len(verified) < budget:
        left = None if budget is None else budget - len(verified)
        count = batch if verified or first is None else first
        proposals = proposer.ask(count if left is None else min(count, left))[:left]
        if not proposals:
            break
        designs = list(verify(proposals))
        if len(designs) != len(proposals):
            raise RuntimeError(f"verify gave {len(designs)} designs for {len(proposals)} proposals")
        proposer.tell(designs)
        verified += designs
    return verified


def _unit(ring: Sequence[Any], values: Mapping[str, float]) -> tuple[float, ...]:
    """A design's point (r,) in the unit cube of the ring variables."""
    return tuple(float(v.to_unit(np.array([values[v.path]]))[0]) for v in ring)


def proposal_at(ring: Sequence[Any], unit: NDArray, member: str) -> Proposal:
    """The proposal of the unit-cube point ``unit`` (r,) of the ring variables ``ring``, chosen by ``member``."""
    values = {v.path: float(v.from_unit(np.array([unit[k]]))[0]) for k, v in enumerate(ring)}
    return Proposal(tuple(map(float, unit)), values, member)


class OptunaProposer:
    """An Optuna sampler behind the contract: each design asked is a trial of an in-memory study of
    the ring variables ``ring`` (their bounds, log-scaled where they are) and the ``objectives``'
    directions; a verified design is told its objectives and, as Optuna constraints, its verdict's
    relative violations (a failed solve: a FAIL trial). ``enqueue``: ring values to ask first
    (the default design, say). The study is ``study``."""

    def __init__(self, sampler: Any, ring: Sequence[Any], objectives: Sequence[Objective], *,
                 enqueue: Sequence[Mapping[str, float]] = (), member: str = "optuna") -> None:  # fmt: skip
        import optuna

        self.ring, self.objectives, self.member = tuple(ring), tuple(objectives), member
        self.distributions = {v.path: optuna.distributions.FloatDistribution(v.low, v.high, log=v.log_scale)
                              for v in self.ring}  # fmt: skip
        self.study = optuna.create_study(directions=[o.direction.value for o in self.objectives], sampler=sampler)
        for params in enqueue:
            self.study.enqueue_trial(dict(params))
        self._asked: list[Any] = []

    def ask(self, count: int) -> list[Proposal]:
        trials = [self.study.ask(self.distributions) for _ in range(count)]
        self._asked += trials
        return [Proposal(_unit(self.ring, t.params), dict(t.params), self.member) for t in trials]

    def tell(self, designs: Sequence[LoopDesign]) -> None:
        import optuna

        told, self._asked = self._asked[: len(designs)], self._asked[len(designs) :]
        for trial, design in zip(told, designs, strict=True):
            if not design.verdict.ok:
                self.study.tell(trial, state=optuna.trial.TrialState.FAIL)
                continue
            for label, violation in design.verdict.violations.items():
                trial.set_constraint(label, violation)
            self.study.tell(trial, [design.verdict.objectives[o.name] for o in self.objectives])


class _Done(Exception):
    """The callback optimiser is to stop: the caller asks no more."""


class CallbackProposer:
    """An optimiser that calls its objective itself (scipy.optimize.minimize, say) behind the
    contract. ``run(evaluate)`` is the optimiser: it calls ``evaluate(points)`` with unit-cube
    points (n, r) and gets back their verified designs; it runs in a thread of its own, lock-step
    with the caller (one side waits while the other works), so its calls are the same as in a
    direct run. ``ask`` returns the points of its next call (whatever ``count``), none once ``run``
    has returned; ``ring`` maps points to ring values."""

    def __init__(self, run: Callable[[Callable[[NDArray], list[LoopDesign]]], None], ring: Sequence[Any], *,
                 member: str = "callback") -> None:  # fmt: skip
        self.ring, self.member = tuple(ring), member
        self._run = run
        self._requests: queue.Queue = queue.Queue(maxsize=1)
        self._answers: queue.Queue = queue.Queue(maxsize=1)
        self._thread: threading.Thread | None = None
        self._finished = False
        self.error: BaseException | None = None

    def _evaluate(self, points: NDArray) -> list[LoopDesign]:
        self._requests.put(np.atleast_2d(np.asarray(points, dtype=float)))
        answer = self._answers.get()
        if answer is None:
            raise _Done
        return answer

    def _main(self) -> None:
        try:
            self._run(self._evaluate)
        except _Done:
            pass
        except BaseException as error:  # handed to the caller's next ask
            self.error = error
        finally:
            self._requests.put(None)

    def ask(self, count: int) -> list[Proposal]:
        if self._finished:
            return []
        if self._thread is None:
            self._thread = threading.Thread(target=self._main, daemon=True)
            self._thread.start()
        points = self._requests.get()
        if points is None:
            self._finished = True
            self._thread.join()
            if self.error is not None:
                raise self.error
            return []
        return [proposal_at(self.ring, u, self.member) for u in points]

    def tell(self, designs: Sequence[LoopDesign]) -> None:
        self._answers.put(list(designs))

    def close(self) -> None:
        """Stop the optimiser where it waits (after the caller's last tell): its thread ends."""
        if self._thread is not None and not self._finished:
            while self._requests.get() is not None:  # each request the optimiser still makes is refused
                self._answers.put(None)
            self._finished = True
            self._thread.join()


class SearchProposer:
    """The surrogate's NSGA-II search (pipelines.optimization.search.search) behind the contract:
    each ask searches ``surrogate`` afresh (``n_trials`` trials, seed ``seed`` plus the asks before)
    and proposes ``count`` designs of its predicted feasible front that no earlier ask proposed,
    spread along the front (pipelines.optimization.pareto.select_candidates; with one objective,
    apart in the design), none once the search finds no feasible design. The surrogate is fixed:
    tell has nothing to learn (to learn from the solver, refit it and make another proposer, or
    use the loop). ``operating``, ``constraints``, ``objectives``, ``k_sigma`` and ``failure`` as
    search takes them."""

    def __init__(self, surrogate: Any, *, operating: Sequence[Any], constraints: Sequence[Any],
                 objectives: Sequence[Objective], k_sigma: float = 1.0, n_trials: int = 2000, seed: int = 0,
                 failure: Any = None) -> None:  # fmt: skip
        from pipelines.optimization.problem import ring_variables

        self.surrogate, self.operating, self.constraints = surrogate, tuple(operating), tuple(constraints)
        self.objectives, self.k_sigma, self.n_trials, self.seed = tuple(objectives), k_sigma, n_trials, seed
        self.failure = failure
        self.ring = tuple(ring_variables(surrogate.space))
        self._asks = 0
        self._proposed: set[tuple[float, ...]] = set()

    def ask(self, count: int) -> list[Proposal]:
        from pipelines.optimization.pareto import select_candidates
        from pipelines.optimization.search import NoFeasibleDesign, search

        try:
            result = search(self.surrogate, operating=self.operating, constraints=self.constraints,
                            objectives=self.objectives, k_sigma=self.k_sigma, n_trials=self.n_trials,
                            seed=self.seed + self._asks, failure=self.failure)  # fmt: skip
        except NoFeasibleDesign:
            return []
        finally:
            self._asks += 1
        paths = [v.path for v in self.ring]
        front = result.front
        fresh = front[[tuple(map(float, row)) not in self._proposed for row in front[paths].to_numpy()]]
        if fresh.empty:
            return []
        picked = select_candidates(fresh.reset_index(drop=True), max(count, len(self.objectives)), self.objectives,
                                   variables=self.ring)  # fmt: skip
        proposals = []
        for _, row in picked.head(count).iterrows():
            ring = {path: float(row[path]) for path in paths}
            self._proposed.add(tuple(ring.values()))
            predicted = {o.name: float(row[f"{o.name}_mean"]) for o in self.objectives}
            proposals.append(Proposal(_unit(self.ring, ring), ring, "surrogate search", sampled=dict(predicted),
                                      predicted=predicted, predicted_feasible=True))  # fmt: skip
        return proposals

    def tell(self, designs: Sequence[LoopDesign]) -> None:
        """Nothing to learn: the surrogate is fixed."""
