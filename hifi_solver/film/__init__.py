"""The oil films: the Reynolds operator and its solvers, the cavitation models, the viscous
friction of a land (docs/model.md 3.4, 3.5, 3.7).
"""
