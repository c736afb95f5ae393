"""High-fidelity model of a twin land oil control ring over the engine cycle.

Söderfjäll, Almqvist, Larsson, "A model for twin land oil control rings": homogenised Reynolds
films with mass-conserving cavitation, rough contact, ring dynamics in the groove and the
elastic cross section, coupled in one implicit solve. See docs/model.md for the model.
"""

from hifi_solver._version import SOLVER_VERSION, __version__
from hifi_solver.case import SimulationCase, default_case

__all__ = [
    "SOLVER_VERSION", "CycleResult", "SimulationCase", "__version__", "default_case", "preset_case", "simulate_cycle",
]  # fmt: skip


def __getattr__(name: str):
    # Deferred: the solver pulls in scipy and the surface and section models, which `tlocr
    # --help` and `tlocr case validate` must not pay for.
    if name == "simulate_cycle":
        from hifi_solver.dynamics.cycle import simulate_cycle

        return simulate_cycle
    if name == "preset_case":
        from hifi_solver.presets import preset_case

        return preset_case
    if name == "CycleResult":
        from hifi_solver.results import CycleResult

        return CycleResult
    raise AttributeError(f"module 'hifi_solver' has no attribute {name!r}")
