"""Design spaces, Latin hypercube sampling, parallel solver runs and the resumable dataset store.

Modules: :mod:`dataset.design_space` (variables, the unit-cube map, docs/model.md 3.11),
:mod:`dataset.sampling` (seeded LHS blocks), :mod:`dataset.runner` (local processes or Dask,
failures as rows, :func:`~dataset.runner.generate`), :mod:`dataset.store` (Parquet parts,
:func:`~dataset.store.load_dataset`). The names below load their module on first use, so that
importing the package stays cheap.
"""

from importlib import import_module
from typing import Any

__all__ = ["Dataset", "DesignSpace", "DesignVariable", "default_design_space", "generate", "load_dataset"]

_HOMES = {
    "Dataset": "dataset.store",
    "load_dataset": "dataset.store",
    "generate": "dataset.runner",
    "DesignSpace": "dataset.design_space",
    "DesignVariable": "dataset.design_space",
    "default_design_space": "dataset.design_space",
}


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'dataset' has no attribute {name!r}")
