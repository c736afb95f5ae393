"""The loop's report: verified against predicted values, the improvement over the default and
the initial designs, the best value against solver runs, and its PNG plots
(pipelines.optimization.loop)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.optimization.options import LoopOptions
from pipelines.optimization.problem import Constraint, Objective
from pipelines.optimization.record import LoopDesign, history, reference_solve, round_designs
from pipelines.optimization.verdicts import best_design

__all__ = ["LoopReport", "write_report"]


@dataclass
class LoopReport:
    """A finished loop: the record, the best verified design and its improvements, the plot paths."""

    out: Path
    record: dict[str, Any]
    best: LoopDesign | None
    improvement_over_default: float | None
    improvement_over_initial: float | None
    initial_comparison: str
    plots: list[Path] = field(default_factory=list)
    study: str = ""  # the Optuna study of its verified designs: "NAME in STORAGE"


def _held(data_dir: Path, space: Any) -> str:
    """The operating conditions of the default space (engine speed, oil viscosity) that the dataset's
    base case holds fixed, with their values."""
    from dataset.design_space import default_design_space
    from dataset.store import base_case, read_metadata
    from pipelines.optimization.problem import operating_variables

    base = base_case(read_metadata(data_dir), str(data_dir))
    fixed = [v.path for v in operating_variables(default_design_space()) if v.path not in space.paths]
    return ", ".join(f"{path} = {base.get(path):g}" for path in fixed) or "no operating condition fixed"


def _improvement(objective: Objective, default: float, best: float) -> float:
    """Relative improvement of ``best`` over ``default`` in the objective's direction (> 0 better)."""
    return objective.sign * (default - best) / abs(default)


def write_report(record: dict[str, Any], options: LoopOptions, constraints: Sequence[Constraint],
                 operating: Sequence[Any], space: Any, data_dir: Path, out: Path, model: Any | None
                 ) -> LoopReport:  # fmt: skip
    """The best verified design, its improvements, report.md and the PNG plots."""
    from dataset.store import load_dataset
    from hifi_solver.files import write_atomic

    first = options.objectives[0]
    default_value = float(np.mean(reference_solve(record).values[first.name]))
    designs = history(record)
    best = best_design(designs, first)
    over_default = _improvement(first, default_value, best.verdict.objectives[first.name]) if best else None
    runs = sum(d.solved for d in designs)

    # The best initial (Latin hypercube) design at the same operating points that meets the same
    # constraints: only rows sampled exactly at the point qualify, so a space that samples the
    # operating variables rarely has one.
    data = load_dataset(data_dir, curves=False).designs
    lhs = data[(data["source"] == "lhs") & (data["status"] == "ok") & (data["converged"] == 1)]
    comparison, over_initial = "no Latin hypercube design at these operating points", None
    if len(operating) == 1:
        at = np.ones(len(lhs), bool)
        for path, value in operating[0].as_dict().items():
            at &= np.isclose(lhs[path].to_numpy(dtype=float), value, rtol=1e-12, atol=0)
        rows = lhs[at]
        for c in constraints:
            rows = rows[c.violation(rows[c.name].to_numpy(dtype=float)) <= 0]
        if len(rows) and best:
            signed = first.sign * rows[first.name].to_numpy(dtype=float)
            initial = float(rows[first.name].to_numpy(dtype=float)[np.argmin(signed)])
            over_initial = _improvement(first, initial, best.verdict.objectives[first.name])
            comparison = (f"best of {int(at.sum())} initial designs at the point meeting the constraints: "
                          f"{initial:.6g}")  # fmt: skip
        elif at.any():
            comparison = f"{int(at.sum())} initial designs at the point, none meeting the constraints"

    objectives = options.objectives
    points = "; ".join(str(point) for point in operating if point.values) or "none varied by the dataset's space"
    lines = ["# Optimisation report", "", f"Operating points: {points} (the dataset's base case holds "
             f"{_held(data_dir, space)})",
             f"Objectives: {', '.join(o.describe() for o in objectives)}",
             f"Constraints (solver values at every point): {', '.join(record['constraints'])}", "",
             f"Default design: {first.name} = {default_value:.6g}", "",
             f"Solver runs: {runs} (budget {options.budget}, {record['settings']['batch']} a round), "
             "the default design's not counted", ""]  # fmt: skip
    lines += ["| round | design | kind | " + " | ".join(f"{o.name} predicted | {o.name} solver" for o in objectives)
              + " | feasible |", "|" + " --- |" * (4 + 2 * len(objectives))]  # fmt: skip
    for r, designs in zip(record["rounds"], round_designs(record), strict=True):
        for k, d in enumerate(designs):
            predicted, verified = d.proposal.predicted, d.verdict.objectives
            cells = " | ".join(f"{predicted[o.name]:.5g} | {verified[o.name]:.5g}" if o.name in predicted
                               else f"- | {verified[o.name]:.5g}" for o in objectives)  # fmt: skip
            lines.append(f"| {r['round']} | {k} | {r['kind']} | {cells} | {'yes' if d.verdict.feasible else 'no'} |")
    lines.append("")
    if best:
        word = "below" if first.sign > 0 else "above"
        lines.append(f"Best verified design: {first.name} = {best.verdict.objectives[first.name]:.6g}, "
                     f"{100 * abs(over_default):.2f} % {word if over_default >= 0 else 'worse than'} "
                     "the default design")  # fmt: skip
        lines += [f"- {path} = {value:.6g}" for path, value in best.proposal.ring.items()]
    else:
        lines.append("No verified design met the constraints.")
    lines.append(f"Initial dataset: {comparison}"
                 + (f" ({100 * over_initial:.2f} % better)" if over_initial is not None else ""))  # fmt: skip
    write_atomic(out / "report.md", "\n".join(lines) + "\n")
    plots = _plots(record, options, out, operating, model)
    return LoopReport(out, record, best, over_default, over_initial, comparison, plots)


def _plots(record: dict[str, Any], options: LoopOptions, out: Path, operating: Sequence[Any], model: Any | None
           ) -> list[Path]:  # fmt: skip
    """The verified designs and front (two objectives), the best value and the region against solver
    runs, the Sobol sensitivities of the last model."""
    from hifi_solver.files import write_atomic
    from pipelines.optimization.sensitivity import sobol_sensitivity
    from pipelines.plotting import figure, save_png

    plots = []
    objectives = options.objectives
    reference = reference_solve(record).values
    designs = history(record)
    if len(objectives) == 2:
        fig, ax = figure(figsize=(7, 5))
        a, b = (o.name for o in objectives)
        for feasible, style, label in ((False, "x", "verified, infeasible"), (True, "o", "verified, feasible")):
            kept = [d.verdict for d in designs if d.verdict.ok and d.verdict.feasible == feasible]
            points = np.array([[v.objectives[a], v.objectives[b]] for v in kept]).reshape(-1, 2)
            ax.plot(points[:, 0], points[:, 1], style, mfc="none", ms=6, label=label)
        ax.plot(np.mean(reference[a]), np.mean(reference[b]), "k*", ms=12, label="default design (verified)")
        ax.set(xlabel=f"{a} ({objectives[0].direction.value})", ylabel=f"{b} ({objectives[1].direction.value})",
               title="verified designs")  # fmt: skip
        ax.legend(fontsize=7)
        plots.append(save_png(fig, out / "pareto.png"))

    first = objectives[0]
    fig, ax = figure(figsize=(7, 4))
    runs, best, trace, lengths = 0, None, [], []
    for r, verified in zip(record["rounds"], round_designs(record), strict=True):
        for d in verified:
            runs += d.solved
            value = d.verdict.objectives[first.name]
            if d.verdict.feasible and (best is None or first.sign * value < first.sign * best):
                best = value
            trace.append((runs, math.nan if best is None else best))
        lengths.append((runs, r["region"]["length"]))
    default = float(np.mean(reference[first.name]))
    if trace:
        x, y = np.array(trace).T
        ax.step(x, np.where(np.isnan(y), default, y), where="post", label=f"best feasible verified {first.name}")
    ax.axhline(default, color="k", ls="--", lw=0.8, label="default design")
    ax.set(xlabel="solver runs", ylabel=f"{first.name} ({first.direction.value})", title="optimisation history")
    twin = ax.twinx()
    if lengths:
        twin.step(*np.array(lengths).T, where="post", color="0.6", lw=0.8, label="trust region side")
    twin.set(ylabel="trust region side (unit cube)")
    ax.legend(fontsize=7, loc="upper right")
    plots.append(save_png(fig, out / "history.png"))

    if model is not None:
        fig, axes = figure(1, len(objectives), figsize=(6 * len(objectives), 4.5), squeeze=False)
        for ax, objective in zip(axes[0], objectives, strict=True):
            indices = sobol_sensitivity(model, operating=operating, output=objective.name, n=1024, seed=0)
            position = np.arange(len(indices))
            for offset, kind in ((-0.2, "first_order"), (0.2, "total_order")):
                low = indices[kind] - indices[f"{kind}_low"]
                high = indices[f"{kind}_high"] - indices[kind]
                ax.bar(position + offset, indices[kind], 0.4, yerr=np.vstack([low, high]), capsize=2,
                       label=kind.replace("_", " "))  # fmt: skip
            ax.set_xticks(
                position, [v.split(".")[-1] for v in indices["variable"]], rotation=45, ha="right", fontsize=7
            )
            ax.set(title=f"Sobol indices of {objective.name} (95 % bootstrap)", ylabel="index")
            ax.legend(fontsize=7)
            write_atomic(out / f"sobol_{objective.name}.csv", indices.to_csv(index=False))
        plots.append(save_png(fig, out / "sensitivity.png"))
    return plots
