"""DESIGN.md's name of :mod:`hifi_solver.surface.flow_factors`
(``hifi_solver.flow_factors.compute_flow_factors``), kept for the outside checks that import it
from here."""

from hifi_solver.surface.flow_factors import *  # noqa: F403
from hifi_solver.surface.flow_factors import __all__  # noqa: F401
