"""What chose each design of the loop's record (its ``member``), read by the loop that writes the
record (pipelines.optimization.loop, pipelines.optimization.sqp) and by the study that mirrors it
(pipelines.optimization.study): None for the model's mean, a member's index for its Thompson draw,
or one of the codes below."""

from __future__ import annotations

from typing import Any

__all__ = ["EXPECTED_IMPROVEMENT", "SQP", "source"]

# A design chosen by the model's constrained expected improvement (pipelines.optimization.acquisition.choose).
EXPECTED_IMPROVEMENT = "ei"
# A design the SQP on the solver's values and gradients asked for (pipelines.optimization.sqp).
SQP = "sqp"


def source(member: Any) -> str:
    """The name of what chose a design of ``member``: "mean", "sqp", "ei" or "thompson"."""
    if member is None:
        return "mean"
    if member == SQP:
        return SQP
    return "ei" if member == EXPECTED_IMPROVEMENT else "thompson"
