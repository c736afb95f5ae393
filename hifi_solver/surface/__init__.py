"""The rough surfaces: height maps, elastic-plastic contact, flow factors, their tables and the
tables' interpolation (docs/model.md 3.6).
"""
