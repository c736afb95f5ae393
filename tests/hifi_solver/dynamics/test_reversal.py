"""The reversal study's parts: the paper's friction sign, flank contact controls, twist overrides,
the curves on the solver's steps, the presets and the reversal measures (docs/model.md 6.6)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from hifi_solver import preset_case, simulate_cycle
from hifi_solver.dynamics.reversal import largest_peak, reversals
from hifi_solver.dynamics.ring import section_properties
from hifi_solver.presets import PRESETS
from hifi_solver.structure.section import section_model
from hifi_solver.surface.mixed import groove_contact
from tests.support import SMALL, small_case


@pytest.fixture(scope="module")
def paper_sign_run():
    # A thinner oil lets the ring cross its groove against the piston for more steps (as in
    # tests/hifi_solver/dynamics/test_cycle.py::test_boundary_friction_never_does_positive_work).
    return simulate_cycle(small_case(**{"interface.friction_sign": "piston", "oil.vogel_a": 5e-5}))


def test_the_paper_sign_opposes_the_piston_and_can_do_positive_work(paper_sign_run, report):
    """Eq. 8: the asperity force is -mu_b W_c g(U_p), so its power on the piston's motion is never
    positive, while on the ring's sliding it is where the two speeds differ in sign."""
    assert paper_sign_run.converged, paper_sign_run.reason
    steps = paper_sign_run.extra["steps"]
    against_piston = steps.boundary * steps.piston_speed
    on_sliding = steps.boundary * steps.sliding_speed
    report("paper's sign: steps with positive boundary power, largest [W/m]",
           f"{int((on_sliding > 0).sum())}, {on_sliding.max():.3g}")  # fmt: skip
    assert against_piston.max() <= 0.0
    assert on_sliding.max() > 0.0


def test_flank_contact_offset_and_scale_shift_the_curve_exactly():
    """P_c(g) becomes scale * P_c(g - offset): the spline's knots move and log P gains log(scale), so
    the shifted curve equals the original at the shifted separations to round-off."""
    base = groove_contact(small_case())
    offset, scale = 0.4e-6, 2.5
    shifted = groove_contact(small_case(**{"groove.contact_offset": offset, "groove.contact_scale": scale}))
    h = np.linspace(0.2e-6, 6e-6, 97)
    value, slope = shifted.contact_pressure(h)
    expected_value, expected_slope = base.contact_pressure(h - offset)
    np.testing.assert_allclose(value, scale * expected_value, rtol=1e-12)
    np.testing.assert_allclose(slope, scale * expected_slope, rtol=1e-9)  # the local coordinate's round-off


def test_twist_overrides_replace_the_section_model_and_keep_its_cache_key(monkeypatch):
    case = small_case()
    model = section_model(case)
    changed = case.replace(**{"ring.twist_stiffness": 12.5, "ring.twist_inertia": 3e-7})
    properties = section_properties(changed)
    assert properties.twist_stiffness == 12.5
    assert properties.polar_inertia == 3e-7
    assert section_properties(case).twist_stiffness == model.twist_stiffness
    # The overrides are no part of the FE model: the cached model is found, not rebuilt.
    import hifi_solver.structure.section as section

    def refuse(*args, **kwargs):
        raise AssertionError("the section model was rebuilt for a change of the twist overrides")

    monkeypatch.setattr(section, "build_section", refuse)
    assert section_model(changed).twist_stiffness == model.twist_stiffness


def test_a_quasi_static_twist_holds_the_moment_balance_at_every_step(report):
    """With ring.twist_inertia = 0 the twist row is M - K_phi phi = 0: the Newton tolerance bounds
    it by 1e-6 of its scale R_t * land spacing at every step (1e-5 leaves room for the scaling)."""
    case = small_case(**{"ring.twist_inertia": 0.0})
    run = simulate_cycle(case)
    assert run.converged, run.reason
    steps = run.extra["steps"]
    stiffness = section_properties(case).twist_stiffness
    imbalance = np.abs(steps.moment - stiffness * steps.phi) / (case.ring.expander_load * case.ring.land_spacing)
    report("quasi-static twist: largest moment imbalance over R_t * spacing", float(imbalance.max()))
    assert imbalance.max() < 1e-5


def test_step_curves_are_the_steps_with_the_summary_minima(paper_sign_run):
    run = paper_sign_run
    steps, curves = run.extra["steps"], run.step_curves
    angles = curves["crank_angle_deg"]
    assert angles.size == steps.time.size
    assert angles[0] == 0.0
    assert np.all(np.diff(angles) > 0)
    for land in ("upper", "lower"):
        assert curves[f"moft_{land}"].min() == run.scalars[f"moft_min_{land}"]  # exactly: the same samples
        # the fixed grid is the linear interpolation of the step curves
        np.testing.assert_array_equal(
            run.curves[f"moft_{land}"], np.interp(run.curves["crank_angle_deg"], angles, curves[f"moft_{land}"])
        )
    frame = run.to_frame(on_steps=True)
    assert len(frame) == angles.size
    assert list(frame.columns) == list(run.to_frame().columns)


def test_a_failed_run_has_no_step_curves():
    failed = simulate_cycle(small_case(**{"numerics.wall_time_limit": 0.01}))
    assert not failed.converged
    assert failed.step_curves == {}
    with pytest.raises(ValueError, match="on_steps"):
        failed.to_frame(on_steps=True)


def test_simulate_stores_the_curves_on_the_steps(tmp_path):
    out = tmp_path / "run"
    command = [sys.executable, "-m", "pipelines.cli", "simulate", "--out", str(out), "--json", "--preset", "paper-fig7"]
    for path, value in SMALL.items():
        command += ["--set", f"{path}={value}"]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    frame = pd.read_parquet(out / "cycle.parquet")
    assert np.ptp(np.diff(frame.crank_angle_deg)) > 0.1  # the steps' uneven angles, not the 1 deg grid
    assert frame.moft_upper.min() == summary["moft_min_upper"]
    assert frame.moft_lower.min() == summary["moft_min_lower"]


def test_presets_apply_their_changes_and_name_the_allowed_ones():
    for name, preset in PRESETS.items():
        case = preset_case(name)
        for path, value in preset.changes.items():
            section, field = path.split(".")
            assert getattr(getattr(case, section), field) == value, (name, path)
        assert preset.description
        assert preset.source
    with pytest.raises(ValueError, match="paper-reversal"):
        preset_case("paper")


def test_the_cli_applies_a_preset_before_the_set_changes():
    command = [sys.executable, "-m", "pipelines.cli", "case", "show", "--preset", "paper-reversal",
               "--set", "interface.u_lim=0.2"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert 'friction_sign = "piston"' in result.stdout
    assert "expander_load = 1400.0" in result.stdout
    assert "u_lim = 0.2" in result.stdout


def test_largest_peak_measures_a_bump_above_the_trend():
    """A Gaussian bump of 30 nm (sigma 0.1 deg) on a trend rising 2 nm/deg: its prominence is its height
    less the trend's rise from the peak to its right base, the curve's minimum 3.55 sigma later
    (2 nm/deg * 0.355 deg + 0.06 nm of bump left = 0.77 nm): 29.2 nm."""
    angles = np.sort(np.concatenate([np.linspace(350, 370, 400), np.linspace(361.0, 362.0, 300)]))
    trend = 600e-9 + 2e-9 * (angles - 360.0)
    bump = 30e-9 * np.exp(-0.5 * ((angles - 361.5) / 0.1) ** 2)
    peak = largest_peak(angles, trend + bump, 360.3, 365.0)
    assert abs(peak.angle_deg - 361.5) < 0.01
    assert 29.1e-9 < peak.amplitude < 29.35e-9
    assert largest_peak(angles, trend, 360.3, 365.0).amplitude == 0.0  # no peak, no amplitude


def test_reversals_refuse_a_failed_run():
    failed = simulate_cycle(small_case(**{"numerics.wall_time_limit": 0.01}))
    with pytest.raises(ValueError, match="converged"):
        reversals(failed, small_case())


@pytest.mark.slow
def test_the_reversal_study_passes_its_checks(tmp_path):
    """validation/reversal_bump.py: issue 33's checks on the paper-fig7 and paper-reversal presets (2 min)."""
    result = subprocess.run([sys.executable, "validation/reversal_bump.py", "--out", str(tmp_path)],
                            capture_output=True, text=True)  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "FAIL" not in result.stdout
    assert (tmp_path / "reversal_bump.png").exists()
