"""The surrogate as an MLflow pyfunc model: a DataFrame of designs in, means and stds out.

The model's artifact is a saved :class:`~surrogate.predictor.Surrogate` directory (scalers, curve
codecs and both ensembles) with its model card. ``predict`` takes one row per design with a
column per design variable (dotted paths, physical units) and returns, per scalar output,
``<name>_mean`` and ``<name>_std`` columns in physical units; the signature makes MLflow (and
``mlflow models serve``) refuse a missing column or a non-number before the model sees it.
Model files are code: load only trusted ones.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

with warnings.catch_warnings():
    # MLflow infers schemas of its own response types when mlflow.pyfunc is first imported and
    # warns about its own Any-typed fields; nothing of ours, and nothing a user can act on.
    warnings.filterwarnings("ignore", message=r".*Any type hint is inferred as AnyType", category=UserWarning)
    import mlflow.pyfunc

from surrogate.predictor import Surrogate

__all__ = ["MODEL_CARD", "MODEL_CODE", "SurrogateModel", "model_card", "pip_requirements", "signature"]

MODEL_CARD = "model_card.md"
# The model is logged "from code" (this file's sibling sets it), so loading it unpickles nothing.
MODEL_CODE = Path(__file__).with_name("_pyfunc_model.py")


class SurrogateModel(mlflow.pyfunc.PythonModel):
    """pyfunc wrapper of a saved Surrogate (the artifact "surrogate")."""

    def load_context(self, context: Any) -> None:
        self.surrogate = Surrogate.load(context.artifacts["surrogate"])

    # The input hint must be the DataFrame class itself: MLflow reads other hints as a schema.
    def predict(self, context: Any, model_input: pd.DataFrame, params: dict[str, Any] | None = None) -> pd.DataFrame:
        values = self.surrogate.design_matrix(model_input)
        prediction = self.surrogate.predict(values)
        columns = {}
        for name in self.surrogate.scalar_names:
            columns[f"{name}_mean"] = prediction.mean[name]
            columns[f"{name}_std"] = prediction.std[name]
        return pd.DataFrame(columns)


def signature(surrogate: Surrogate) -> Any:
    """Input: one double column per design variable; output: a mean and a std column per scalar."""
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, Schema

    inputs = Schema([ColSpec("double", path) for path in surrogate.space.paths])
    outputs = Schema([ColSpec("double", f"{n}_{part}") for n in surrogate.scalar_names for part in ("mean", "std")])
    return ModelSignature(inputs=inputs, outputs=outputs)


def pip_requirements() -> list[str]:
    """The installed versions of what the model needs at load time (exact pins, no inference)."""
    from importlib.metadata import version

    return [f"{name}=={version(name)}" for name in ("mlflow", "torch", "numpy", "pandas", "scipy")] + [
        f"tlocr=={version('tlocr')}"
    ]


def model_card(surrogate: Surrogate, metrics: Mapping[str, Mapping[str, float]]) -> str:
    """Markdown: what the model is, what trained it, how good it is, and how to load it safely."""
    info = surrogate.info
    lines = [
        "# tlocr surrogate",
        "",
        "An ensemble of MLPs from a twin land oil control ring design to its cycle friction and oil film,",
        "with a standard deviation calibrated on a split used for nothing else.",
        "",
        "**Model files are code: load only models from a source you trust.**",
        "",
        "## Training data",
        f"- dataset digest: `{info.get('dataset_digest')}`",
        f"- solver version: `{info.get('solver_version')}`",
        f"- rows: {info.get('rows')} stored, {info.get('usable_rows')} usable; left out: {info.get('left_out')}",
        f"- train / validation / calibration rows: {info.get('train_rows')} / {info.get('validation_rows')} / "
        f"{info.get('calibration_rows')}",
        f"- curves: {info.get('curve_mode')}, components {info.get('curve_components')}, retained variance "
        f"{info.get('curve_retained_variance')}, reconstruction RMSE (N or m) {info.get('curve_reconstruction_rmse')}",
        "",
        "## Design space (inputs, physical units)",
        "| variable | unit | low | high |",
        "| --- | --- | --- | --- |",
        *(f"| {v.path} | {v.unit} | {v.low:.6g} | {v.high:.6g} |" for v in surrogate.space.variables),
        "",
        "Every other case field is fixed at the base case below. Queries outside the box, or far from",
        f"every training design (scaled distance above {surrogate.far_threshold:.3g}), are extrapolation.",
        "",
        "## Test-split metrics (physical units)",
        "| output | R2 | NRMSE | median relative error | 1-sigma coverage | 2-sigma coverage |",
        "| --- | --- | --- | --- | --- | --- |",
        *(
            f"| {name} | {m['r2']:.4f} | {m['nrmse']:.4f} | {m['median_relative_error']:.4f} | "
            f"{m['coverage_1']:.3f} | {m['coverage_2']:.3f} |"
            for name, m in metrics.items()
        ),
        "",
        "## Fixed base case (TOML)",
        "```toml",
        str(info.get("base_case", "(not recorded)")).strip(),
        "```",
    ]
    return "\n".join(lines) + "\n"


def save_card(directory: Path, text: str) -> Path:
    from hifi_solver.files import write_atomic

    path = Path(directory) / MODEL_CARD
    write_atomic(path, text)
    return path
