"""Gradient-enhanced (Sobolev) against plain training of the scalar ensemble, same rows (issue 32).

    python validation/gradient_training.py --plain data/default-10000 --sensitive data/sensitivities-600 \
        [--plain-rows 100 200 300 600 1000] [--weights 0.3 1 3] [--report docs/benchmarks/surrogate]

Both learn from N rows of the train split of their dataset, the first N of its ids (a random subset that
grows with N, surrogate.building.fit_surrogate's train_fraction), stop early on their validation
split and are measured on the test split of the plain dataset (the same test designs for every
model; both datasets sample the default space, on the same solver). The plain model learns from
values only; the gradient-enhanced one also from the solver's derivatives of every learned scalar
with respect to every variable (``tlocr generate --sensitivities``), at each Sobolev weight. The
default hyperparameters for all, so that the derivatives are the only difference.

Reported: FMEP's median relative error and each headline output's NRMSE against rows, and the
rows the gradient-enhanced model needs to reach the plain model's error at 1000 rows (log-log
interpolation between measured points; the issue's target is a third or fewer). Writes
``gradient_training.json`` and ``.md`` to ``--report``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
FIGURES = ("fmep_total", "moft_min_upper", "moft_min_lower", "oil_left_downstroke")


def _fit_and_measure(data, test_data, rows: int, weight: float) -> dict[str, float]:
    from surrogate.building import SurrogateConfig, fit_surrogate
    from surrogate.ensemble_training import TrainConfig
    from surrogate.evaluation import evaluate_surrogate

    usable = int(data.splits["train"].sum())
    config = SurrogateConfig(scalar=TrainConfig(gradient_weight=weight), curve=TrainConfig())
    started = time.process_time()
    model = fit_surrogate(data, config, train_fraction=rows / usable, curves=False).surrogate
    seconds = time.process_time() - started
    test = test_data.splits["test"] & test_data.lhs
    figures = evaluate_surrogate(model, test_data, test).scalars
    return {
        "train_rows": int(model.info["train_rows"]),
        "cpu_seconds": seconds,
        "test_rows": int(test.sum()),
        **{f"{name}_median_relative_error": figures[name]["median_relative_error"] for name in FIGURES},
        **{f"{name}_nrmse": figures[name]["nrmse"] for name in FIGURES},
    }


def rows_to_reach(points: list[tuple[int, float]], error: float) -> float | None:
    """Rows at which a learning curve (rows, error), sorted by rows, first falls to ``error``:
    log-log interpolation between the measured points around it; None if it never does."""
    for (n0, e0), (n1, e1) in itertools.pairwise(points):
        if e0 <= error:
            return float(n0)
        if e1 <= error:
            fraction = (math.log(e0) - math.log(error)) / (math.log(e0) - math.log(e1))
            return float(math.exp(math.log(n0) + fraction * (math.log(n1) - math.log(n0))))
    return float(points[-1][0]) if points and points[-1][1] <= error else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plain", type=Path, required=True, help="a dataset of the default space (values)")
    parser.add_argument("--sensitive", type=Path, required=True, help="one with sensitivities, same space")
    parser.add_argument("--plain-rows", type=int, nargs="+", default=[100, 200, 300, 600, 1000])
    parser.add_argument("--sensitive-rows", type=int, nargs="+", default=[25, 50, 100, 200, 300])
    parser.add_argument("--weights", type=float, nargs="+", default=[0.3, 1.0, 3.0])
    parser.add_argument("--report", type=Path, help="folder for gradient_training.json and .md")
    args = parser.parse_args()

    from dataset.store import load_dataset
    from surrogate.building import prepare_data

    # One curve: a surrogate has a curve model (a placeholder here, fit_surrogate's curves=False).
    stored = ["crank_angle_deg", "piston_speed", "oil_left"]
    plain = prepare_data(load_dataset(args.plain, curves=stored), curves=("oil_left",))
    sensitive = prepare_data(load_dataset(args.sensitive, curves=stored), curves=("oil_left",))
    if sensitive.derivatives is None:
        raise SystemExit(f"{args.sensitive} holds no sensitivities (tlocr generate --sensitivities)")
    if plain.space != sensitive.space or plain.info["solver_version"] != sensitive.info["solver_version"]:
        raise SystemExit(f"{args.plain} and {args.sensitive} differ in their space or solver version")
    for name, data, wanted in (("--plain-rows", plain, args.plain_rows), ("--sensitive-rows", sensitive,
                                                                            args.sensitive_rows)):  # fmt: skip
        if not all(0 < rows <= data.splits["train"].sum() for rows in wanted):
            raise SystemExit(f"{name} {wanted}: each in 1..{int(data.splits['train'].sum())}, its train split's rows")
    # The plain curve on the plain dataset's own rows and on the sensitive dataset's values alone:
    # the second isolates the derivatives from a difference of the designs drawn.
    curves: dict[str, dict[str, dict]] = {"plain": {}, "plain, sensitive dataset's rows": {}}
    for rows in args.plain_rows:
        curves["plain"][str(rows)] = _fit_and_measure(plain, plain, rows, 0.0)
        print(f"plain {rows}: {curves['plain'][str(rows)]['fmep_total_median_relative_error']:.5f}", file=sys.stderr)
    for rows in args.sensitive_rows:
        curves["plain, sensitive dataset's rows"][str(rows)] = _fit_and_measure(sensitive, plain, rows, 0.0)
    for weight in args.weights:
        label = f"gradient-enhanced, weight {weight:g}"
        curves[label] = {}
        for rows in args.sensitive_rows:
            curves[label][str(rows)] = _fit_and_measure(sensitive, plain, rows, weight)
            print(f"{label} {rows}: {curves[label][str(rows)]['fmep_total_median_relative_error']:.5f}",
                  file=sys.stderr)  # fmt: skip
    reference_rows = max(args.plain_rows)
    reference = curves["plain"][str(reference_rows)]["fmep_total_median_relative_error"]
    needed = {}
    for label, curve in curves.items():
        points = sorted((int(k), v["fmep_total_median_relative_error"]) for k, v in curve.items())
        needed[label] = rows_to_reach(points, reference)
    from dataset.store import git_commit

    result = {
        "benchmark": "gradient_training",
        "commit": git_commit(),
        "solver_version": plain.info["solver_version"],
        "plain_dataset": {"path": str(args.plain), "digest": plain.info["dataset_digest"]},
        "sensitive_dataset": {
            "path": str(args.sensitive),
            "digest": sensitive.info["dataset_digest"],
            "rows_with_derivatives": sensitive.info["rows_with_derivatives"],
        },
        "reference": {"label": "plain", "rows": reference_rows, "fmep_total_median_relative_error": reference},
        "rows_to_reach_the_reference": needed,
        "curves": curves,
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.report:
        from hifi_solver.files import write_atomic

        args.report.mkdir(parents=True, exist_ok=True)
        write_atomic(args.report / "gradient_training.json", text + "\n")
        write_atomic(args.report / "gradient_training.md", markdown(result))
    return 0


def markdown(result: dict) -> str:
    """The page of a result: the curves as a table, then the rows each needs for the reference."""
    plain, sensitive, reference = result["plain_dataset"], result["sensitive_dataset"], result["reference"]
    header = ["model", "train rows", "FMEP median rel. error", *(f"{f} NRMSE" for f in FIGURES), "CPU s"]
    lines = [
        "# Gradient-enhanced training against plain (written by validation/gradient_training.py)",
        "",
        f"Commit {str(result['commit'])[:12]}, solver {result['solver_version']}; plain dataset {plain['path']} "
        f"(digest {plain['digest'][:12]}), sensitivities {sensitive['path']} (digest {sensitive['digest'][:12]}). Test "
        "designs: the plain dataset's test split.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for label, curve in result["curves"].items():
        for entry in curve.values():
            cells = [label, str(entry["train_rows"]), f"{entry['fmep_total_median_relative_error']:.5f}",
                     *(f"{entry[f'{f}_nrmse']:.5f}" for f in FIGURES), f"{entry['cpu_seconds']:.1f}"]  # fmt: skip
            lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Train rows needed to reach the plain model's FMEP median relative error at {reference['rows']} train rows "
        f"({reference['fmep_total_median_relative_error']:.5f}; log-log interpolation; target a third or fewer):",
        "",
    ]
    for label, rows in result["rows_to_reach_the_reference"].items():
        smallest = min(entry["train_rows"] for entry in result["curves"][label].values())
        shown = (
            "not reached"
            if rows is None
            else f"at most {rows:.0f} (its smallest size)"
            if rows <= smallest
            else f"{rows:.0f}"
        )
        lines.append(f"- {label}: {shown}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
