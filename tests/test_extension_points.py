"""Each concept has one definition: a new output, cavitation model, design variable or maximised
objective is added in the places named here and nowhere else.

Each test adds its toy at run time exactly where a contributor would write it (the comments name
the file), then checks that everything downstream picked it up without being told.
"""

import math

import numpy as np
import pytest

from dataset.design_space import DesignSpace, DesignVariable, Role, default_design_space
from dataset.runner import DesignTask, run_design
from hifi_solver import default_case, outputs, simulate_cycle
from hifi_solver.dynamics import cycle
from hifi_solver.film.cavitation import CAVITATION_MODELS
from hifi_solver.film.reynolds import solve_stationary
from hifi_solver.outputs import Direction, Scalar
from hifi_solver.results import CycleResult
from pipelines.cli.common import shown_scalars
from pipelines.optimization.loop import _check_outputs
from pipelines.optimization.problem import Objective, operating_variables, ring_variables
from surrogate.building import prepare_data
from surrogate.testing import synthetic_simulate, write_synthetic_store
from tests.support import small_case

TOY_OUTPUT = Scalar("moft_min_both", "m", "minimum MOFT of both lands", Direction.MAXIMIZE, 1e6, "um")


@pytest.fixture
def toy_output(monkeypatch):
    """A new summary output: its entry in hifi_solver/outputs.py and its computation in
    hifi_solver/dynamics/metrics.py (cycle_metrics), the two files it touches."""
    monkeypatch.setitem(outputs.SCALAR_REGISTRY, TOY_OUTPUT.name, TOY_OUTPUT)
    computed = cycle.cycle_metrics

    def with_toy(case, steps, plateau_height):
        metrics = computed(case, steps, plateau_height)
        return metrics | {TOY_OUTPUT.name: min(metrics["moft_min_upper"], metrics["moft_min_lower"])}

    monkeypatch.setattr(cycle, "cycle_metrics", with_toy)


def test_a_new_output_reaches_the_summary_the_store_the_surrogate_the_displays_and_the_optimiser(toy_output, tmp_path):
    summary = simulate_cycle(small_case()).summary()
    assert summary[TOY_OUTPUT.name] == min(summary["moft_min_upper"], summary["moft_min_lower"])
    assert math.isnan(CycleResult.failed(5, "stopped", {}).summary()[TOY_OUTPUT.name])

    # The dataset store: a solver's row carries it as a column (the synthetic stand-in fills
    # every registered output), and the surrogate's training data has it as a learned output.
    space = default_design_space()
    row = run_design(DesignTask("x", 0, 0, tuple(v.default for v in space.variables), space, default_case()),
                     synthetic_simulate)  # fmt: skip
    assert np.isfinite(row[TOY_OUTPUT.name])
    data = prepare_data(write_synthetic_store(tmp_path / "store", 40, seed=0))
    assert TOY_OUTPUT.name in data.scalar_names

    # The commands show it with its label and unit; the optimiser pushes it the way it is better.
    assert (TOY_OUTPUT.name, TOY_OUTPUT.label, 1e6, "um") in shown_scalars()
    assert Objective.parse(TOY_OUTPUT.name).direction is Direction.MAXIMIZE
    _check_outputs((Objective(TOY_OUTPUT.name),), None)  # the loop accepts it before anything runs


def test_outputs_say_which_way_is_better_and_what_periodicity_watches():
    assert Objective.parse("fmep_total").direction is Direction.MINIMIZE
    assert Objective.parse("moft_min_upper").direction is Direction.MAXIMIZE
    assert Objective.parse("min:moft_min_upper").sign == 1.0
    assert [s.name for s in outputs.scalars(periodic=True)] == [
        "friction_work", "oil_left_downstroke", "oil_left_upstroke"
    ]  # fmt: skip
    assert "friction_work" not in outputs.scalar_names(learned=True)
    with pytest.raises(ValueError, match="'fmep' is not a summary output: expected one of fmep_total"):
        Objective("fmep")


class _ToyCavitation:
    """A new cavitation model: a smooth density ramp from 1 at ambient pressure down to a floor of
    0.01 over about ``width`` below it, rho / rho0 = 0.01 + 0.99 (1 + tanh(4 p / width + 2)) / 2,
    the viscosity scaled with it. Its class is all that hifi_solver/film/cavitation.py gains; its
    parameter would be a field of the case's interface section (here it reads interface.beta)."""

    name = "toy_ramp"
    complementarity = False
    kernel_code = None  # no compiled kernel: the film solvers run it, a cycle case refuses it
    starts_full_film = False

    def __init__(self, width):
        self.width = width

    @classmethod
    def from_parameters(cls, parameters, pressure_scale):
        return cls(float(parameters.beta))

    def fill(self, pressure):
        t = np.tanh(4.0 * np.asarray(pressure, dtype=float) / self.width + 2.0)
        return 0.01 + 0.495 * (1.0 + t), 0.495 * (1.0 - t**2) * 4.0 / self.width

    def viscosity_factor(self, pressure, fill):
        return self.fill(pressure)

    def continuation(self, pressure_scale):
        return ()


def test_a_new_cavitation_model_is_its_class(monkeypatch):
    monkeypatch.setitem(CAVITATION_MODELS, _ToyCavitation.name, _ToyCavitation)
    x = np.linspace(0.0, 1e-3, 201)
    h = 1e-6 * (1.0 + 4.0 * (x / x[-1] - 0.5) ** 2)  # a converging-diverging (parabolic) slider
    toy = solve_stationary(x, h, speed=10.0, viscosity=0.01, cavitation="toy_ramp", beta=2e5)
    haggstrom = solve_stationary(x, h, speed=10.0, viscosity=0.01, cavitation="haggstrom", beta=2e5)
    # The two density ramps differ only within their width beta below ambient, where pressures are
    # of the order of beta = 0.2 MPa, against a peak of about 17 MPa: loads within ~beta / peak ~ 1 %.
    assert toy.cavitation == "toy_ramp"
    assert toy.load == pytest.approx(haggstrom.load, rel=0.01)
    assert np.ptp(toy.face_flux) <= 1e-9 * abs(toy.flow)  # the flux is one number along the film

    # The case knows the new name, and refuses it at once because the cycle solver has no kernel for it.
    with pytest.raises(
        ValueError, match=r"interface\.cavitation = 'toy_ramp' is not allowed: the model has no compiled"
    ):
        default_case().replace(**{"interface.cavitation": "toy_ramp"})
    allowed = "expected one of 'haggstrom', 'lcp', 'half_sommerfeld', 'toy_ramp'"
    with pytest.raises(ValueError, match=f"'nonesuch' is not allowed: out of range; {allowed}"):
        default_case().replace(**{"interface.cavitation": "nonesuch"})


def test_a_new_design_variable_takes_its_role_from_its_case_section():
    liner = DesignVariable("liner.temperature_tdc", 400.0, 450.0, 423.15)
    clearance_as_lever = DesignVariable("groove.clearance", 0.02e-3, 0.08e-3, 0.04e-3, role="lever")
    assert liner.role is Role.OPERATING  # not a ring lever, although no rule names "liner."
    space = DesignSpace((*default_design_space().variables, liner, clearance_as_lever))
    assert liner in operating_variables(space)
    assert liner not in ring_variables(space)
    assert clearance_as_lever in ring_variables(space)
    assert [v.path for v in operating_variables(default_design_space())] == ["engine.speed_rpm", "oil.viscosity_scale"]
    # A role is stored only where it differs from its section's, so older spaces read the same.
    entries = {entry["path"]: entry for entry in space.to_dict()["variable"]}
    assert "role" not in entries["liner.temperature_tdc"]
    assert entries["groove.clearance"]["role"] == "lever"
    assert DesignSpace.from_dict(space.to_dict()) == space
    with pytest.raises(ValueError, match=r"ring\.expander_load\.role = 'knob' is not allowed: expected 'lever' or"):
        DesignVariable("ring.expander_load", 400.0, 1400.0, 750.0, role="knob")
