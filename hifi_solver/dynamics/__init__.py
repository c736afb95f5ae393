"""The ring in its groove over the cycle: the coupled system, the time stepping, the cycle's
figures and their sensitivities (docs/model.md 3.3, 3.8, 3.9).
"""
