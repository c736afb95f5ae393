"""DESIGN.md's name of :mod:`hifi_solver.film.reynolds` (``hifi_solver.reynolds.solve_stationary``),
kept for the outside checks that import it from here."""

from hifi_solver.film.reynolds import *  # noqa: F403
from hifi_solver.film.reynolds import __all__  # noqa: F401
