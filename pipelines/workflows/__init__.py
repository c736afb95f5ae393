"""The jobs behind the commands, callable from Python: training (``train``), the surrogate search
(``search``), the optimisation loop on the solver (``loop``) and design queries (``query``).

The command-line adapters in :mod:`pipelines.cli` parse options and call these.
"""
