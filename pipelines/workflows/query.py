"""Design queries behind `tlocr query`: designs from PATH=VALUE items or a CSV, answered by a surrogate.

The model comes from ``--model``, then ``TLOCR_MODEL``, then the registry's champion
(``models:/tlocr-surrogate@champion``). Every design variable of the model's space must be
given (a CSV may carry an ``id`` column and nothing else besides); the answer per design is
each scalar's mean and standard deviation in physical units (docs/model.md 4), with warnings for
designs outside the space or far from every training design.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "CHAMPION_URI",
    "QueryAnswer",
    "answer",
    "check_values",
    "load_model",
    "load_surrogate",
    "parse_designs",
    "predict_finite",
    "shown_text",
]

CHAMPION_URI = "models:/tlocr-surrogate@champion"


@dataclass(frozen=True)
class QueryAnswer:
    """Per design: ``records`` (the docs/model.md 4 JSON objects) and the ``warnings`` (one line each)."""

    records: list[dict[str, Any]]
    warnings: list[str]
    outside: int
    far: int


def parse_designs(items: Sequence[str], csv_path: str | None) -> tuple[list[str], dict[str, list[str]]]:
    """Ids and raw values (path -> strings) of the designs: one from PATH=VALUE items, or the rows of a CSV."""
    if items and csv_path:
        raise ValueError("give designs either as PATH=VALUE items or with --csv FILE, not both")
    if csv_path:
        if Path(csv_path).is_dir():
            raise ValueError(f"--csv {csv_path}: a folder, not a CSV file")
        try:
            # utf-8-sig: spreadsheets write a byte-order mark that would otherwise join the first header.
            with Path(csv_path).open(newline="", encoding="utf-8-sig") as stream:
                rows = list(csv.DictReader(stream))
        except FileNotFoundError:
            raise ValueError(f"--csv {csv_path}: no such file") from None
        except UnicodeDecodeError:
            raise ValueError(f"--csv {csv_path}: not UTF-8 text; expected a CSV file") from None
        except (OSError, csv.Error) as error:
            raise ValueError(f"--csv {csv_path}: cannot be read as CSV ({type(error).__name__})") from None
        if not rows:
            raise ValueError(f"--csv {csv_path}: no design rows (expected a header of variable paths, then rows)")
        for number, row in enumerate(rows):
            if None in row or None in row.values():  # DictReader's marks of too many or too few values
                raise ValueError(f"--csv {csv_path}: row {number} has {'more' if None in row else 'fewer'} values "
                                 "than the header has names")  # fmt: skip
        ids = [row.pop("id", None) or str(k) for k, row in enumerate(rows)]
        return ids, {name: [row[name] for row in rows] for name in rows[0]}
    if not items:
        raise ValueError("no design given: PATH=VALUE items (every design variable) or --csv FILE")
    values: dict[str, list[str]] = {}
    for item in items:
        path, sep, value = item.partition("=")
        if not sep or not path.strip():
            raise ValueError(f"{item!r} is not allowed: expected PATH=VALUE, e.g. ring.expander_load=750")
        if path.strip() in values:
            raise ValueError(f"{path.strip()} is given twice")
        values[path.strip()] = [value.strip()]
    return ["0"], values


def check_values(raw: dict[str, list[str]]) -> dict[str, list[float]]:
    """The values as floats, each finite and inside its case field's allowed range (ValueError
    naming the first that is not); needs no model, so a query checks them before loading one."""
    import math

    from hifi_solver.case import SimulationCase

    numbers = {}
    for path, texts in raw.items():
        try:
            info = SimulationCase.field_info(path)
        except ValueError:
            info = None  # not a case field: the model's own check names it
        column = []
        for row, text in enumerate(texts):
            try:
                value = float(text)
            except (TypeError, ValueError):
                where = f" (row {row})" if len(texts) > 1 else ""
                raise ValueError(f"{path} = {text!r}{where} is not allowed: expected a number") from None
            if not math.isfinite(value):
                raise ValueError(f"{path} = {text!r} is not allowed: expected a finite number")
            if info is not None and not info["allowed"].admits(value):
                raise ValueError(f"{path} = {text!r} is not allowed: outside the case's range "
                                 f"{info['allowed'].describe(info['unit'])}")  # fmt: skip
            column.append(value)
        numbers[path] = column
    return numbers


def _is_uri(text: str) -> bool:
    """Whether ``text`` names a model by URI (models:/..., runs:/..., s3://...) rather than a folder."""
    scheme, sep, _ = text.partition(":")
    return bool(sep) and len(scheme) > 1 and scheme.isalnum()


def load_surrogate(uri: str) -> Any:
    """The Surrogate saved at ``uri``: a folder (a saved surrogate, or a pyfunc model folder holding
    one), or an MLflow URI (models:/, runs:/) of a pyfunc model.

    Reads the saved surrogate from the model's files rather than through mlflow.pyfunc, whose
    loader costs seconds that a command-line query should not pay; the answers are the same. A
    folder needs no mlflow at all.
    """
    from surrogate.predictor import Surrogate

    local = Path(uri)
    if not _is_uri(uri) and local.is_dir():
        for folder in (local, local / "artifacts" / "surrogate"):
            if (folder / "surrogate.json").is_file():
                return Surrogate.load(folder)
        raise ValueError(f"--model {uri}: holds no surrogate (expected the surrogate folder tlocr train writes, "
                         "or an MLflow model folder)")  # fmt: skip
    import mlflow.artifacts

    local = Path(mlflow.artifacts.download_artifacts(artifact_uri=uri))
    return Surrogate.load(local / "artifacts" / "surrogate")


def load_model(uri: str, tracking_uri: str) -> Any:
    """The Surrogate of the model at ``uri``; ValueError for a store that is missing or cannot be
    opened, RuntimeError for a store without a champion (each saying so).

    A registered model of a sqlite store is resolved and read without MLflow
    (:mod:`pipelines.model_cache`); anything else goes through MLflow."""
    if not _is_uri(uri):
        if not Path(uri).exists():
            raise ValueError(f"--model {uri}: no such folder, and not a model URI (models:/NAME@ALIAS, runs:/ID/PATH)")
        return load_surrogate(uri)
    from pipelines import model_cache
    from pipelines.tracking import check_store, quiet_artifact_progress
    from surrogate.predictor import Surrogate

    check_store(tracking_uri, write=False)
    try:
        version = model_cache.lookup(tracking_uri, uri)
    except LookupError:
        if uri == CHAMPION_URI:
            raise RuntimeError(f"no champion in {tracking_uri}: run tlocr train") from None
        raise RuntimeError(f"cannot load the model {uri} from {tracking_uri}: no such model version") from None
    if version is not None and (folder := model_cache.cached_surrogate(version)) is not None:
        return Surrogate.load(folder)
    if version is not None and (source := model_cache.artifact_folder(version)) is not None:
        # The store names the version, but its local files are gone: MLflow would only answer
        # "not found", which reads as "no champion" when there is one.
        raise RuntimeError(f"{uri} is version {version.version} of {version.name} in {tracking_uri}, but its files "
                           f"are gone (no {source / 'surrogate.json'}: the artifact folder was moved or deleted); "
                           "restore that folder, or run tlocr train")  # fmt: skip
    quiet_artifact_progress()
    import mlflow

    mlflow.set_tracking_uri(tracking_uri)
    try:
        if version is None:
            return load_surrogate(uri)
        # A registered version whose files are not local: MLflow fetches them once, the cache keeps them.
        local = Path(mlflow.artifacts.download_artifacts(artifact_uri=uri))
        return Surrogate.load(model_cache.remember(version, local / "artifacts" / "surrogate"))
    except mlflow.exceptions.MlflowException as error:
        if uri == CHAMPION_URI and error.error_code == "RESOURCE_DOES_NOT_EXIST":
            raise RuntimeError(f"no champion in {tracking_uri}: run tlocr train") from None
        reason = error.message.strip().splitlines()[0]
        raise RuntimeError(f"cannot load the model {uri} from {tracking_uri}: {reason}") from None


def shown_text(name: str, value: float) -> str:
    """``value`` [SI] of output ``name`` in its display unit, in the 4 digits a query shows it with."""
    from hifi_solver import outputs

    return f"{value * outputs.display(name)[1]:.4g}"


def predict_finite(surrogate: Any, values: Any, ids: Sequence[str] | None = None, *, curves: bool = False) -> Any:
    """The surrogate's prediction at design values (n, d); ValueError naming the first design
    (of ``ids``, if given) and output whose mean or std is not finite, rather than an answer of NaN."""
    import numpy as np

    with np.errstate(over="ignore", invalid="ignore"):  # a design far outside: refused below, by name
        prediction = surrogate.predict(values, curves=curves)
    for name in surrogate.scalar_names:
        broken = np.flatnonzero(~(np.isfinite(prediction.mean[name]) & np.isfinite(prediction.std[name])))
        if broken.size:
            which = f"design {ids[broken[0]]}: " if ids is not None else ""
            raise ValueError(f"{which}the surrogate's prediction of {name} is not finite; the design lies too far "
                             "outside the training data to be answered")  # fmt: skip
    return prediction


def answer(surrogate: Any, ids: Sequence[str], numbers: dict[str, list[float]]) -> QueryAnswer:
    """Predictions of the designs (values from :func:`check_values`) with their domain warnings."""
    values = surrogate.design_matrix(numbers)
    prediction = predict_finite(surrogate, values, ids)
    check = surrogate.check_domain(values)
    warnings = list(check.violations)
    for row in range(len(values)):
        if check.far[row]:
            warnings.append(
                f"design {ids[row]}: far from the training data (scaled distance {check.distance[row]:.3g} "
                f"to the nearest training design, above {check.threshold:.3g}): extrapolation"
            )
    records = []
    for row, design_id in enumerate(ids):
        record: dict[str, Any] = {"id": design_id}
        for name in surrogate.scalar_names:
            record[name] = {"mean": float(prediction.mean[name][row]), "std": float(prediction.std[name][row])}
        records.append(record)
    return QueryAnswer(records, warnings, int(check.outside.sum()), int(check.far.sum()))
