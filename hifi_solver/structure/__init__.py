"""The ring's cross section by finite elements: mesh, axisymmetric elasticity, the section model
the cycle reads (docs/model.md 3.8).
"""
