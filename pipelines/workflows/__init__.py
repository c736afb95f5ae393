"""The jobs behind the commands, callable from Python: training (``train``) and design queries
(``query``); the optimisation's are in :mod:`pipelines.optimization`.

The command-line adapters in :mod:`pipelines.cli` parse options and call these.
"""
