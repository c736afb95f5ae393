"""The engine's forcing of the ring: crank-slider kinematics, the oil's viscosity along the liner
(docs/model.md 3.1, 3.2).
"""
