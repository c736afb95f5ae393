"""The closed optimisation loop behind `tlocr optimize`: search the surrogate, prove with the solver, retrain.

One run of :func:`optimize`:

1. the default design is solved at the operating points (rows of source "reference"): the
   verified values every comparison and the default constraints use;
2. per round: a model (the given one, or the champion, in round 0; then one retrained on the
   grown dataset), a failure classifier from the dataset's failed rows, an NSGA-II study on the
   surrogate (pipelines.optimize.search; one study per round in one Optuna journal file), K
   diverse candidates from the predicted front, solved by the high-fidelity solver through the
   dataset runner into the dataset (source "optimisation"). When no trial is predicted feasible:
   "no feasible design" (NoFeasibleDesign) if no verified design, the default included, meets
   the constraints; otherwise the K least violating trials are verified instead;
3. stop after R rounds or when the verified front's hypervolume stops growing;
4. the report: verified against predicted values, the improvement over the default design and
   over the best initial design at the same operating points, hypervolume and surrogate error per
   round, PNG plots and Sobol sensitivities. All in the MLflow experiment "tlocr-optimization".

The loop record (``loop.json`` in the output folder, written atomically after every step) holds
the settings, the reference, per finished round the model, study and candidate ids, and the
model retrained for the open round: a rerun with the same settings skips the finished rounds,
searches the open round with that model rather than training it again, and resumes its study
from the journal.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.optimize import DEFAULT_OBJECTIVES, Constraint, Objective

__all__ = ["OPTIMIZATION_EXPERIMENT", "LoopOptions", "optimize", "parse_constraint"]

OPTIMIZATION_EXPERIMENT = "tlocr-optimization"
RECORD = "loop.json"
JOURNAL = "studies.journal"


@dataclass(frozen=True)
class LoopOptions:
    """Settings of a loop: ``trials`` per round's study, ``verify`` candidates per round, ``rounds``
    at most; constraints on mean + ``k_sigma`` std; ``constraints`` None for the defaults (the
    default design's verified values); ``operating`` as `--operating` items; ``hpo_trials`` and
    ``max_epochs`` of the retraining."""

    trials: int = 2000
    verify: int = 6
    rounds: int = 2
    k_sigma: float = 1.0
    seed: int = 0
    objectives: tuple[Objective, ...] = DEFAULT_OBJECTIVES
    constraints: tuple[Constraint, ...] | None = None
    operating: tuple[str, ...] = ()
    workers: int | None = None
    hpo_trials: int = 0
    max_epochs: int = 1000

    def __post_init__(self) -> None:
        for name, least in (("trials", 1), ("verify", 1), ("rounds", 1), ("hpo_trials", 0), ("max_epochs", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name} = {value!r} is not allowed: expected an integer >= {least}")
        if self.verify < len(self.objectives):
            raise ValueError(f"verify = {self.verify} is not allowed: expected >= {len(self.objectives)} "
                             "(the best design of each objective)")  # fmt: skip

    def settings(self) -> dict[str, Any]:
        """What a resumed loop must share with the first run (the number of workers may change)."""
        data = asdict(self)
        data.pop("workers")
        return json.loads(json.dumps(data, default=str))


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


@dataclass
class LoopReport:
    """A finished loop: the record, the best verified design and its improvements, the plot paths."""

    out: Path
    record: dict[str, Any]
    best: dict[str, Any] | None
    improvement_over_default: float | None
    improvement_over_initial: float | None
    initial_comparison: str
    plots: list[Path] = field(default_factory=list)


def _write_record(out: Path, record: dict[str, Any]) -> None:
    from hifi_solver._files import write_atomic

    write_atomic(out / RECORD, json.dumps(record, indent=1, default=float))


def _verified(rows: Sequence[dict], names: Sequence[str], points: int) -> list[dict[str, float]]:
    """Per design, from its solver rows (ordered point-major, as design_matrix stacks them: every
    design at point 0, then at point 1, ...): each output's values per point (lists), the row ids,
    and ``ok``, whether every solve succeeded and converged."""
    designs = len(rows) // points
    result = []
    for j in range(designs):
        at = [rows[k * designs + j] for k in range(points)]
        ok = all(r["status"] == "ok" and r.get("converged", 0) == 1 for r in at)
        result.append({"ok": ok, "ids": [r["id"] for r in at],
                       **{name: [float(r.get(name, math.nan)) for r in at] for name in names}})  # fmt: skip
    return result


def _summarise(verified: dict[str, Any], objectives: Sequence[Objective], constraints: Sequence[Constraint]
               ) -> dict[str, Any]:  # fmt: skip
    """Objectives (mean over points) and feasibility (every constraint at every point) of a verified design."""
    summary = {o.name: float(np.mean(verified[o.name])) for o in objectives}
    feasible = verified["ok"]
    for c in constraints:
        values = np.asarray(verified[c.name])
        feasible = feasible and bool(np.all(values <= c.bound) if c.kind == "max" else np.all(values >= c.bound))
    return summary | {"feasible": bool(feasible), "ok": verified["ok"]}


def optimize(
    data_dir: str | Path,
    options: LoopOptions,
    *,
    out: str | Path,
    model_uri: str | None = None,
    tracking_uri: str | None = None,
    log: Callable[[str], None] = print,
    simulate: Any = None,
) -> LoopReport:
    """Run (or resume) the loop on the dataset at ``data_dir``; writes to ``out``."""
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    from dataset.design_space import DesignSpace
    from dataset.runner import add_designs
    from dataset.store import load_dataset, read_metadata
    from pipelines.optimize import (
        DEFAULT_CONSTRAINT_KINDS,
        FailureClassifier,
        NoFeasibleDesign,
        default_constraints,
        design_matrix,
        hypervolume_2d,
        least_violating_candidates,
        parse_operating,
        ring_variables,
        search,
        select_candidates,
    )
    from pipelines.query import CHAMPION_URI, load_model
    from pipelines.tracking import start_run
    from pipelines.tracking import tracking_uri as resolve_uri

    data_dir, out = Path(data_dir), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    uri = resolve_uri(tracking_uri)
    space = DesignSpace.from_dict(read_metadata(data_dir)["space"])
    operating = parse_operating(list(options.operating), space)
    ring = ring_variables(space)
    settings = options.settings() | {"data": str(data_dir.resolve()), "model": model_uri or CHAMPION_URI}
    record: dict[str, Any] = {"settings": settings, "rounds": []}
    if (out / RECORD).exists():
        record = json.loads((out / RECORD).read_text())
        if record["settings"] != settings:
            changed = sorted(k for k in set(settings) | set(record["settings"])
                             if settings.get(k) != record["settings"].get(k))  # fmt: skip
            raise ValueError(f"{out / RECORD} was made with other settings ({', '.join(changed)}); "
                             "use another --out or the same options")  # fmt: skip
        log(f"resuming {out}: {len(record['rounds'])} round(s) finished")
    storage = JournalStorage(JournalFileBackend(str(out / JOURNAL)))
    points = len(operating)
    # The solver outputs kept per verified design: the objectives and whatever a constraint reads.
    names = sorted({o.name for o in options.objectives} | {name for name, _ in DEFAULT_CONSTRAINT_KINDS}
                   | {c.name for c in options.constraints or ()})  # fmt: skip

    def verify(ring_values: np.ndarray, source: str) -> list[dict[str, Any]]:
        values = design_matrix(space, ring_values, operating)
        rows = add_designs(data_dir, values, source=source, workers=options.workers, simulate=simulate)
        return _verified(rows, names, points)

    with start_run(OPTIMIZATION_EXPERIMENT, uri=uri, run_name=f"optimize {data_dir.name}",
                   run_id=record.get("run_id")) as mlflow:  # fmt: skip
        record["run_id"] = mlflow.active_run().info.run_id
        mlflow.set_tags({"data": str(data_dir.resolve()), "operating": "; ".join(map(str, operating))})
        if "reference" not in record:
            log("solving the default design at the operating points (the reference)")
            default = np.array([[v.default for v in ring]])
            reference = verify(default, "reference")[0]
            if not reference["ok"]:
                raise RuntimeError("the default design's solve failed at the operating points; no reference")
            record["reference"] = reference
            _write_record(out, record)
            mlflow.log_params({f"option.{k}": v for k, v in settings.items()})
        reference = record["reference"]
        worst = {name: (min if name.startswith("moft") else max)(reference[name]) for name in names}
        constraints = tuple(options.constraints) if options.constraints is not None else default_constraints(worst)
        record["constraints"] = [c.describe() for c in constraints]
        objective_ref = np.array([np.mean(reference[o.name]) for o in options.objectives])

        for round_number in range(len(record["rounds"]), options.rounds):
            dataset = load_dataset(data_dir)
            opened = record.get("open_round", {})
            if round_number == 0:
                model = model_uri or CHAMPION_URI
            elif opened.get("round") == round_number:
                model = opened["model"]
                log(f"round {round_number}: the model retrained before the interruption, {model}")
            else:
                model = _retrain(data_dir, options, out / f"round-{round_number}" / "train", uri, log)
                record["open_round"] = {"round": round_number, "model": model}
                _write_record(out, record)
            surrogate = load_model(model, uri)
            failure = FailureClassifier.fit(dataset.designs, space)
            study_name = f"round-{round_number}"
            log(f"round {round_number}: {options.trials} trials on {model}")
            try:
                found = search(surrogate, operating=operating, constraints=constraints, objectives=options.objectives,
                               k_sigma=options.k_sigma, n_trials=options.trials, seed=options.seed + round_number,
                               failure=failure, storage=storage, study_name=study_name)  # fmt: skip
            except NoFeasibleDesign as error:
                # Only when no verified design meets the constraints may they be impossible: a
                # model that predicts nothing feasible beside a verified feasible design is wrong,
                # and the designs it finds least violating are the ones to correct it with.
                verified_feasible = [d["verified"]["feasible"] for r in record["rounds"] for d in r["designs"]]
                if not (_summarise(reference, options.objectives, constraints)["feasible"] or any(verified_feasible)):
                    mlflow.set_tag("outcome", "no feasible design")
                    raise
                n_trials, n_feasible, selection = error.n_trials, 0, "least violating"
                candidates = least_violating_candidates(error.least_violating, options.verify, ring)
                log(f"round {round_number}: {error}; a verified design meets the constraints, so verifying "
                    f"the {len(candidates)} least violating designs")  # fmt: skip
            else:
                n_trials, n_feasible, selection = found.n_trials, found.n_feasible, "front"
                candidates = select_candidates(found.front, options.verify, options.objectives, variables=ring)
                log(f"round {round_number}: {n_feasible} of {n_trials} trials feasible, front of "
                    f"{len(found.front)}; verifying {len(candidates)} candidates")  # fmt: skip
            ring_values = candidates[[v.path for v in ring]].to_numpy(dtype=float)
            verified = verify(ring_values, "optimisation")
            designs = []
            for k, v in enumerate(verified):
                summary = _summarise(v, options.objectives, constraints)
                predicted = {o.name: float(candidates[f"{o.name}_mean"].iloc[k]) for o in options.objectives}
                designs.append({"ring": dict(zip([r.path for r in ring], map(float, ring_values[k]), strict=True)),
                                "ids": v["ids"], "verified": summary, "predicted": predicted,
                                "solver": {n: v[n] for n in names}})  # fmt: skip
            errors = {o.name: float(np.median([abs(d["predicted"][o.name] - d["verified"][o.name])
                                               / abs(d["verified"][o.name]) for d in designs if d["verified"]["ok"]]
                                              or [math.nan]))
                      for o in options.objectives}  # fmt: skip
            history = [d for r in record["rounds"] for d in r["designs"]] + designs
            front = np.array([[d["verified"][o.name] for o in options.objectives] for d in history
                              if d["verified"]["feasible"]]).reshape(-1, len(options.objectives))  # fmt: skip
            volume = hypervolume_2d(front, objective_ref) if len(options.objectives) == 2 and len(front) else math.nan
            entry = {"round": round_number, "model": model, "study": study_name, "trials": n_trials,
                     "feasible_trials": n_feasible, "selection": selection,
                     "candidate_ids": [i for d in designs for i in d["ids"]], "designs": designs,
                     "median_relative_error": errors, "hypervolume": volume}  # fmt: skip
            record["rounds"].append(entry)
            record.pop("open_round", None)
            _write_record(out, record)
            mlflow.set_tags({f"round_{round_number}.model": model, f"round_{round_number}.study": study_name,
                             f"round_{round_number}.candidates": ",".join(entry["candidate_ids"])[:4000]})  # fmt: skip
            metrics = {f"median_relative_error_{k}": v for k, v in errors.items() if math.isfinite(v)}
            metrics |= {"hypervolume": volume} if math.isfinite(volume) else {}
            mlflow.log_metrics(metrics, step=round_number)
            shown = ", ".join(f"{k} {v:.3g}" for k, v in errors.items())
            log(f"round {round_number}: median relative error on the candidates: {shown}; hypervolume {volume:.4g}")
            previous = record["rounds"][-2]["hypervolume"] if len(record["rounds"]) > 1 else None
            if previous is not None and math.isfinite(volume) and not volume > previous:
                log(f"round {round_number}: the verified front stopped improving (hypervolume {volume:.4g} <= "
                    f"{previous:.4g}); stopping")  # fmt: skip
                record["stopped"] = f"hypervolume did not grow in round {round_number}"
                _write_record(out, record)
                break

        report = _report(record, options, constraints, operating, space, data_dir, out, tracking_uri=uri)
        for path in report.plots:
            mlflow.log_artifact(str(path), "plots")
        mlflow.log_artifact(str(out / RECORD))
        mlflow.log_artifact(str(out / "report.md"))
        if report.improvement_over_default is not None:
            mlflow.log_metric("improvement_over_default", report.improvement_over_default)
    return report


def _retrain(data_dir: Path, options: LoopOptions, out: Path, uri: str, log: Callable[[str], None]) -> str:
    """Retrain on the grown dataset (registered; the champion rule applies); returns the new version's URI."""
    from pipelines.train import TrainOptions, train

    report = train(data_dir, TrainOptions(hpo_trials=options.hpo_trials, max_epochs=options.max_epochs,
                                          seed=options.seed, baseline=False), out=out, tracking_uri=uri,
                   log=log)  # fmt: skip
    return report.model_uri


def _report(record: dict[str, Any], options: LoopOptions, constraints: Sequence[Constraint], operating: Sequence[Any],
            space: Any, data_dir: Path, out: Path, *, tracking_uri: str) -> LoopReport:  # fmt: skip
    """The best verified design, its improvements, report.md and the PNG plots."""
    from dataset.store import load_dataset
    from hifi_solver._files import write_atomic
    from pipelines.optimize import ring_variables

    first = options.objectives[0].name
    reference = record["reference"]
    default_value = float(np.mean(reference[first]))
    designs = [d for r in record["rounds"] for d in r["designs"]]
    feasible = [d for d in designs if d["verified"]["feasible"]]
    best = min(feasible, key=lambda d: d["verified"][first]) if feasible else None
    over_default = (default_value - best["verified"][first]) / default_value if best else None

    # The best initial (Latin hypercube) design at the same operating points that meets the same
    # constraints: only rows sampled exactly at the point qualify, so a space that samples the
    # operating variables rarely has one.
    data = load_dataset(data_dir).designs
    lhs = data[(data["source"] == "lhs") & (data["status"] == "ok") & (data["converged"] == 1)]
    comparison, over_initial = "no Latin hypercube design at these operating points", None
    if len(operating) == 1:
        at = np.ones(len(lhs), bool)
        for path, value in operating[0].as_dict().items():
            at &= np.isclose(lhs[path].to_numpy(dtype=float), value, rtol=1e-12, atol=0)
        rows = lhs[at]
        for c in constraints:
            rows = rows[rows[c.name] <= c.bound] if c.kind == "max" else rows[rows[c.name] >= c.bound]
        if len(rows) and best:
            initial = float(rows[first].min())
            over_initial = (initial - best["verified"][first]) / initial
            comparison = f"best of {int(at.sum())} initial designs at the point meeting the constraints: {initial:.6g}"
        elif at.any():
            comparison = f"{int(at.sum())} initial designs at the point, none meeting the constraints"

    lines = ["# Optimisation report", "", f"Operating points: {'; '.join(map(str, operating))}",
             f"Constraints (solver values at every point): {', '.join(record['constraints'])}", "",
             f"Default design: {first} = {default_value:.6g}", ""]  # fmt: skip
    lines += ["| round | candidate | " + " | ".join(f"{o.name} predicted | {o.name} solver" for o in options.objectives)
              + " | feasible |", "|" + " --- |" * (3 + 2 * len(options.objectives))]  # fmt: skip
    for r in record["rounds"]:
        for k, d in enumerate(r["designs"]):
            cells = " | ".join(
                f"{d['predicted'][o.name]:.5g} | {d['verified'][o.name]:.5g}" for o in options.objectives
            )
            lines.append(f"| {r['round']} | {k} | {cells} | {'yes' if d['verified']['feasible'] else 'no'} |")
    lines += ["", "| round | model | trials | feasible trials | candidates from | hypervolume "
              "| median relative error |", "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in record["rounds"]:
        errors = ", ".join(f"{k} {v:.3g}" for k, v in r["median_relative_error"].items())
        lines.append(f"| {r['round']} | {r['model']} | {r['trials']} | {r['feasible_trials']} | "
                     f"{r.get('selection', 'front')} | {r['hypervolume']:.4g} | {errors} |")  # fmt: skip
    lines.append("")
    if best:
        lines.append(f"Best verified design: {first} = {best['verified'][first]:.6g}, "
                     f"{100 * over_default:.2f} % below the default design")  # fmt: skip
        lines += [f"- {path} = {value:.6g}" for path, value in best["ring"].items()]
    else:
        lines.append("No verified design met the constraints.")
    lines.append(f"Initial dataset: {comparison}" + (f" ({100 * over_initial:.2f} % better)" if over_initial else ""))
    write_atomic(out / "report.md", "\n".join(lines) + "\n")
    plots = _plots(record, options, out, ring_variables(space), operating, tracking_uri)
    return LoopReport(out, record, best, over_default, over_initial, comparison, plots)


def _plots(record: dict[str, Any], options: LoopOptions, out: Path, ring: Sequence[Any], operating: Sequence[Any],
           tracking: str) -> list[Path]:  # fmt: skip
    """Pareto fronts (predicted and verified), the optimisation history, the Sobol sensitivities."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    from hifi_solver._files import write_atomic
    from pipelines._figures import figure, save_png
    from pipelines.optimize import _feasible_front, sobol_sensitivity
    from pipelines.query import load_model

    plots = []
    storage = JournalStorage(JournalFileBackend(str(out / JOURNAL)))
    objectives = options.objectives
    reference = record["reference"]
    if len(objectives) == 2:
        fig, ax = figure(figsize=(7, 5))
        for r in record["rounds"]:
            study = optuna.load_study(study_name=r["study"], storage=storage)
            front, _ = _feasible_front(study.get_trials(deepcopy=False), ring, objectives)
            if len(front):
                ax.plot(front[f"{objectives[0].name}_mean"], front[f"{objectives[1].name}_mean"], ".-", ms=3, lw=0.6,
                        label=f"predicted front, round {r['round']}")  # fmt: skip
            verified = np.array(
                [[d["verified"][o.name] for o in objectives] for d in r["designs"] if d["verified"]["ok"]]
            )
            if len(verified):
                ax.plot(verified[:, 0], verified[:, 1], "o", mfc="none", ms=7, label=f"verified, round {r['round']}")
        ax.plot(np.mean(reference[objectives[0].name]), np.mean(reference[objectives[1].name]), "k*", ms=12,
                label="default design (verified)")  # fmt: skip
        ax.set(xlabel=objectives[0].name, ylabel=objectives[1].name, title="Pareto fronts")
        ax.legend(fontsize=7)
        plots.append(save_png(fig, out / "pareto.png"))

    fig, ax = figure(figsize=(7, 4))
    first = objectives[0].name
    for r in record["rounds"]:
        study = optuna.load_study(study_name=r["study"], storage=storage)
        best, trace = math.inf, []
        for t in study.get_trials(deepcopy=False):
            if t.values is not None and all(c <= 0 for c in t.constraints.values()):
                best = min(best, t.values[0])
            trace.append(best)
        ax.plot(trace, label=f"round {r['round']}")
    ax.axhline(np.mean(reference[first]), color="k", ls="--", lw=0.8, label="default design")
    ax.set(xlabel="trial", ylabel=f"best feasible predicted {first}", title="optimisation history")
    ax.legend(fontsize=7)
    plots.append(save_png(fig, out / "history.png"))

    surrogate = load_model(record["rounds"][-1]["model"], tracking)
    fig, axes = figure(1, len(objectives), figsize=(6 * len(objectives), 4.5), squeeze=False)
    for ax, objective in zip(axes[0], objectives, strict=True):
        indices = sobol_sensitivity(surrogate, operating=operating, output=objective.name, n=1024, seed=0)
        position = np.arange(len(indices))
        for offset, kind in ((-0.2, "first_order"), (0.2, "total_order")):
            low = indices[kind] - indices[f"{kind}_low"]
            high = indices[f"{kind}_high"] - indices[kind]
            ax.bar(position + offset, indices[kind], 0.4, yerr=np.vstack([low, high]), capsize=2,
                   label=kind.replace("_", " "))  # fmt: skip
        ax.set_xticks(position, [v.split(".")[-1] for v in indices["variable"]], rotation=45, ha="right", fontsize=7)
        ax.set(title=f"Sobol indices of {objective.name} (95 % bootstrap)", ylabel="index")
        ax.legend(fontsize=7)
        write_atomic(out / f"sobol_{objective.name}.csv", indices.to_csv(index=False))
    plots.append(save_png(fig, out / "sensitivity.png"))
    return plots
