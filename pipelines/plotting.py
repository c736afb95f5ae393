"""PNG output for the commands: a headless matplotlib, figures written atomically."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from hifi_solver.files import write_atomic

__all__ = ["figure", "save_png"]


def figure(*args: Any, **kwargs: Any) -> tuple[Any, Any]:
    """``plt.subplots`` on the Agg backend (no display needed), constrained layout."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kwargs.setdefault("layout", "constrained")
    return plt.subplots(*args, **kwargs)


def save_png(fig: Any, path: str | Path, *, dpi: int = 130) -> Path:
    """Write a figure as PNG atomically and close it; returns the path."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    plt.close(fig)
    return write_atomic(path, buffer.getvalue())
