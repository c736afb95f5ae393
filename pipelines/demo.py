"""The main job on embedded defaults (`make demo`): dataset, surrogate, verified optimisation.

1. `tlocr generate`: a Latin hypercube of 120 designs of the default design space (docs/model.md
   3.11) through the high-fidelity solver, on local processes;
2. `tlocr train`: the surrogate on it, default hyperparameters (no HPO), registered in MLflow;
3. `tlocr optimize`: 20 solver runs at the default operating point, two a round (on any number of
   workers, so that the answer is the same on any machine), each chosen by Thompson sampling of a
   cross-validated ensemble refitted on the grown dataset (pipelines.optimization.loop);
then the verified best designs, and where the plots and MLflow runs are. The steps are the
commands' own functions, each resumable: a rerun of an interrupted demo continues it. The
tracking store is ``<out>/mlflow.db``.

Usage: ``python -m pipelines.demo [--out DIR] [--designs N] [--budget N] [--workers N]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# Designs a round, fixed rather than the worker count: a batch's designs are chosen together, so
# another batch size is another search.
BATCH = 2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/demo", help="folder of everything the demo makes")
    parser.add_argument("--designs", type=int, default=120, help="designs of the initial Latin hypercube")
    parser.add_argument("--budget", type=int, default=20, help="solver runs of the optimisation")
    parser.add_argument("--workers", type=int, default=None, help="solver processes (default one per core)")
    args = parser.parse_args(argv)

    from dataset.runner import generate
    from pipelines.optimization.loop import LoopOptions, optimize
    from pipelines.workflows.train import TrainOptions, train

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    uri = f"sqlite:///{(out / 'mlflow.db').resolve()}"
    started = time.perf_counter()

    def say(line: str) -> None:
        print(f"[{time.perf_counter() - started:7.1f} s] {line}", file=sys.stderr, flush=True)

    say(f"1/3 generating {args.designs} designs into {out / 'data'}")
    generation = generate(out / "data", n=args.designs, seed=0, workers=args.workers)
    say(f"    {generation.simulated} simulated, {generation.skipped} already stored, counts {generation.counts}")
    say("2/3 training the surrogate (default hyperparameters)")
    trained = train(out / "data", TrainOptions(hpo_trials=0, baseline=False), out=out / "train", tracking_uri=uri,
                    log=say)  # fmt: skip
    fmep = trained.ensemble["fmep_total"]
    say(f"    {trained.model_uri}: test fmep_total R2 {fmep['r2']:.4f}, median relative error "
        f"{fmep['median_relative_error']:.4f}")  # fmt: skip
    say(f"3/3 optimising: {args.budget} solver runs, {BATCH} a round")
    report = optimize(out / "data", LoopOptions(budget=args.budget, batch=BATCH, workers=args.workers),
                      out=out / "optimize", tracking_uri=uri, log=say)  # fmt: skip
    default = _default_design_check(out / "train" / "surrogate", report.record["reference"])
    say(f"    the surrogate at the default design: fmep_total {default[0]:.2f} Pa against the solver's "
        f"{default[1]:.2f} Pa ({default[0] / default[1] - 1:+.2%})")  # fmt: skip
    print((out / "optimize" / "report.md").read_text())
    print(f"plots: {', '.join(str(p) for p in report.plots)}")
    print(f"dataset plots and model evaluation: {out / 'train' / 'plots'}")
    print(f"MLflow: {uri} (experiments tlocr-surrogate and tlocr-optimization; `mlflow ui --backend-store-uri {uri}`)")
    print(f"Optuna study of the verified designs: {report.study} (for optuna.load_study or optuna-dashboard)")
    print(f"explore the designs: tlocr explore --tracking-uri {uri} --optimization {out / 'optimize'}")
    print(f"demo finished in {time.perf_counter() - started:.0f} s")
    return 0


def _default_design_check(model_dir: Path, reference: dict) -> tuple[float, float]:
    """The trained surrogate's fmep_total [Pa] at the default design against the solver's, which
    the loop solved as its reference (the space's defaults, its one operating point)."""
    import numpy as np

    from surrogate.predictor import Surrogate

    surrogate = Surrogate.load(model_dir)
    default = np.array([[v.default for v in surrogate.space.variables]])
    return float(surrogate.predict(default).mean["fmep_total"][0]), float(np.mean(reference["fmep_total"]))


if __name__ == "__main__":
    sys.exit(main())
