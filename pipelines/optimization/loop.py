"""The closed optimisation loop behind `tlocr optimize`: learn from every solver run, choose where to run next.

A trust-region Bayesian optimisation in the manner of TuRBO and SCBO (Eriksson et al. 2019,
"Scalable global optimization via local Bayesian optimization"; Eriksson and Poloczek 2021,
"Scalable constrained Bayesian optimization"), with a trust-region step on the model's mean whose
size follows the ratio of verified to predicted decrease (TREGO, Diouane et al. 2023). The model of
the region (``LoopOptions.model``) is a Gaussian process per output (surrogate.region_gp, the
default) or a cross-validated MLP ensemble (surrogate.scalar_ensemble); both give a mean, a spread
and members that are draws of the posterior. One run of :func:`optimize`:

1. the default design is solved at the operating points (rows of source "reference"): the
   verified values every comparison and the default constraints use, and the first centre of the
   trust region;
2. while the dataset has fewer usable rows than the model needs (``initial``), designs of a
   scrambled Sobol' sample of the first trust region are solved;
3. per round, until ``budget`` solver runs are spent: the model of the objectives and the
   constrained outputs is refitted on every usable row of the dataset (any operating point: the
   operating variables are inputs), starting from the previous round's fit, its spread calibrated
   on the loop's own record of predictions made before their solves; a failure classifier is
   fitted on the dataset's failed rows; ``batch`` designs are chosen (:func:`choose`): with two or
   more, the first by the model's mean in the step's box with each constraint backed off by
   BACKOFF standard deviations, the second by constrained expected improvement over the whole
   cube (two objectives: of the verified front's hypervolume), the others each by one member
   (Thompson sampling), each as the best of
   ``candidates`` random designs in its box (the least violating when none is predicted
   feasible), polished by SLSQP on the same predictions; they are solved side by side (source
   "optimisation"); the trust region moves to the best verified design, doubles after
   SUCCESS_TOLERANCE rounds that improved it, halves after ``failure_tolerance`` rounds that did
   not, and starts again at its first size below LENGTH_MIN; the step's box doubles when the mean's
   design reached RATIO_GOOD of its predicted decrease and halves below RATIO_POOR;
4. the report: verified against predicted values, the improvement over the default design and
   over the best initial design at the same operating points, the best value against solver runs,
   the trust region's size, PNG plots and Sobol sensitivities of the last model. All in the MLflow
   experiment "tlocr-optimization".

With ``LoopOptions.gradients`` every run also computes the solver's derivatives (its tangent,
docs/model.md 3.9.8; the dataset holds them), the model needs two usable rows instead of d + 2,
and the round's first designs (the initial designs' too) are the next points scipy's SLSQP asks
for on the solver's values and gradients from the default design (pipelines.optimization.sqp), in
place of the model's: with one objective, its SLSQP's next point in place of the mean's design;
with two, the front walk's, one per ray running (rays from the default design's objectives,
their directions bisected), as many as the batch holds; one objective's SLSQP starts again
from the model's design of least value plus violation far from the basins found once it has
converged (pipelines.optimization.sqp.restart). The model chooses the designs the SQP leaves, and
all of them once every problem has converged.

Two objectives are scalarised per chosen design by a random augmented Chebyshev weighting of the
objectives relative to the default design (ParEGO, Knowles 2006), and the region's "improved" is
then a growth of the verified front's hypervolume. Objectives are minimised or maximised
(Objective.direction): every comparison reads ``sign * value``, lower is better. While no verified
design meets the constraints, the best design is the one of least total relative violation.

The loop record (``loop.json`` in the output folder, written atomically after every step) holds
the settings, the reference, the finished rounds and the trust region; the model of the last fit
is kept in ``model/``. Every verified design is also a trial of an Optuna study (``study.log`` in
the output folder, or the user's storage: pipelines.optimization.study), for Optuna's own tools. A
round's chosen designs are recorded before they are solved: a rerun with the same settings solves
the ones missing (the stored ones are not solved again) and goes on.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipelines.optimization.acquisition import choose, recorded_prediction, sobol_points
from pipelines.optimization.members import SQP
from pipelines.optimization.options import LoopOptions
from pipelines.optimization.problem import Constraint, Objective
from pipelines.optimization.proposer import drive
from pipelines.optimization.record import LoopDesign, Proposal, Solve, history, reference_solve
from pipelines.optimization.report import LoopReport, write_report
from pipelines.optimization.trust_region import TrustRegion, box, failure_tolerance
from pipelines.optimization.verdicts import (
    best_design,
    front_volume,
    improves,
    judge,
    progress_score,
    scalarise,
    spread_scale,
    verified_entries,
)

__all__ = [
    "OPTIMIZATION_EXPERIMENT",
    "LoopOptions",
    "LoopReport",
    "optimize",
]

OPTIMIZATION_EXPERIMENT = "tlocr-optimization"
RECORD = "loop.json"
MODEL = "model"
STUDY = "study.log"

# The fit's learning rate: full batches of at most a few hundred rows take a larger step than the
# surrogate's minibatches of 64 (surrogate.ensemble_training.TrainConfig's 3e-3).
LEARNING_RATE = 1e-2


# -- the loop -----------------------------------------------------------------------------------


def _write_record(out: Path, record: dict[str, Any]) -> None:
    from hifi_solver.files import write_atomic

    write_atomic(out / RECORD, json.dumps(record, indent=1, default=float))


def loop_outputs(objectives: Sequence[Objective], constraints: Sequence[Constraint] | None) -> list[str]:
    """The solver outputs the loop keeps per verified design and models: the objectives, the
    default constraints' outputs (the defaults may be chosen) and whatever a given constraint reads."""
    from pipelines.optimization.problem import DEFAULT_CONSTRAINED

    return sorted({o.name for o in objectives} | set(DEFAULT_CONSTRAINED) | {c.name for c in constraints or ()})


def _check_outputs(objectives: Sequence[Objective], constraints: Sequence[Constraint] | None) -> None:
    """Every objective and constraint names a summary scalar of the solver (before anything runs)."""
    from hifi_solver import outputs

    known = outputs.scalar_names()
    for kind, names in (
        ("objective", [o.name for o in objectives]),
        ("constraint", [c.name for c in constraints or ()]),
    ):
        unknown = [name for name in names if name not in known]
        if unknown:
            raise ValueError(f"{kind} {', '.join(unknown)} is not allowed: expected one of {', '.join(known)}")


def optimize(
    data_dir: str | Path,
    options: LoopOptions,
    *,
    out: str | Path,
    tracking_uri: str | None = None,
    log: Callable[[str], None] = print,
    simulate: Any = None,
    study_storage: str | Path | None = None,
    study_name: str | None = None,
) -> LoopReport:
    """Run (or resume) the loop on the dataset at ``data_dir`` (it grows); writes to ``out``.

    Every verified design is also a trial of the Optuna study ``study_name`` (default the name
    of ``out``) in ``study_storage`` (pipelines.optimization.study: a database URL or a journal file;
    default ``out``/study.log). The stages: check the options against the dataset, open (or
    resume) the record and the study, run the rounds (:class:`_Loop`), write the report and log
    it to MLflow."""
    from dataset.runner import SolverPool, check_workers
    from hifi_solver.files import output_folder
    from pipelines.optimization import study as studies
    from pipelines.optimization.problem import parse_operating
    from pipelines.tracking import start_run
    from pipelines.tracking import tracking_uri as resolve_uri

    _check_outputs(options.objectives, options.constraints)
    data_dir, out = Path(data_dir), Path(out)
    if study_storage is not None:
        studies.check_study_storage(study_storage)  # before anything is written
    uri = resolve_uri(tracking_uri)
    space, points = _open_store(data_dir, list(options.operating), log, gradients=options.gradients)
    operating = parse_operating(points, space)
    workers = check_workers(options.workers)
    batch = options.batch or workers
    settings = options.settings() | {"data": str(data_dir.resolve()), "batch": batch}
    record = _open_record(out, settings, log)
    names = loop_outputs(options.objectives, options.constraints)

    where = out / STUDY if study_storage is None else study_storage
    with output_folder(out):
        study = studies.open_study(studies.study_storage(where), study_name or out.resolve().name, options.objectives,
                                   settings)  # fmt: skip
        with start_run(OPTIMIZATION_EXPERIMENT, uri=uri, run_name=f"optimize {data_dir.name}",
                       run_id=record.get("run_id")) as mlflow, SolverPool(workers) as pool:  # fmt: skip
            record["run_id"] = mlflow.active_run().info.run_id
            mlflow.set_tags({"data": str(data_dir.resolve()), "operating": "; ".join(map(str, operating))})
            loop = _Loop(out, options, space, operating, names, batch, record, log=log, mlflow=mlflow,
                         data_dir=data_dir, pool=pool, simulate=simulate, study=study)  # fmt: skip
            loop.run()
            model = _load_model(out / MODEL, options.model) if (out / MODEL).exists() else None  # the last fit
            report = write_report(record, options, loop.constraints, operating, space, data_dir, out, model)
            report.study = f"{study.study_name!r} in {where}"
            _log_outcome(mlflow, report, out)
    return report


def _open_store(data_dir: Path, operating: list[str], log: Callable[[str], None], *,
                gradients: bool = False) -> tuple[Any, list[str]]:  # fmt: skip
    """The dataset's space and the operating points' assignments (``--operating``) without the
    conditions that the space does not vary (search.split_conditions). Where ``data_dir`` holds no
    store yet, it begins one: the default space's ring variables, on the default case with those
    conditions set, and no rows (the loop's runs are all it will hold). A condition that differs
    from an existing store's base case is refused (its rows were all run at the store's value). With
    ``gradients`` a new store holds the sensitivities of its rows, and an existing one must."""
    from dataset.design_space import DesignSpace
    from dataset.store import METADATA, StoreWriter, base_case, new_metadata, read_metadata
    from hifi_solver.case import default_case
    from pipelines.optimization.problem import parse_operating, ring_space, split_conditions

    if (data_dir / METADATA).is_file():
        metadata = read_metadata(data_dir)
        space = DesignSpace.from_dict(metadata["space"])
        points, conditions = split_conditions(operating, space)
        base = base_case(metadata, str(data_dir))
        for path, value in conditions.items():
            if base.get(path) != value:
                raise ValueError(f"operating {path} = {value!r} is not allowed: every design of the dataset {data_dir} "
                                 f"ran at {path} = {base.get(path)!r} (its space does not vary it); give a new --data "
                                 "folder to optimise at another value")  # fmt: skip
        if gradients and not metadata.get("sensitivities"):
            raise ValueError(f"gradients: the dataset {data_dir} holds no sensitivities (the solver's derivatives); "
                             "give a new --data folder, or one made by tlocr generate --sensitivities")  # fmt: skip
        return space, points
    space = ring_space()
    points, conditions = split_conditions(operating, space)
    parse_operating(points, space)  # refused before the store is begun
    metadata = new_metadata(space, default_case().replace(**conditions), 0, [], sensitivities=gradients)
    with StoreWriter(data_dir, metadata):
        pass
    held = ", ".join(f"{path} = {value!r}" for path, value in conditions.items()) or "the default case"
    log(f"a new dataset of the {space.dimension} ring variables in {data_dir}, at {held}")
    return space, points


def _open_record(out: Path, settings: dict[str, Any], log: Callable[[str], None]) -> dict[str, Any]:
    """A new record for ``out``, or the one a run with the same ``settings`` left there."""
    if not (out / RECORD).exists():
        return {"settings": settings, "rounds": []}
    record = json.loads((out / RECORD).read_text())
    if record["settings"] != settings:
        changed = sorted(k for k in set(settings) | set(record["settings"])
                         if settings.get(k) != record["settings"].get(k))  # fmt: skip
        raise ValueError(f"{out / RECORD} was made with other settings ({', '.join(changed)}); "
                         "use another --out or the same options")  # fmt: skip
    log(f"resuming {out}: {len(record['rounds'])} round(s) finished")
    return record


def _log_outcome(mlflow: Any, report: LoopReport, out: Path) -> None:
    """The report, its plots, the record and the loop's model as artifacts of the run."""
    for path in report.plots:
        mlflow.log_artifact(str(path), "plots")
    mlflow.log_artifact(str(out / RECORD))
    mlflow.log_artifact(str(out / "report.md"))
    if (out / STUDY).exists():
        mlflow.log_artifact(str(out / STUDY))
    if (out / MODEL).exists():
        mlflow.log_artifacts(str(out / MODEL), MODEL)
    if report.improvement_over_default is not None:
        mlflow.log_metric("improvement_over_default", report.improvement_over_default)


class _Loop:
    """The state of one run of :func:`optimize` between its steps (the record is the persistent part)."""

    def __init__(self, out: Path, options: LoopOptions, space: Any, operating: Sequence[Any], names: Sequence[str],
                 batch: int, record: dict[str, Any], *, log: Callable[[str], None], mlflow: Any,
                 data_dir: Path | None = None, pool: Any = None, simulate: Any = None,
                 study: Any = None) -> None:  # fmt: skip
        """``out``: the folder of the model of the last fit; ``record``: the loop's record (changed in
        place); ``mlflow``: where rounds log their metrics. The driver (:meth:`run`) solves into the
        dataset at ``data_dir`` on ``pool`` (``simulate``: the solver, None the real one) and keeps
        the Optuna ``study`` of its verified designs; a study sampler drives the steps itself
        (pipelines.optimization.sampler)."""
        from pipelines.optimization.problem import ring_variables

        self.data_dir, self.out, self.options, self.space, self.operating = data_dir, out, options, space, operating
        self.names, self.batch, self.record, self.pool, self.simulate = names, batch, record, pool, simulate
        self.log, self.mlflow, self.study = log, mlflow, study
        self.ring = ring_variables(space)
        self.objectives = options.objectives
        self.constraints: tuple[Constraint, ...] = ()
        self.prepared = False
        self.pace_origin: tuple[float, int] | None = None  # (time, runs) at this session's first round
        self._opened: dict[str, Any] | None = None  # the round asked last (ask), until it is told

    # -- steps --

    def run(self) -> None:
        """Solve the reference where the record lacks it, finish an open round, then the rounds up to the budget."""
        if "reference" not in self.record:
            self.log("solving the default design at the operating points (the reference)")
            default = np.array([[v.default for v in self.ring]])
            self.set_reference(self._verify(default, "reference")[0])
            self.mlflow.log_params({f"option.{k}": v for k, v in self.record["settings"].items()})
        self.prepare()
        if "open_round" in self.record:
            self._finish_round(self.record["open_round"])
        drive(self, self._verified, budget=None, batch=self.batch)

    # -- the proposer contract (pipelines.optimization.proposer) --

    def ask(self, count: int) -> list[Proposal]:
        """The next round's designs (:meth:`open_round`, recorded before they are solved; a round
        is the loop's ``batch``, the initial sample's larger), none once the budget is spent."""
        if self._runs() >= self.options.budget:
            return []
        self._opened = self.open_round()
        return [Proposal.from_json(d) for d in self._opened["designs"]]

    def tell(self, designs: Sequence[LoopDesign]) -> None:
        """Close the round asked last (:meth:`close_round`) with its verified designs."""
        opened, self._opened = self._opened, None
        self.close_round(opened, [d.solve for d in designs], [d.solved for d in designs])

    def set_reference(self, reference: Solve) -> None:
        """Record the default design's solve (:func:`verified_entries`) and the first region."""
        if not reference.ok:
            raise RuntimeError("the default design's solve failed at the operating points; no reference")
        self.record["reference"] = reference.to_json()
        self.record["region"] = asdict(TrustRegion())
        self._save()

    def prepare(self) -> None:
        """The constraints (given, or the default ones from the reference) and the reference's
        objectives, for the steps after the reference."""
        from pipelines.optimization.problem import default_constraints, worst

        reference = reference_solve(self.record).values
        worst_values = {name: worst(name, reference[name]) for name in self.names}  # over the operating points
        self.constraints = (self.options.constraints if self.options.constraints is not None
                            else default_constraints(worst_values))  # fmt: skip
        self.record["constraints"] = [c.describe() for c in self.constraints]
        self._sync_study()  # a kill after a record's write left its designs out of the study
        self.reference_objectives = np.array([np.mean(reference[o.name]) for o in self.objectives])

    def _runs(self) -> int:
        return sum(1 for r in self.record["rounds"] for d in r["designs"] if d["solved"])

    def _history(self) -> list[LoopDesign]:
        """The reference (the default design) and every verified design, in the order verified."""
        solve = reference_solve(self.record)
        unit = tuple(float(v.to_unit(np.array([v.default]))[0]) for v in self.ring)
        reference = LoopDesign(unit, solve, judge(solve, self.objectives, self.constraints))
        return [reference, *history(self.record)]

    def open_round(self) -> dict[str, Any]:
        """Choose the next round's designs and record them as the open round (not yet solved)."""
        from pipelines.optimization.failure import FailureClassifier
        from pipelines.optimization.problem import design_matrix
        from surrogate.scalar_ensemble import usable_rows
        from surrogate.threads import fixed_threads

        options, number = self.options, len(self.record["rounds"])
        history = self._history()
        region = TrustRegion(**self.record["region"])
        count = min(self.batch, options.budget - self._runs())
        rng = np.random.default_rng([options.seed, number])
        designs = self._designs()
        sqp = options.gradients
        # With the solver's gradients the SQP takes the steps: the model needs two rows, not d + 2.
        needed = options.initial if options.initial is not None else 2 if sqp else self.space.dimension + 2
        usable = len(usable_rows(designs, self.names)) if len(designs) else 0
        missing = needed - usable if number == 0 else 0
        best_unit = np.asarray(self._centre(history, None), dtype=float)
        paths = [v.path for v in self.ring]
        walk = self._walk(history, count) if sqp else []
        if missing > 0:
            # the walk's first points may outnumber the rows missing (two objectives: two rays at once)
            count = min(max(missing, len(walk)), options.budget - self._runs())
            low, high = box(best_unit, region.length)
            unit = low + (high - low) * sobol_points(len(self.ring), count, rng)
            values = np.column_stack([v.from_unit(unit[:, k]) for k, v in enumerate(self.ring)])
            chosen = [Proposal(tuple(map(float, u)), dict(zip(paths, map(float, x), strict=True)))
                      for u, x in zip(unit, values, strict=True)]  # fmt: skip
            chosen[: len(walk)] = [self._sqp_design(u, problem, None) for u, problem in walk]
            stepped = f" ({len(walk)} of them the SQP's steps)" if walk else ""
            self.log(f"round {number}: {count} designs of the first trust region before the first model{stepped}")
            kind, fit = "initial", {}
        else:
            best_values = np.array([[v.from_unit(best_unit[k : k + 1])[0] for k, v in enumerate(self.ring)]])
            # Fitted with one thread, as everything a choice computes: SLSQP's linear algebra runs
            # on scipy's own BLAS, whose results on two threads differ in their last bits (issue
            # 17), and a small GP's fit is faster on one thread than on two.
            with fixed_threads():
                model = self._fit(designs, history, design_matrix(self.space, best_values, self.operating[:1])[0],
                                  number)  # fmt: skip
                model.save(self.out / MODEL)
                chosen = []
                if len(walk) < count:  # the model chooses what the SQP's steps leave
                    failure = FailureClassifier.fit(designs, self.space)
                    chosen = self._choose(model, failure, history, region, count, rng)
                chosen[: len(walk)] = [self._sqp_design(u, problem, model) for u, problem in walk]
            kind, fit = "thompson", model.info
            # which SLSQP asks (a restart shows as "..., start k": pipelines.optimization.sqp.restart)
            asking = f" ({len(walk)} of them the SQP's steps: {', '.join(p.label for _, p in walk)})" if walk else ""
            self.log(f"round {number}: {_describe_fit(self.options.model, fit)}; region {region.length:.3g}; "
                     f"verifying {len(chosen)} designs{asking}")  # fmt: skip
        opened = {"round": number, "kind": kind, "model": fit, "region": asdict(region),
                  "designs": [c.to_json() for c in chosen]}  # fmt: skip
        self.record["open_round"] = opened  # a kill while solving leaves these to the rerun
        self._save()
        return opened

    def _walk(self, history: Sequence[LoopDesign], count: int) -> list[tuple[NDArray, Any]]:
        """Up to ``count`` next points of the SQP on the solver (pipelines.optimization.sqp.front_walk,
        from the default design), each with the problem that asks for it."""
        from pipelines.optimization.sqp import front_walk
        from surrogate.threads import fixed_threads

        start = np.asarray(history[0].unit, dtype=float)  # the reference's
        with fixed_threads():  # one thread, as every choice: the same bits in every round and on resume
            return front_walk(history, start, self.objectives, self.constraints, self.ring,
                              self.reference_objectives, count)  # fmt: skip

    def _sqp_design(self, unit: NDArray, problem: Any, model: Any) -> Proposal:
        """The round design of the SQP's point ``unit`` (r,) of ``problem`` (its label recorded),
        with ``model``'s prediction there where there is a model."""
        from pipelines.optimization.problem import design_matrix

        values = np.array([v.from_unit(unit[k : k + 1])[0] for k, v in enumerate(self.ring)])
        ring = dict(zip([v.path for v in self.ring], map(float, values), strict=True))
        if model is None:
            return Proposal(tuple(map(float, unit)), ring, SQP, problem=problem.label)
        # the model's prediction before the solve, as for every design it could judge
        prediction = model.predict(design_matrix(self.space, values[None, :], self.operating))
        predicted = {o.name: float(np.mean(prediction.mean[o.name])) for o in self.objectives}
        return Proposal(tuple(map(float, unit)), ring, SQP, sampled=dict(predicted), predicted=predicted,
                        prediction=recorded_prediction(model, prediction), problem=problem.label)  # fmt: skip

    def _fit(self, designs: Any, history: Sequence[LoopDesign], centre: NDArray, number: int) -> Any:
        """The round's model of the dataset's usable rows (LoopOptions.model), started from the
        previous round's where the output folder holds one; ``centre`` (d,) [the space's units]
        the region's centre, about which a Gaussian process keeps its rows."""
        seed = self.options.seed * 1000 + number
        if self.options.model == "gp":
            from surrogate.region_gp import fit_region_gp

            previous = _load_model(self.out / MODEL, "gp")
            return fit_region_gp(designs, self.space, self.names, seed=seed, centre=centre, previous=previous,
                                 spread_scale=spread_scale(history, self.names))  # fmt: skip
        from surrogate.ensemble_training import TrainConfig
        from surrogate.scalar_ensemble import fit_scalar_ensemble

        previous = _load_model(self.out / MODEL, "ensemble")
        config = TrainConfig(max_epochs=self.options.max_epochs, patience=100 if previous is None else 50,
                             learning_rate=LEARNING_RATE, seed=seed)  # fmt: skip
        return fit_scalar_ensemble(designs, self.space, self.names, config=config, previous=previous,
                                   spread_scale=spread_scale(history, self.names))  # fmt: skip

    def _choose(self, model: Any, failure: Any, history: Sequence[LoopDesign], region: TrustRegion, count: int,
                rng: np.random.Generator) -> list[Proposal]:  # fmt: skip
        """The round's designs (:func:`choose`) about the best verified design(s) so far."""
        scale, ideal = self._scalarisation(history)
        front = reference = None
        if len(self.objectives) == 2:  # the verified front and its bound, signed and scaled as the scores
            signs = np.array([o.sign for o in self.objectives])
            front = np.array([[d.verdict.objectives[o.name] for o in self.objectives] for d in history
                              if d.verdict.feasible]).reshape(-1, 2) * signs / scale  # fmt: skip
            reference = signs * self.reference_objectives / scale
        return choose(model, space=self.space, operating=self.operating, objectives=self.objectives,
                      constraints=self.constraints, failure=failure,
                      centres=lambda weights: np.asarray(self._centre(history, (weights, scale, ideal))),
                      length=region.length, step=region.step, count=count, exploit_first=self.batch >= 2,
                      candidates=self.options.candidates, avoid=np.array([d.unit for d in history]),
                      scale=scale, ideal=ideal, rng=rng, front=front, reference=reference)  # fmt: skip

    def _scalarisation(self, history: Sequence[LoopDesign]) -> tuple[NDArray, NDArray]:
        """The scale (m,) [the objectives' units] and the ideal point (m,) [scaled] of
        :func:`scalarise` for a round after ``history``: the default design's objectives, and the
        best of each over the feasible verified designs (the default's while none is feasible)."""
        scale = np.abs(self.reference_objectives)
        feasible = [d for d in history if d.verdict.feasible]
        signs = np.array([o.sign for o in self.objectives])
        verified = np.array([[d.verdict.objectives[o.name] for o in self.objectives] for d in feasible])
        ideal = (verified * signs).min(axis=0) / scale if feasible else signs * self.reference_objectives / scale
        return scale, ideal

    def _mean_ratio(self, history: Sequence[LoopDesign], designs: Sequence[LoopDesign]) -> float | None:
        """The ratio of the verified to the predicted decrease of the round's design of the model's
        mean, in its scalarised score below the best feasible verified design's under the same
        weights (-inf when it is infeasible or its solve failed; -inf too when the mean predicted
        no decrease: the box is too large for the model to see one, or the centre is optimal in
        it). None without such a design, or while no verified design is feasible."""
        mean = [d for d in designs if d.member is None and d.proposal.weights is not None]
        feasible = [d for d in history if d.verdict.feasible]
        if not mean or not feasible:
            return None
        design = mean[0]
        scale, ideal = self._scalarisation(history)
        weights = np.asarray(design.proposal.weights)

        def score(values: Sequence[Mapping[str, float]]) -> NDArray:
            matrix = np.array([[v[o.name] for o in self.objectives] for v in values])
            return scalarise(matrix, self.objectives, scale, weights, ideal)

        best = float(score([d.verdict.objectives for d in feasible]).min())
        predicted = best - float(score([design.proposal.sampled])[0])
        if not design.verdict.feasible or predicted <= 0:
            return -math.inf
        return (best - float(score([design.verdict.objectives])[0])) / predicted

    def _finish_round(self, opened: dict[str, Any]) -> None:
        """Solve an opened round's designs (a resumed run's open round) and close it, as if asked."""
        self._opened = opened
        self.tell(self._verified([Proposal.from_json(d) for d in opened["designs"]]))

    def _verified(self, proposals: Sequence[Proposal]) -> list[LoopDesign]:
        """The designs of ``proposals`` solved into the dataset (those stored already are not solved
        again) and judged."""
        from dataset.store import stored_ids

        known = stored_ids(self.data_dir)
        ring_values = np.array([[p.ring[v.path] for v in self.ring] for p in proposals])
        solves = self._verify(ring_values, "optimisation")
        return [LoopDesign(p.unit, s, judge(s, self.objectives, self.constraints), p, not set(s.ids) <= known)
                for p, s in zip(proposals, solves, strict=True)]  # fmt: skip

    def close_round(self, opened: dict[str, Any], verified: Sequence[Solve], solved: Sequence[bool]) -> None:
        """Judge an opened round's ``verified`` designs (:func:`verified_entries`; ``solved``: whether each
        was a new solver run), move the region, record the round."""
        history = self._history()
        before = progress_score(history, self.objectives, self.reference_objectives)
        designs = [LoopDesign(tuple(map(float, design["unit"])), v, judge(v, self.objectives, self.constraints),
                              Proposal.from_json(design), bool(new))
                   for design, v, new in zip(opened["designs"], verified, solved, strict=True)]  # fmt: skip
        self.record.pop("open_round", None)
        after = progress_score(history + designs, self.objectives, self.reference_objectives)
        improved = improves(before, after)
        region = TrustRegion(**opened["region"])
        ratio = None
        if opened["kind"] == "thompson":
            ratio = self._mean_ratio(history, designs)
            region = region.after(improved, failure_tolerance(len(self.ring), self.batch), ratio)
        entry = opened | {"designs": [d.to_json() for d in designs], "improved": improved,
                          "mean_ratio": ratio}  # fmt: skip
        self.record["rounds"].append(entry)
        self.record["region"] = asdict(region)
        self._save()
        self._sync_study()
        self._log_round(entry, history + designs, region)

    # -- where the loop keeps its state and reads its runs (a study sampler keeps them elsewhere) --

    def _designs(self) -> Any:
        """The dataset's designs (a loaded dataset's, no curves): the rows the model learns from."""
        from dataset.store import load_dataset

        return load_dataset(self.data_dir, curves=False).designs

    def _save(self) -> None:
        _write_record(self.out, self.record)

    def _sync_study(self) -> None:
        from pipelines.optimization.study import sync_study

        sync_study(self.study, self.record, self.ring, self.objectives, self.constraints)

    def _log_round(self, entry: dict[str, Any], history: Sequence[LoopDesign], region: TrustRegion) -> None:
        runs = self._runs()
        first = self.objectives[0]
        best = best_design(history, first)
        metrics = {"region_length": region.length, "runs": runs}
        if best is not None:
            metrics[f"best_{first.name}"] = best.verdict.objectives[first.name]
        if len(self.objectives) == 2:
            metrics["hypervolume"] = front_volume(history, self.objectives, self.reference_objectives)
        self.mlflow.log_metrics(metrics, step=runs)
        shown = "none feasible" if best is None else f"{best.verdict.objectives[first.name]:.6g}"
        if len(self.objectives) == 2:  # the region's verdict is the front's, not the first objective's
            grew = "grew" if entry["improved"] else "did not grow"
            verdict = f"front hypervolume {metrics['hypervolume']:.4g}, {grew}"
        else:
            verdict = "improved" if entry["improved"] else "no improvement"
        self.log(f"round {entry['round']}: {runs}/{self.options.budget} runs, best feasible {first.name} {shown}, "
                 f"{verdict}; region {region.length:.3g}{self._pace(runs)}")  # fmt: skip

    def _pace(self, runs: int) -> str:
        """The rate of this session's solver runs and the time left to the budget at that rate."""
        if self.pace_origin is None:  # the first round of this session sets the origin
            self.pace_origin = (time.perf_counter(), runs)
            return ""
        elapsed, done = time.perf_counter() - self.pace_origin[0], runs - self.pace_origin[1]
        if done <= 0 or elapsed <= 0:
            return ""
        left = max(self.options.budget - runs, 0) * elapsed / done
        return f"; {3600 * done / elapsed:.0f} runs/hour, about {left:.0f} s left"

    def _centre(self, history: Sequence[LoopDesign], scalarisation: tuple | None) -> tuple[float, ...]:
        """The region's centre (unit cube): the feasible verified design of the best score (for
        ``scalarisation`` (weights, scale, ideal) of two objectives, else the first objective),
        or the least violating one while none is feasible."""
        feasible = [d for d in history if d.verdict.feasible]
        if not feasible:
            return min(history, key=lambda d: d.verdict.violation).unit
        values = np.array([[d.verdict.objectives[o.name] for o in self.objectives] for d in feasible])
        if scalarisation is None or len(self.objectives) == 1:
            score = values[:, 0] * self.objectives[0].sign
        else:
            weights, scale, ideal = scalarisation
            score = scalarise(values, self.objectives, scale, weights, ideal)
        return feasible[int(np.argmin(score))].unit

    def _verify(self, ring_values: NDArray, source: str) -> list[Solve]:
        from dataset.runner import add_designs
        from pipelines.optimization.problem import design_matrix

        values = design_matrix(self.space, ring_values, self.operating)
        # The surface tables are built (or loaded) before the first batch; every later batch finds
        # them in the cache, and preparing again would cost a second or more a round.
        options = {} if not self.prepared else {"prepare": None}
        rows = add_designs(self.data_dir, values, source=source, simulate=self.simulate, pool=self.pool, **options)
        self.prepared = True
        paths = [v.path for v in self.ring] if self.options.gradients else []
        return verified_entries(rows, self.names, len(self.operating), paths)


def _load_model(directory: Path, kind: str) -> Any:
    """The loop's model of ``kind`` (MODELS) saved in ``directory``, or None where there is none."""
    if kind == "gp":
        from surrogate.region_gp import RegionGP as Model
    else:
        from surrogate.scalar_ensemble import ScalarEnsemble as Model
    return Model.load(directory) if Model.saved_in(directory) else None


def _describe_fit(model: str, fit: dict[str, Any]) -> str:
    """A round's model in a few words, from its ``info``."""
    if model == "gp":
        noisy = [f"{name} {noise:.2g}" for name, noise in fit["noise"].items() if noise > 1e-4]
        return f"Gaussian processes of {fit['rows']} rows (noise above 1e-4: {', '.join(noisy) or 'none'})"
    return f"model of {fit['rows']} rows ({fit['epochs']} epochs, held-out RMSE {fit['held_out_rmse']:.3g})"
