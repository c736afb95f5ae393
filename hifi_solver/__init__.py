"""High-fidelity model of a twin land oil control ring over the engine cycle.

Söderfjäll, Almqvist, Larsson, "A model for twin land oil control rings": homogenised Reynolds
films with mass-conserving cavitation, rough contact, ring dynamics in the groove and the
elastic cross section, coupled in one implicit solve. See DESIGN.md for the model.
"""

from hifi_solver._version import SOLVER_VERSION, __version__
from hifi_solver.case import SimulationCase, default_case

__all__ = ["SOLVER_VERSION", "SimulationCase", "__version__", "default_case"]
