"""How much the calibration figures of issue 8 move with the training seed and the ensemble size.

The calibration targets are judged on one trained model: coverage, miscalibration area and
Spearman(sigma, |error|) on the test split (190 designs of data/default-1000); the sigma ratio
of the held-out-corner model on every corner design (none of which it has seen) against the test
designs inside. Their sampling noise is of the order of the targets' margins, so one model's pass
or miss says little by itself. This retrains the scalar ensemble (the curves play no part in
these figures) with the hyperparameters of a `tlocr train --full-evaluation` run for seeds
0 .. S-1 and each member count, and prints per output and figure the value of every seed, with
the corner model's error ratio beside its sigma ratio: sigma should grow in the corner where the
error does. The sigma ratio is also given on the test split's corner designs alone (no target):
how far it is from the ratio on all of them shows what that smaller sample can say.

Usage: ``python validation/calibration_seeds.py --data data/default-1000 (--train
results/validate-surrogate | --hyperparameters JSON) [--seeds 3] [--members 5 10] [--json FILE]``
(``--hyperparameters '{"width": 64, ...}'``: those a training run printed).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

TARGETS = {  # figure -> (label, target(output, value) -> met, or None where that output has none)
    "r2": ("R2 >= 0.99 fmep_total, >= 0.98 the others", lambda name, v: v >= (0.99 if name == "fmep_total" else 0.98)),
    "median_relative_error": (
        "median relative error <= 0.01 fmep_total",
        lambda name, v: v <= 0.01 if name == "fmep_total" else None,
    ),
    "coverage_1": ("1-sigma coverage 0.60-0.76", lambda name, v: 0.60 <= v <= 0.76),
    "coverage_2": ("2-sigma coverage 0.90-0.98", lambda name, v: 0.90 <= v <= 0.98),
    "miscalibration_area": ("miscalibration area <= 0.05", lambda name, v: v <= 0.05),
    "spearman": ("Spearman(sigma, |error|) >= 0.3", lambda name, v: v >= 0.3),
    "sigma_ratio": ("corner / inside median sigma > 1", lambda name, v: v > 1),
    "error_ratio": ("corner / inside median error (no target)", lambda name, v: None),
    "sigma_ratio_test_corner": ("the sigma ratio, test split's corner only", lambda name, v: None),
}


def seed_figures(
    data: Any, config: Any, test: Any, corner_path: str, corner_above: float
) -> tuple[dict[str, dict], dict[str, int]]:
    """Calibration figures (physical units, as `tlocr train` reports them) per headline output of
    one trained model, and the sigma and error ratios of its held-out-corner model; the designs on
    each side of the corner."""
    from surrogate.building import fit_surrogate
    from surrogate.evaluation import HEADLINE_OUTPUTS, evaluate_surrogate, held_out_corner

    model = fit_surrogate(data, config, curves=False).surrogate
    evaluation = evaluate_surrogate(model, data, test)
    corner = held_out_corner(data, config, test, corner_path, corner_above)
    figures = {}
    for name in HEADLINE_OUTPUTS:
        scalar, c = evaluation.scalars[name], corner[name]
        figures[name] = {key: scalar[key] for key in ("r2", "median_relative_error", "coverage_1", "coverage_2",
                                                      "miscalibration_area", "spearman")}  # fmt: skip
        figures[name]["sigma_ratio"] = c["median_sigma_corner"] / c["median_sigma_inside"]
        figures[name]["error_ratio"] = c["median_error_corner"] / c["median_error_inside"]
        figures[name]["sigma_ratio_test_corner"] = c["median_sigma_corner_of_rows"] / c["median_sigma_inside"]
    return figures, {key: value for key, value in corner.items() if key.startswith("rows_")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="the dataset the training run used")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--train", type=Path, help="a `tlocr train --full-evaluation` --out folder")
    source.add_argument("--hyperparameters", type=json.loads, help="the scalar TrainConfig fields, as JSON")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--members", type=int, nargs="+", default=[5, 10])
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds {args.seeds} is not allowed: expected >= 1")

    import torch

    from dataset.store import load_dataset
    from hifi_solver.files import write_atomic
    from pipelines.workflows.train import TrainOptions
    from surrogate.building import SurrogateConfig, prepare_data
    from surrogate.ensemble_training import TrainConfig
    from surrogate.evaluation import HEADLINE_OUTPUTS

    torch.set_num_threads(1)  # deterministic and comparable timings across seeds
    if args.train is not None:
        args.hyperparameters = json.loads((args.train / "evaluation.json").read_text())["hyperparameters"]
    hyperparameters = {k: v for k, v in args.hyperparameters.items() if k != "best_validation_rmse"}
    defaults = TrainOptions()
    data = prepare_data(load_dataset(args.data))
    test = data.splits["test"] & data.lhs
    results: dict[str, dict[str, dict]] = {}
    for members in args.members:
        for seed in range(args.seeds):
            config = SurrogateConfig(scalar=replace(TrainConfig(device="cpu"), **hyperparameters, members=members,
                                                    seed=seed))  # fmt: skip
            print(f"[calibration_seeds] {members} members, seed {seed}", file=sys.stderr, flush=True)
            results[f"members {members} seed {seed}"], rows = seed_figures(
                data, config, test, defaults.corner_path, defaults.corner_above
            )

    shown = (f"{rows['rows_inside']} test designs inside, {rows['rows_corner']} in the corner "
             f"({rows['rows_corner_of_rows']} of them test)")  # fmt: skip
    print(f"{data.info['dataset_digest']}: {shown}, hyperparameters {hyperparameters}")
    for name in HEADLINE_OUTPUTS:
        print(name)
        for figure, (label, target) in TARGETS.items():
            for members in args.members:
                values = [results[f"members {members} seed {s}"][name][figure] for s in range(args.seeds)]
                verdicts = [target(name, v) for v in values]
                met = "" if None in verdicts else f"  met by {sum(verdicts)} of {len(values)}"
                print(f"  {label:42s} {members:2d} members: " + " ".join(f"{v:6.3f}" for v in values) + met)
    if args.json:
        write_atomic(args.json, json.dumps({"hyperparameters": hyperparameters, "figures": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
