"""The README's quickstart: a case changed, saved and solved with a sensitivity, and a bad value refused
(run by the tests, which check what it prints)."""

from hifi_solver import default_case, simulate_cycle

case = default_case()  # the paper's engine at 1200 rpm, the default ring
narrow = case.replace(**{"ring.land_width_upper": 0.15e-3})
narrow.to_toml("narrow.toml")  # every field, with its unit and source
result = simulate_cycle(narrow, sensitivities=["ring.land_width_upper"])
print(f"FMEP {result.scalars['fmep_total']:.1f} Pa, upper land MOFT {result.scalars['moft_min_upper'] * 1e6:.3f} um")
slope = result.sensitivities.derivatives["ring.land_width_upper"]["fmep_total"]
print(f"FMEP per 0.01 mm more upper land: {slope * 1e-5:+.2f} Pa")
try:
    case.replace(**{"ring.land_width_upper": -1e-4})
except ValueError as error:
    print(error)  # names the field, the value and the allowed range
