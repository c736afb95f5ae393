"""Package and solver versions."""

__version__ = "0.1.0"

# Bumped whenever numerical results change: it enters dataset row ids, so stale rows are never reused.
SOLVER_VERSION = "0.4.1"
