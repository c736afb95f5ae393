"""The surrogate's page at scale (issue 32): the figures of a training, checked against the targets.

    python validation/surrogate_report.py --train results/validate-surrogate-10000 \
        [--gradients docs/benchmarks/surrogate/gradient_training.json] [--query bench_surrogate.json] \
        --report docs/benchmarks/surrogate

Reads the ``evaluation.json`` that `tlocr train --full-evaluation` wrote (test-split accuracy,
calibration, the learning curve, the GP baseline, the stage timings), and optionally the
gradient-enhanced study (validation/gradient_training.py) and the query benchmark
(benchmarks/bench_surrogate.py --model). Writes ``surrogate.json`` and ``surrogate.md`` to
``--report``, stamped with the solver version, the dataset digest and the commit; prints the
table; exits 1 when a target is missed (the page is written either way).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
SCALAR_TARGETS = {  # output -> median relative error at most (issue 32)
    "fmep_total": 0.003,
    "moft_min_upper": 0.001,
    "moft_min_lower": 0.001,
    "oil_left_downstroke": 0.001,
    "oil_left_upstroke": 0.001,
}
FMEP_P95_TARGET = 0.01
CURVE_NRMSE_TARGET = 0.003
COVERAGE = {"coverage_1": 0.68, "coverage_2": 0.95}
COVERAGE_SLACK = 0.05  # "within 5 points"
TRAINING_SECONDS_TARGET = 600.0
QUERY_SECONDS_TARGET = 0.3
GRADIENT_ROWS_TARGET = 1 / 3


def checks(evaluation: dict, gradients: dict | None, query: dict | None) -> list[tuple[str, float, str, bool | None]]:
    """(figure, value, target, met) rows; met None for a figure shown without a target of its own."""
    rows: list[tuple[str, float, str, bool | None]] = []
    ensemble = evaluation["ensemble"]
    for name, target in SCALAR_TARGETS.items():
        value = ensemble[name]["median_relative_error"]
        rows.append((f"{name} median relative error", value, f"<= {target:g}", value <= target))
    value = ensemble["fmep_total"]["p95_relative_error"]
    rows.append(
        ("fmep_total 95th percentile relative error", value, f"<= {FMEP_P95_TARGET:g}", value <= FMEP_P95_TARGET)
    )
    for name, curve in evaluation["curves"].items():
        rows.append((f"curve {name} NRMSE", curve["nrmse"], f"<= {CURVE_NRMSE_TARGET:g}",
                     curve["nrmse"] <= CURVE_NRMSE_TARGET))  # fmt: skip
    for name in SCALAR_TARGETS:
        for key, nominal in COVERAGE.items():
            value = ensemble[name][key]
            rows.append((f"{name} {key[-1]}-sigma coverage", value, f"{nominal:g} +- {COVERAGE_SLACK:g}",
                         abs(value - nominal) <= COVERAGE_SLACK))  # fmt: skip
    timings = evaluation["timings"]
    training = sum(timings.get(k, 0.0) for k in ("hpo", "ensemble"))
    rows.append(("training seconds (HPO and both ensembles)", training, f"<= {TRAINING_SECONDS_TARGET:g}",
                 training <= TRAINING_SECONDS_TARGET))  # fmt: skip
    if query is not None:
        value = query["tlocr_query"]["folder_median_seconds"]
        rows.append(("tlocr query of one design, seconds", value, f"<= {QUERY_SECONDS_TARGET:g}",
                     value <= QUERY_SECONDS_TARGET))  # fmt: skip
    if gradients is not None:
        reference = gradients["reference"]["rows"]
        ratios = {label: float("inf") if needed is None else needed / reference
                  for label, needed in gradients["rows_to_reach_the_reference"].items()
                  if label.startswith("gradient-enhanced")}  # fmt: skip

        # The fewest rows; where no weight reaches the reference, the lowest error at its most rows.
        def last_error(label: str) -> float:
            curve = gradients["curves"][label]
            return curve[max(curve, key=int)]["fmep_total_median_relative_error"]

        best = min(ratios, key=lambda label: (ratios[label], last_error(label)))
        reached = "" if ratios[best] < float("inf") else f", not reached: {last_error(best):.4g} at its most rows"
        rows.append((f"train rows to the plain {reference}-row FMEP error / {reference}, best of the "
                     f"gradient-enhanced ({best}{reached})", ratios[best], f"<= {GRADIENT_ROWS_TARGET:.3g}",
                     ratios[best] <= GRADIENT_ROWS_TARGET))  # fmt: skip
    return rows


def markdown(result: dict) -> str:
    evaluation, dataset = result["evaluation"], result["evaluation"]["dataset"]
    lines = [
        "# The surrogate at scale (written by validation/surrogate_report.py)",
        "",
        f"Commit {str(result['commit'])[:12]}, solver {dataset['solver_version']}, dataset {dataset['path']} (digest "
        f"{dataset['digest'][:12]}): {evaluation['rows']['usable']} usable designs, "
        f"{evaluation['rows']['train']} train, {evaluation['rows']['validation']} validation, "
        f"{evaluation['rows']['calibration']} calibration, {evaluation['rows']['test_lhs']} test.",
        "",
        "| figure | value | target | |",
        "|---|---|---|---|",
    ]
    for label, value, target, met in result["checks"]:
        lines.append(f"| {label} | {value:.4g} | {target} | {'' if met is None else 'met' if met else 'MISSED'} |")
    lines += ["", "## Learning curve (test split; each trained on its share of the train split)", "",
              "| designs | train rows | FMEP median rel. error | " + " | ".join(
                  k for k in next(iter(evaluation["learning_curve"].values()), {}) if k.startswith("nrmse_")) + " |",
              "|---|---|---|" + "---|" * sum(k.startswith("nrmse_") for k in next(
                  iter(evaluation["learning_curve"].values()), {}))]  # fmt: skip
    for rows, entry in evaluation["learning_curve"].items():
        nrmse = [f"{v:.5f}" for k, v in entry.items() if k.startswith("nrmse_")]
        lines.append(f"| {rows} | {entry['train_rows']} | {entry['fmep_total_median_relative_error']:.5f} | "
                     + " | ".join(nrmse) + " |")  # fmt: skip
    lines += ["", "## Every scalar (test split)", "",
              "| output | R2 | median rel. error | p95 rel. error | 1-sigma | 2-sigma | GP median rel. error |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, m in evaluation["ensemble"].items():
        gp = evaluation.get("baseline", {}).get(name, {})
        lines.append(f"| {name} | {m['r2']:.5f} | {m['median_relative_error']:.5f} | {m['p95_relative_error']:.5f} | "
                     f"{m['coverage_1']:.3f} | {m['coverage_2']:.3f} | "
                     f"{gp.get('median_relative_error', float('nan')):.5f} |")  # fmt: skip
    lines += ["", "## Stage timings (seconds, wall)", ""]
    lines += [f"- {name}: {seconds:.1f}" for name, seconds in evaluation["timings"].items()]
    if result.get("gradients"):
        lines += ["", "Gradient-enhanced training: [gradient_training.md](gradient_training.md)."]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", type=Path, required=True, help="the --out folder of `tlocr train --full-evaluation`")
    parser.add_argument("--gradients", type=Path, help="validation/gradient_training.py's JSON")
    parser.add_argument("--query", type=Path, help="benchmarks/bench_surrogate.py's JSON for this model")
    parser.add_argument("--report", type=Path, required=True, help="folder for surrogate.json and surrogate.md")
    args = parser.parse_args()
    evaluation = json.loads((args.train / "evaluation.json").read_text())
    if not evaluation.get("learning_curve"):
        raise SystemExit(f"{args.train / 'evaluation.json'} has no learning curve: train with --full-evaluation")
    gradients = json.loads(args.gradients.read_text()) if args.gradients else None
    query = json.loads(args.query.read_text()) if args.query else None
    from dataset.store import git_commit

    table = checks(evaluation, gradients, query)
    solver_version = evaluation["dataset"]["solver_version"]
    result = {"benchmark": "surrogate", "commit": git_commit(), "solver_version": solver_version, "checks": table,
              "evaluation": evaluation, "gradients": gradients, "query": query}  # fmt: skip
    from hifi_solver.files import json_safe, write_atomic

    args.report.mkdir(parents=True, exist_ok=True)
    write_atomic(args.report / "surrogate.json", json.dumps(json_safe(result), indent=1) + "\n")
    write_atomic(args.report / "surrogate.md", markdown(result))
    width = max(len(label) for label, *_ in table)
    for label, value, target, met in table:
        print(f"{label:{width}s} {value:10.4g}  target {target:12s} {'' if met is None else 'ok' if met else 'MISSED'}")
    missed = [label for label, _, _, met in table if met is False]
    print(f"{len(table) - len(missed)} of {len(table)} targets met; page: {args.report / 'surrogate.md'}")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
