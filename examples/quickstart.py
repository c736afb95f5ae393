"""The README's quickstart: build, change, save and check a case (run by the tests)."""

from hifi_solver import default_case
from hifi_solver.kinematics import piston_speed
from hifi_solver.lubricant import oil_viscosity

case = default_case()  # the paper's engine, 1200 rpm
narrow = case.replace(**{"ring.land_width_upper": 0.15e-3, "engine.speed_rpm": 1500})
narrow.to_toml("narrow.toml")  # every field, with unit and source
print(piston_speed([0.0, 74.0, 180.0], narrow.engine))  # m/s, positive up
print(oil_viscosity(388.15, narrow.oil))  # Pa s at 115 degC (Vogel)
try:
    case.replace(**{"ring.land_width_upper": -1e-4})
except ValueError as error:
    print(error)  # names the field, the value and the allowed range
