"""The surrogate's must-show figures (issue 8) from a training run and two small solver datasets.

Reads the evaluation that `tlocr train --full-evaluation` wrote, adds the ranking test (50
ring-only designs at the default operating point: Spearman correlation of predicted and solver
FMEP) and the solver's own noise floor (the FMEP change when the solver tolerances are tightened
tenfold, same designs), and prints one table of figure, target and verdict. Run by
`make validate-surrogate`; exits 1 when a target is missed, so the make target says so.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

import numpy as np


def _usable(data):
    from surrogate.features import usable_rows

    keep, _ = usable_rows(data.designs, ("fmep_total",))
    return data.designs[keep]


def ranking(model_dir: Path, ranking_dir: Path) -> dict[str, float]:
    """Spearman rank correlation of predicted and solver FMEP over the ring-only designs."""
    from scipy.stats import spearmanr

    from dataset.store import load_dataset
    from surrogate.predictor import Surrogate

    surrogate = Surrogate.load(model_dir)
    data = load_dataset(ranking_dir)
    rows = _usable(data)
    base = tomllib.loads(data.metadata["solver_config"])
    columns = {}
    for path in surrogate.space.paths:
        if path in rows:
            columns[path] = rows[path].to_numpy(dtype=float)
        else:  # an operating variable the ring-only space leaves at the base case
            section, name = path.split(".")
            columns[path] = np.full(len(rows), float(base[section][name]))
    predicted = surrogate.predict(surrogate.design_matrix(columns)).mean["fmep_total"]
    truth = rows["fmep_total"].to_numpy(dtype=float)
    error = np.abs(predicted - truth) / truth
    return {
        "designs": len(rows),
        "spearman": float(spearmanr(predicted, truth).statistic),
        "median_relative_error": float(np.median(error)),
        "speed_rpm": float(base["engine"]["speed_rpm"]),
        "viscosity_scale": float(base["oil"]["viscosity_scale"]),
    }


def noise_floor(default_dir: Path, tight_dir: Path) -> dict[str, float]:
    """|FMEP change| / FMEP of the same designs solved at default and tenfold tighter tolerances."""
    from dataset.store import load_dataset

    default, tight = _usable(load_dataset(default_dir)), _usable(load_dataset(tight_dir))
    key = ["block", "index"]  # same seed and n: the same designs, whose ids differ by solver configuration
    merged = default.merge(tight, on=key, suffixes=("", "_tight"))
    paths = [v["path"] for v in load_dataset(default_dir).metadata["space"]["variable"]]
    for path in paths:
        if not np.allclose(merged[path], merged[f"{path}_tight"], rtol=0, atol=0):
            raise ValueError(f"{default_dir} and {tight_dir} hold different designs ({path} differs)")
    change = np.abs(merged["fmep_total_tight"] - merged["fmep_total"]) / merged["fmep_total_tight"]
    return {"designs": len(merged), "median": float(np.median(change)), "max": float(np.max(change))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", required=True, type=Path, help="the --out folder of `tlocr train`")
    parser.add_argument("--ranking", required=True, type=Path, help="dataset of ring-only designs")
    parser.add_argument("--noise", required=True, nargs=2, type=Path, metavar=("DEFAULT", "TIGHT"),
                        help="the same designs at default and at tenfold tighter solver tolerances")  # fmt: skip
    args = parser.parse_args()
    evaluation = json.loads((args.train / "evaluation.json").read_text())
    ensemble, gp = evaluation["ensemble"], evaluation["baseline"]
    corner = evaluation["corner"]
    if "rows_corner_of_rows" not in corner:
        raise SystemExit(f"{args.train / 'evaluation.json'} measures the corner on the test split only: rerun "
                         "tlocr train --full-evaluation")  # fmt: skip
    rank = ranking(args.train / "surrogate", args.ranking)
    noise = noise_floor(*args.noise)

    checks: list[tuple[str, float, str, bool | None]] = []

    def check(label: str, value: float, target: str, ok: bool | None) -> None:
        """A row of the table; ``ok`` None for a figure shown beside the targets, with none of its own."""
        checks.append((label, value, target, None if ok is None else bool(ok)))

    tests = evaluation["rows"]["test_lhs"]
    check("test designs (Latin hypercube)", tests, ">= 150", tests >= 150)
    f = ensemble["fmep_total"]
    check("fmep_total R2", f["r2"], ">= 0.99", f["r2"] >= 0.99)
    check("fmep_total median relative error", f["median_relative_error"], "<= 0.01", f["median_relative_error"] <= 0.01)
    for name in ("moft_min_upper", "moft_min_lower", "oil_left_downstroke", "oil_left_upstroke"):
        check(f"{name} R2", ensemble[name]["r2"], ">= 0.98", ensemble[name]["r2"] >= 0.98)
    for name, c in evaluation["curves"].items():
        check(f"curve {name} NRMSE", c["nrmse"], "<= 0.03", c["nrmse"] <= 0.03)
    check("ring-only FMEP Spearman (50 designs, default operating point)", rank["spearman"], ">= 0.95",
          rank["spearman"] >= 0.95)  # fmt: skip
    for name in ("fmep_total", "moft_min_upper", "moft_min_lower", "oil_left_downstroke"):
        m = ensemble[name]
        check(f"{name} 1-sigma coverage", m["coverage_1"], "0.60-0.76", 0.60 <= m["coverage_1"] <= 0.76)
        check(f"{name} 2-sigma coverage", m["coverage_2"], "0.90-0.98", 0.90 <= m["coverage_2"] <= 0.98)
        check(f"{name} miscalibration area", m["miscalibration_area"], "<= 0.05", m["miscalibration_area"] <= 0.05)
        check(f"{name} Spearman(sigma, |error|)", m["spearman"], ">= 0.3", m["spearman"] >= 0.3)
        c = corner[name]
        ratio = c["median_sigma_corner"] / c["median_sigma_inside"]
        check(f"{name} median sigma corner ({corner['rows_corner']} held out) / inside ({corner['rows_inside']} test)",
              ratio, "> 1", ratio > 1)  # fmt: skip
        ratio = c["median_sigma_corner_of_rows"] / c["median_sigma_inside"]
        check(f"{name} the same, corner of the test split only ({corner['rows_corner_of_rows']})", ratio, "none",
              None)  # fmt: skip
        errors = c["median_error_corner"] / c["median_error_inside"]
        check(f"{name} corner model's median error corner / inside", errors, "none", None)

    dataset = evaluation["dataset"]
    print(f"dataset {dataset['path']}: digest {dataset['digest']}, solver {dataset['solver_version']}")
    width = max(len(label) for label, *_ in checks)
    for label, value, target, ok in checks:
        print(f"{label:{width}s} {value:10.4g}  target {target:10s} {'' if ok is None else 'ok' if ok else 'MISSED'}")
    g = gp["fmep_total"]
    print(f"fmep_total median relative error: ensemble {f['median_relative_error']:.4g}, GP "
          f"{g['median_relative_error']:.4g}; NLL ensemble {f['nll']:.4g}, GP {g['nll']:.4g}; R2 ensemble "
          f"{f['r2']:.4f}, GP {g['r2']:.4f}")  # fmt: skip
    print(f"solver noise floor (tolerances / 10, {noise['designs']} designs): |dFMEP| / FMEP median "
          f"{noise['median']:.3g}, max {noise['max']:.3g}")  # fmt: skip
    print(f"ring-only ranking: {rank['designs']} designs at {rank['speed_rpm']:g} rpm, viscosity scale "
          f"{rank['viscosity_scale']:g}; median relative FMEP error {rank['median_relative_error']:.4g}")  # fmt: skip
    for name, seconds in evaluation["timings"].items():
        print(f"seconds {name}: {seconds:.1f}")
    missed = [label for label, _, _, ok in checks if ok is False]
    if missed:
        print(f"{len(missed)} target(s) missed: {'; '.join(missed)}", file=sys.stderr)
        return 1
    print(f"all {sum(ok is not None for *_, ok in checks)} targets met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
