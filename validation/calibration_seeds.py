"""How much the calibration figures of issue 8 move with the training seed and the ensemble size.

The calibration targets are judged on one trained model: coverage, miscalibration area and
Spearman(sigma, |error|) on the test split (190 designs of data/default-1000), the sigma ratio on
the 19 of them in the held-out corner. Their sampling noise is of the order of the targets'
margins, so one model's pass or miss says little by itself. This retrains the scalar ensemble
(the curves play no part in these figures) with the hyperparameters of a `tlocr train
--full-evaluation` run for seeds 0 .. S-1 and each member count, and prints per output and
figure the value of every seed, with the corner model's error ratio beside its sigma ratio:
sigma should grow in the corner where the error does. The sigma ratio is also given on the
validation and calibration rows (about as many corner designs, also unseen by the corner model;
no target): how far apart the two are shows what 19 designs can say.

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

TARGETS = {  # figure -> (label, test)
    "r2": ("R2 (>= 0.99 fmep_total, >= 0.98 the others)", None),
    "median_relative_error": ("median relative error (<= 0.01 fmep_total)", None),
    "coverage_1": ("1-sigma coverage 0.60-0.76", lambda v: 0.60 <= v <= 0.76),
    "coverage_2": ("2-sigma coverage 0.90-0.98", lambda v: 0.90 <= v <= 0.98),
    "miscalibration_area": ("miscalibration area <= 0.05", lambda v: v <= 0.05),
    "spearman": ("Spearman(sigma, |error|) >= 0.3", lambda v: v >= 0.3),
    "sigma_ratio": ("corner / inside median sigma > 1", lambda v: v > 1),
    "error_ratio": ("corner / inside median error (no target)", None),
    "sigma_ratio_other_rows": ("the sigma ratio, validation + calibration", None),
}


def other_rows(data: Any) -> Any:
    """The rows besides the test split that the corner model has not trained on: (n,) bool."""
    return data.splits["validation"] | data.splits["calibration"]


def seed_figures(data: Any, config: Any, test: Any, corner_path: str, corner_above: float) -> dict[str, dict]:
    """Calibration figures (physical units, as `tlocr train` reports them) per headline output of
    one trained model, and the sigma and error ratios of its held-out-corner model."""
    from surrogate.fitting import HEADLINE_OUTPUTS, corner_model, evaluate_surrogate, fit_surrogate, held_out_corner

    model = fit_surrogate(data, config, curves=False).surrogate
    evaluation = evaluate_surrogate(model, data, test)
    held_out = corner_model(data, config, corner_path, corner_above)
    corner = held_out_corner(data, config, test, corner_path, corner_above, model=held_out)
    other = held_out_corner(data, config, other_rows(data), corner_path, corner_above, model=held_out)
    figures = {}
    for name in HEADLINE_OUTPUTS:
        scalar, c = evaluation.scalars[name], corner[name]
        figures[name] = {key: scalar[key] for key in ("r2", "median_relative_error", "coverage_1", "coverage_2",
                                                      "miscalibration_area", "spearman")}  # fmt: skip
        figures[name]["sigma_ratio"] = c["median_sigma_corner"] / c["median_sigma_inside"]
        figures[name]["error_ratio"] = c["median_error_corner"] / c["median_error_inside"]
        figures[name]["sigma_ratio_other_rows"] = (
            other[name]["median_sigma_corner"] / other[name]["median_sigma_inside"]
        )
    return figures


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
    from hifi_solver._files import write_atomic
    from pipelines.train import TrainOptions
    from surrogate.fitting import HEADLINE_OUTPUTS, SurrogateConfig, prepare_data
    from surrogate.train import TrainConfig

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
            figures = seed_figures(data, config, test, defaults.corner_path, defaults.corner_above)
            results[f"members {members} seed {seed}"] = figures

    corner = data.column(defaults.corner_path) > defaults.corner_above
    counts = {name: (int(rows.sum()), int((rows & corner).sum())) for name, rows in
              (("test", test), ("validation + calibration", other_rows(data)))}  # fmt: skip
    shown = ", ".join(f"{n} {name} designs ({c} in the corner)" for name, (n, c) in counts.items())
    print(f"{data.info['dataset_digest']}: {shown}, hyperparameters {hyperparameters}")
    for name in HEADLINE_OUTPUTS:
        print(name)
        for figure, (label, target) in TARGETS.items():
            for members in args.members:
                values = [results[f"members {members} seed {s}"][name][figure] for s in range(args.seeds)]
                met = "" if target is None else f"  met by {sum(map(target, values))} of {len(values)}"
                print(f"  {label:42s} {members:2d} members: " + " ".join(f"{v:6.3f}" for v in values) + met)
    if args.json:
        write_atomic(args.json, json.dumps({"hyperparameters": hyperparameters, "figures": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
