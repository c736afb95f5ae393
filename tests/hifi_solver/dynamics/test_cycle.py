"""The coupled cycle solver: Jacobian, conservation, friction work, convergence and failures."""

import math

import numpy as np
import pytest

from hifi_solver import simulate_cycle
from hifi_solver.dynamics.cycle import RIGID, CoupledSystem, section_properties
from hifi_solver.dynamics.ring import RingGeometry
from hifi_solver.surface.mixed import groove_contact, mixed_lubrication
from tests.support import SMALL, small_case


def _system(case):
    geometry = RingGeometry.from_case(case, section_properties(case))
    return CoupledSystem(case, geometry, mixed_lubrication(case), groove_contact(case))


def _state(system, crank_angle_deg, *, h_r, z_g, phi, v_z, seed=0):
    """A state with film pressures across the cavitation transition and above it, in contact."""
    layout = system.layout
    s = layout.slices
    rng = np.random.default_rng(seed)
    y = np.zeros(layout.size)
    for name in ("p_upper", "p_lower", "flank_upper", "flank_lower"):
        count = layout.count(name)
        y[s[name]] = rng.choice([-1.5e5, -0.5e5, 3e5, 2e6], size=count) + rng.uniform(-1e4, 1e4, count)
    if layout.lcp:
        for name in ("fill_upper", "fill_lower"):
            y[s[name]] = rng.uniform(0.5, 0.95, layout.land_interior)
    y[s["modes"]] = 1e-9 * rng.normal(size=layout.modes)
    for name, value in {"h_r": h_r, "z_g": z_g, "phi": phi, "v_r": 1e-4, "v_z": v_z, "omega": 0.3}.items():
        y[layout.index(name)] = value
    rigid = y[[layout.index(name) for name in RIGID]]
    count = 2 * layout.land_interior + 2 * layout.flank_interior  # the interior film nodes
    stored = (np.full(count, 2e-10), np.full(count, 1.9e-10))
    inputs = system.inputs(crank_angle_deg, (3000.0, -4000.0, 1000.0), (0.99 * rigid, 0.97 * rigid), stored)
    return y, inputs


SUMMARY_KEYS = (
    "fmep_total", "fmep_viscous", "fmep_boundary", "moft_min_upper", "moft_min_lower", "oil_left_downstroke",
    "oil_left_upstroke", "contact_pressure_max", "friction_work", "wall_time",
)  # fmt: skip

STATES = {
    "mid-stroke": {"crank_angle_deg": 90.0, "h_r": 0.9e-6, "z_g": 40e-6, "phi": 2e-5, "v_z": 0.05},
    "near TDC": {"crank_angle_deg": 359.0, "h_r": 0.6e-6, "z_g": 95e-6, "phi": -1e-5, "v_z": -0.01},
    "near BDC": {"crank_angle_deg": 181.0, "h_r": 0.6e-6, "z_g": 5e-6, "phi": 1e-5, "v_z": 0.02},
    "in contact": {"crank_angle_deg": 10.0, "h_r": 0.35e-6, "z_g": 99e-6, "phi": 3e-5, "v_z": 0.0},
}


@pytest.mark.parametrize("model", ["haggstrom", "lcp", "half_sommerfeld"])
@pytest.mark.parametrize("where", list(STATES))
def test_coupled_jacobian_matches_finite_differences(model, where):
    """Every entry of the coupled Jacobian against central differences of the residual."""
    friction_speed = "ring" if where == "near TDC" else "piston"  # exercise the ring-speed ramp too
    flank_film = "cavitating" if where in ("mid-stroke", "near BDC") else "flooded"  # and both flank films
    friction_sign = "piston" if where in ("near TDC", "near BDC") else "sliding"  # and both friction signs
    flank_contact = {"groove.contact_offset": 0.5e-6, "groove.contact_scale": 3.0} if where == "in contact" else {}
    case = small_case(**{"interface.cavitation": model, "interface.friction_speed": friction_speed,
                         "interface.friction_sign": friction_sign, "groove.flank_film": flank_film,
                         "numerics.land_nodes": 9, "numerics.flank_nodes": 5, "numerics.elastic_modes": 3,
                         **flank_contact})  # fmt: skip
    system = _system(case)
    y, inputs = _state(system, **STATES[where])
    analytic = system.evaluate(y, inputs).jacobian
    numeric = np.zeros_like(analytic)
    for j in range(y.size):
        step = 1e-6 * system.scales.unknowns[j]
        plus, minus = y.copy(), y.copy()
        plus[j] += step
        minus[j] -= step
        numeric[:, j] = (system.evaluate(plus, inputs).residual - system.evaluate(minus, inputs).residual) / (2 * step)
    scale = system.scales.unknowns[None, :] / system.scales.residuals[:, None]
    error = np.abs((analytic - numeric) * scale)
    entry = np.abs(numeric * scale)
    row_size = np.max(entry, axis=1, keepdims=True)
    # Entry by entry: central differences with a step of 1e-6 of each unknown's scale err by
    # O(1e-12) relative on the smooth parts, and by round-off of the residual (~1e-16 of the row's
    # residual over a 1e-6 step, below 1e-9 of the row size here); 1e-4 relative to the entry
    # leaves room for the C1 kinks (Häggström joints, FB) without hiding a wrong small entry.
    allowed = 1e-4 * entry + 1e-9 * row_size + 1e-12
    worst = np.unravel_index(np.argmax(error / allowed), error.shape)
    assert np.all(error <= allowed), f"worst entry {worst}: {analytic[worst]} vs {numeric[worst]}"


@pytest.mark.parametrize("model", ["haggstrom", "lcp"])
@pytest.mark.parametrize("where", ["mid-stroke", "in contact"])
def test_an_evaluation_near_a_states_tables_is_exact_there_and_second_order_away(model, where):
    """coupled._evaluate_near, as a shadow evaluates (its surface curves to first order from its
    run's state): the same bits at that state, and an error falling as the square of the gap's
    change (fitted order) at moves of 1e-2 of the gap and below (a shadow's are ~1e-8 of it, where
    the error is round-off)."""
    from hifi_solver.dynamics.coupled import _evaluate, _evaluate_near, _land_tables

    flank_contact = {"groove.contact_offset": 0.5e-6, "groove.contact_scale": 3.0} if where == "in contact" else {}
    case = small_case(**{"interface.cavitation": model, "numerics.land_nodes": 9, "numerics.flank_nodes": 5,
                         "numerics.elastic_modes": 3, **flank_contact})  # fmt: skip
    system = _system(case)
    y, inputs = _state(system, **STATES[where])
    step = system.step_data(inputs)
    tables = _land_tables(system.data, y)
    at_y = _evaluate(system.data, step, y, np.bool_(False))
    near_y = _evaluate_near(system.data, step, y, np.bool_(False), tables)
    for exact, near in zip(at_y, near_y, strict=True):
        np.testing.assert_array_equal(near, exact)
    moves, errors = np.array([1e-2, 5e-3, 2.5e-3]) * STATES[where]["h_r"], []
    for move in moves:
        moved = y.copy()
        moved[system.layout.index("h_r")] += move
        exact = _evaluate(system.data, step, moved, np.bool_(False))
        near = _evaluate_near(system.data, step, moved, np.bool_(False), tables)
        change = np.abs(exact[2] - at_y[2]).max()  # the residual's own change, first order in the move
        errors.append(np.abs(near[2] - exact[2]).max() / change)
    order = np.polyfit(np.log(moves), np.log(errors), 1)[0]
    # The error over the first-order change is first order in the move (the curves' second order);
    # the round-off, ~1e-13 of the change at these moves, is far below it.
    assert 0.8 < order < 1.2, (order, errors)
    assert max(errors) < 5e-2  # 1.8 times the move over the gap here


@pytest.mark.parametrize("model", ["haggstrom", "half_sommerfeld"])
@pytest.mark.parametrize("where", list(STATES))
def test_output_jacobian_matches_finite_differences(model, where):
    """The derivatives of the outputs the tangent moves to first order (coupled._output_jacobian)
    and of the stored volumes, against central differences of an evaluation; NaN rows exactly
    for the outputs it does not linearise."""
    from hifi_solver.dynamics.coupled import LINEARISED_OUTPUTS, OUTPUTS, _land_tables, _output_jacobian

    flank_film = "cavitating" if where in ("mid-stroke", "near BDC") else "flooded"
    flank_contact = {"groove.contact_offset": 0.5e-6, "groove.contact_scale": 3.0} if where == "in contact" else {}
    case = small_case(**{"interface.cavitation": model, "groove.flank_film": flank_film, "numerics.land_nodes": 9,
                         "numerics.flank_nodes": 5, "numerics.elastic_modes": 3, **flank_contact})  # fmt: skip
    system = _system(case)
    y, inputs = _state(system, **STATES[where])
    tables = _land_tables(system.data, y)
    d_outputs, d_stored_pressure, d_stored_border = _output_jacobian(system.data, system.step_data(inputs), y, tables)
    films = d_stored_pressure.size
    d_stored = np.zeros((films, y.size))
    d_stored[np.arange(films), np.arange(films)] = d_stored_pressure
    d_stored[:, films:] = d_stored_border

    def evaluated(state):
        evaluation = system.evaluate(state, inputs)
        return np.array(list(evaluation.outputs.values())), np.concatenate(list(evaluation.stored.values()))

    numeric_outputs, numeric_stored = np.zeros_like(d_outputs), np.zeros_like(d_stored)
    for j in range(y.size):
        step = 1e-6 * system.scales.unknowns[j]
        plus, minus = y.copy(), y.copy()
        plus[j] += step
        minus[j] -= step
        (outputs_plus, stored_plus), (outputs_minus, stored_minus) = evaluated(plus), evaluated(minus)
        numeric_outputs[:, j] = (outputs_plus - outputs_minus) / (2 * step)
        numeric_stored[:, j] = (stored_plus - stored_minus) / (2 * step)
    linearised = np.zeros(len(OUTPUTS), dtype=bool)
    linearised[list(LINEARISED_OUTPUTS)] = True
    assert np.all(np.isnan(d_outputs[~linearised]))
    # Per unit move of each unknown's scale: central differences at 1e-6 of the scale err by
    # O(1e-12) relative on the smooth parts and by round-off (~1e-16 of the output over 1e-6);
    # 1e-4 of the entry leaves room for the C1 joints (Häggström's, the pressure's positive part)
    # without hiding a wrong small entry, as for the residual's Jacobian above.
    for name, analytic, numeric in (("outputs", d_outputs[linearised], numeric_outputs[linearised]),
                                    ("stored", d_stored, numeric_stored)):  # fmt: skip
        analytic, numeric = analytic * system.scales.unknowns, numeric * system.scales.unknowns
        error, entry = np.abs(analytic - numeric), np.abs(numeric)
        allowed = 1e-4 * entry + 1e-9 * np.max(entry, axis=1, keepdims=True) + 1e-300
        worst = np.unravel_index(np.argmax(error / allowed), error.shape)
        assert np.all(error <= allowed), f"{name}: worst entry {worst}: {analytic[worst]} vs {numeric[worst]}"


@pytest.fixture(scope="module")
def small_run():
    return simulate_cycle(small_case())


def test_small_default_case_becomes_periodic(small_run, report):
    result = small_run
    summary = result.summary()
    assert result.converged, result.reason
    for key in SUMMARY_KEYS:
        assert math.isfinite(summary[key]), key
    # Friction dissipates: positive viscous and boundary work, force against the sliding speed.
    assert summary["fmep_viscous"] > 0
    assert summary["fmep_boundary"] >= 0
    mid_stroke = (result.crank_angle_deg > 60) & (result.crank_angle_deg < 120)
    assert np.all(result.friction_total[mid_stroke] * result.sliding_speed[mid_stroke] < 0)
    # The land rides on a film of the order of the roughness (Sq ~ 0.5 um), not on zero or mm.
    assert 0.1e-6 < summary["moft_min_upper"] < 5e-6
    report("small case FMEP total", summary["fmep_total"], "Pa")
    report("small case cycles, steps, Newton iterations",
           f"{summary['cycles']:g}, {summary['steps']:.0f}, {summary['newton_iterations']:.0f}")  # fmt: skip


def test_film_above_the_plateau_is_the_moft_less_the_core_upper_limit(small_run, report):
    """The plateau MOFT outputs are the mean-plane ones less the liner's core upper limit (ISO 13565-2)."""
    from hifi_solver.surface.mixed import case_surface
    from hifi_solver.surface.topography import roughness_parameters

    plateau = roughness_parameters(case_surface(small_case())[0]).core_upper_limit
    summary = small_run.summary()
    report("small case liner plateau above the mean plane", plateau, "m")
    assert plateau > 0  # a plateau-honed liner: deep valleys pull the mean plane below the plateau
    for land in ("upper", "lower"):
        # Exact up to the rounding of one subtraction (1e-22 m on films of 1e-6 m).
        assert summary[f"moft_plateau_min_{land}"] == pytest.approx(summary[f"moft_min_{land}"] - plateau, abs=1e-20)
        offset = small_run.curves[f"moft_{land}"] - small_run.curves[f"moft_plateau_{land}"]
        np.testing.assert_allclose(offset, plateau, rtol=1e-12)


def test_mass_balance_over_the_cycle(small_run, report):
    """Two measures: the cycle balance with the fluxes integrated by the trapezoidal rule on the
    steps (bounded by the O(dt^2) difference between that rule and BDF2; the issue asks < 1e-4),
    and the step-by-step balance with BDF2's own weights (bounded by the Newton tolerance, 1e-6
    of the flux scale per row, summed over the land's ~20 rows)."""
    for land in ("upper", "lower"):
        cycle_error = small_run.summary()[f"mass_balance_error_{land}"]
        step_error = small_run.summary()[f"step_balance_error_{land}"]
        report(f"cycle mass balance error (trapezoid on the steps), {land} land", cycle_error)
        report(f"largest step mass balance error (BDF2 weights), {land} land", step_error)
        assert cycle_error < 1e-4
        assert step_error < 1e-4


def test_friction_work_from_the_output_arrays(small_run, report):
    """-integral of friction_total * sliding_speed over the output grid against the solver's own steps.

    The output grid is linear interpolation of the step values at 1 deg: the trapezoidal rule
    on it errs by O(1 deg^2) of the power's curvature, largest at the reversals; seen ~1.5e-4
    on the small case, asserted at 1e-3.
    """
    case = small_case()
    curves = small_run.curves
    seconds = curves["crank_angle_deg"] / (6.0 * case.engine.speed_rpm)
    power = -curves["friction_total"] * curves["sliding_speed"]
    work = float(np.sum(0.5 * (power[1:] + power[:-1]) * np.diff(seconds)))
    error = work / small_run.summary()["friction_work"] - 1
    report("friction work: output grid against solver steps, relative difference", error)
    assert abs(error) < 1e-3


@pytest.mark.parametrize("u_lim", [0.4, 0.0])
def test_boundary_friction_never_does_positive_work(u_lim, report):
    """The asperity force opposes the ring's sliding at every step, also near the dead centres
    where the ring crosses its groove against the piston (the paper's g on the piston speed
    alone pushed the ring there). Exactly: the force is -mu_b W_c |g| times the sliding speed's
    sign, so each step's power is a product of opposite signs."""
    # A thinner oil (two thirds of the default viscosity) lets the ring cross its groove against
    # the piston for more steps (26 at u_lim 0.4 m/s and at 0) than the default oil.
    run = simulate_cycle(small_case(**{"interface.u_lim": u_lim, "oil.vogel_a": 5e-5}))
    assert run.converged, run.reason
    steps = run.extra["steps"]
    power = steps.boundary * steps.sliding_speed
    against_piston = np.sign(steps.sliding_speed) != np.sign(steps.piston_speed)
    report(f"u_lim = {u_lim}: steps sliding against the piston, largest boundary power [W/m]",
           f"{int(against_piston.sum())}, {power.max():.3g}")  # fmt: skip
    assert against_piston.any()  # the case exercises the reversal
    assert power.max() <= 0.0


def test_revolution_periodicity_matches_the_full_cycle(small_run, report):
    """Without gas pressures the forcing repeats every revolution; gas curves (here zero) force 720 deg periods."""
    zero_gas = {"gas.crank_angle_deg": (0.0, 720.0), "gas.pressure_above": (0.0, 0.0), "gas.pressure_below": (0.0, 0.0)}
    full = simulate_cycle(small_case(**zero_gas))
    assert full.converged, full.reason
    difference = full.summary()["fmep_total"] / small_run.summary()["fmep_total"] - 1
    report("FMEP, 720 deg periods against revolution periods, relative difference", difference)
    assert abs(difference) < 1e-3  # both are periodic to 1e-3 (numerics.periodicity_tolerance)


def test_curves_are_on_the_fixed_output_grid(small_run):
    points = small_case().numerics.output_points
    np.testing.assert_allclose(small_run.crank_angle_deg, np.linspace(0, 720, points))
    frame = small_run.to_frame()
    assert len(frame) == points
    at_dead_centres = frame.oil_left.to_numpy()[[0, (points - 1) // 4, (points - 1) // 2]]
    assert np.isnan(at_dead_centres).all()  # |U| ~ 0 at 0, 180, 360 deg: no oil-left value
    assert np.isfinite(frame.oil_left.to_numpy()[(points - 1) // 8])  # mid-stroke


def test_a_run_out_of_time_says_why():
    result = simulate_cycle(small_case(**{"numerics.wall_time_limit": 0.01}))
    assert not result.converged
    assert "wall-clock limit" in result.reason
    assert result.timed_out
    assert result.summary()["converged"] == 0.0


def test_a_tight_periodicity_tolerance_converges_and_never_reports_the_start_up(small_run, report):
    """Periodicity is judged on the ring's state at the revolution boundary with friction work and
    oil left, so it converges geometrically (the ring's motion is damped) rather than stalling at
    the jitter of MOFT minima read off the steps; the start-up revolution is never in the cycle."""
    tight = simulate_cycle(small_case(**{"numerics.periodicity_tolerance": 1e-5}))
    assert tight.converged, tight.reason
    for result, tolerance in ((small_run, 1e-3), (tight, 1e-5)):
        # Start-up revolution + the reported two: at least 1.5 cycles of 720 deg were simulated.
        assert result.summary()["cycles"] >= 1.5
        assert result.summary()["periodicity_error"] < tolerance
    difference = small_run.summary()["fmep_total"] / tight.summary()["fmep_total"] - 1
    report("small case: revolutions to periodicity at tolerance 1e-3 and 1e-5",
           f"{2 * small_run.summary()['cycles']:.0f}, {2 * tight.summary()['cycles']:.0f}")  # fmt: skip
    report("small case: FMEP at tolerance 1e-3 against 1e-5, relative difference", difference)
    assert abs(difference) < 1e-3


def test_not_periodic_within_max_cycles_says_why():
    result = simulate_cycle(small_case(**{"numerics.max_cycles": 1, "numerics.periodicity_tolerance": 1e-12}))
    assert not result.converged
    assert "not periodic" in result.reason


def test_simulate_command_writes_its_results_and_says_when_it_failed(tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "run"
    assignments = [f"{path}={value}" for path, value in {**SMALL, "numerics.wall_time_limit": 0.01}.items()]
    command = [sys.executable, "-m", "pipelines.cli", "simulate", "--out", str(out), "--json"]
    for assignment in assignments:
        command += ["--set", assignment]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 1, result.stderr  # a run that did not converge is a runtime failure
    summary = json.loads(result.stdout)  # strict JSON: a failed run's scalars are null, not NaN
    assert summary["converged"] == 0.0
    assert "wall-clock limit" in summary["reason"]
    assert json.loads((out / "summary.json").read_text())["reason"] == summary["reason"]
    for name in ("cycle.parquet", "case.toml", "moft.png", "friction.png", "fmep.png", "motion.png"):
        assert (out / name).exists(), name


def test_twist_sign_convention_of_loads_and_moments():
    """phi > 0 opens the gap at zeta > 0; a load's moment is the load times d(gap)/d(phi).

    The finite-difference Jacobian test cannot catch a sign error shared by the residual and the
    Jacobian, so the convention of ring.py is checked here directly: pressure on the upper land
    alone must twist the ring positively, on the lower land negatively, and the moment must be the
    sum of the nodal loads times their zeta (plus the expander and friction terms).
    """
    case = small_case(**{"numerics.elastic_modes": 0})
    system = _system(case)
    layout, geometry = system.layout, system.geometry
    s = layout.slices
    gaps_open = {"h_r": 5e-6, "z_g": 50e-6, "phi": 0.0, "v_z": 0.0}  # no land or flank contact
    moments = {}
    for land in ("upper", "lower"):
        y, inputs = _state(system, 90.0, **gaps_open)
        for name in ("p_upper", "p_lower", "flank_upper", "flank_lower"):
            y[s[name]] = 0.0
        y[s[f"p_{land}"]] = 1e6
        outputs = system.evaluate(y, inputs).outputs
        loads = system.land_grid[land].volumes[1:-1] * 1e6
        expected = float(system.zeta[land][1:-1] @ loads) - geometry.expander_load * geometry.seat_zeta
        expected += outputs["friction"] * geometry.face_arm
        assert outputs["moment"] == pytest.approx(expected, rel=1e-12)
        moments[land] = outputs["moment"] + geometry.expander_load * geometry.seat_zeta
    assert moments["upper"] > 0 > moments["lower"]
    h_upper, _ = geometry.land_gaps(1e-6, 1e-4, np.zeros(geometry.section.modes))
    assert h_upper[-1] > h_upper[0]  # phi > 0 opens the top of the upper land
