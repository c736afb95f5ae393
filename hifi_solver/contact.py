"""DESIGN.md's name of :mod:`hifi_solver.surface.contact` (``hifi_solver.contact.contact_curve``),
kept for the outside checks that import it from here."""

from hifi_solver.surface.contact import *  # noqa: F403
from hifi_solver.surface.contact import __all__  # noqa: F401
