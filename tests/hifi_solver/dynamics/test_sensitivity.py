"""Design sensitivities: central differences on one step grid (the plateau of a step study,
linearity, the fixed grid itself, bad input) and the run's tangent against them."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from hifi_solver import default_case, simulate_cycle
from hifi_solver.dynamics.cycle import SolverFailure
from hifi_solver.dynamics.sensitivity import (
    DEFAULT_NEWTON_TOLERANCE,
    finite_difference_sensitivities,
    tangent_sensitivities,
)

FIGURES = ("fmep_total", "fmep_viscous", "fmep_boundary", "moft_min_upper", "moft_min_lower", "oil_left_downstroke",
           "oil_left_upstroke")  # fmt: skip
# A field of the section (moved mesh), one of the ring's dynamics and one of the operating point.
PATHS = ("ring.land_width_upper", "ring.expander_load", "engine.speed_rpm")


@pytest.fixture(scope="module")
def study():
    case = default_case()
    return case, {step: finite_difference_sensitivities(case, PATHS, relative_step=step) for step in (1e-3, 1e-4, 1e-5)}


def test_the_derivatives_stand_on_a_plateau_of_the_step(study):
    # On one step grid the differences converge: the truncation error c h^2 is about 1e-6 of a
    # derivative at h = 1e-4 (the change from 1e-3 to 1e-4 was at most 1.5e-4 on the default
    # case, a hundredth of that at 1e-4), and Newton's 1e-10 over 1e-5 is about 1e-5 of it.
    # 1e-4 is ten times that: a plain pair of runs, each with its own step grid, differs by
    # the step control's noise (7e-4 of the upper MOFT minimum under a 1e-9 change) over h.
    case, by_step = study
    for path in PATHS:
        for name in FIGURES:
            coarse, fine = by_step[1e-4].derivatives[path][name], by_step[1e-5].derivatives[path][name]
            scale = abs(by_step[1e-4].values[name]) / abs(case.get(path))  # the derivative of an elasticity of 1
            truncation = abs(by_step[1e-3].derivatives[path][name] / coarse - 1)
            print(f"d {name} / d {path}: {coarse:.7g} at 1e-4, {fine:.7g} at 1e-5 (elasticity {coarse / scale:+.4f}); "
                  f"at 1e-3 {truncation:.2g} off")  # fmt: skip
            assert coarse == pytest.approx(fine, rel=1e-4, abs=1e-6 * scale), (path, name)


def test_the_derivatives_keep_the_outputs_linear_relations(study):
    # fmep_total = fmep_viscous + fmep_boundary at every step, and differences are linear.
    _, by_step = study
    for path in PATHS:
        d = by_step[1e-4].derivatives[path]
        assert d["fmep_total"] == pytest.approx(d["fmep_viscous"] + d["fmep_boundary"], rel=1e-9, abs=1e-9)


def test_the_base_run_is_a_converged_run_of_the_case(study):
    # The base run is simulate_cycle's at the tighter Newton tolerance, which draws another step
    # grid (961 steps against 973 on the default case): its figures differ from the plain run's
    # by the step control's noise, 1.2e-4 at most here (moft_min_lower), within 2e-4.
    case, by_step = study
    plain = simulate_cycle(case).summary()
    for name in FIGURES:
        assert by_step[1e-4].values[name] == pytest.approx(plain[name], rel=2e-4), name
    assert by_step[1e-4].grid_steps > 500


def test_bad_input_is_refused_naming_the_argument():
    case = default_case()
    with pytest.raises(ValueError, match="paths"):
        finite_difference_sensitivities(case, [])
    with pytest.raises(ValueError, match=r"paths: interface\.cavitation"):
        finite_difference_sensitivities(case, ["interface.cavitation"])
    with pytest.raises(ValueError, match="relative_step"):
        finite_difference_sensitivities(case, ["ring.expander_load"], relative_step=0.1)
    with pytest.raises(ValueError, match="newton_tolerance"):
        finite_difference_sensitivities(case, ["ring.expander_load"], newton_tolerance=1e-3)
    with pytest.raises(ValueError, match=r"unknown case field 'ring\.no_such_field'"):
        finite_difference_sensitivities(case, ["ring.no_such_field"])
    for setting in ("numerics.land_nodes", "numerics.step_tolerance"):
        with pytest.raises(ValueError, match=f"paths: {setting} .*numerical setting"):
            finite_difference_sensitivities(case, [setting])
    from hifi_solver.dynamics.sensitivity import field_step

    with pytest.raises(ValueError, match=r"paths: surface\.pixels = 256 .*real-valued"):  # a count
        field_step(case, "surface.pixels", 1e-4)
    for tables_field in ("surface.rpk", "ring.elastic_modulus", "liner.hardness"):  # would rebuild the tables
        with pytest.raises(ValueError, match=f"paths: {tables_field} .*surface tables"):
            finite_difference_sensitivities(case, [tables_field])


def test_a_failed_base_run_is_an_error_not_a_zero():
    case = default_case().replace(**{"numerics.max_cycles": 1, "numerics.periodicity_tolerance": 1e-12})
    with pytest.raises(SolverFailure, match="did not converge"):
        finite_difference_sensitivities(case, ["ring.expander_load"])


@pytest.fixture(scope="module")
def tangent(study):
    """The tangent of the study's base run (the differences' Newton tolerance: the same step grid)."""
    case, _ = study
    tight = case.replace(**{"numerics.newton_tolerance": DEFAULT_NEWTON_TOLERANCE})
    return simulate_cycle(tight, sensitivities=PATHS)


def test_the_tangent_agrees_with_the_central_differences(study, tangent):
    # On the same step grid the tangent and the differences differentiate the same discrete
    # solution: they agree to the differences' own plateau (1e-4 of a derivative at most, and 1e-6
    # of an elasticity, as above) plus the tangent's step error (its forward difference of the
    # residual at 1e-8: 2.2e-4 of a derivative at most over the step study's 13 designs,
    # docs/benchmarks/sensitivities). Bound: issue 30's 1e-3, or 1e-5 of an elasticity.
    case, by_step = study
    found = tangent.sensitivities
    assert not found.failures
    assert found.grid_steps == by_step[1e-4].grid_steps
    worst = 0.0
    for path in PATHS:
        scale = 1.0 / abs(case.get(path))
        for name in FIGURES:
            central, ahead = by_step[1e-4].derivatives[path][name], found.derivatives[path][name]
            size = abs(by_step[1e-4].values[name]) * scale
            worst = max(worst, abs(ahead - central) / max(abs(central), size))
            assert ahead == pytest.approx(central, rel=1e-3, abs=1e-5 * size), (path, name)
    print(f"the tangent against central differences at 1e-4: {worst:.2g} of a derivative (or elasticity) at most")
    # The tangent of the periodic orbit has converged with the state: the change of its elasticities
    # between the last two periods, bound 1e-4, a tenth of the 1e-3 accuracy asked of the
    # derivatives (printed 6.4e-8).
    print(f"the tangent's periodicity: {max(found.periodicity.values()):.2g}")
    assert max(found.periodicity.values()) < 1e-4


def test_the_tangent_leaves_the_run_unchanged_to_the_bit(study, tangent):
    case, _ = study
    tight = case.replace(**{"numerics.newton_tolerance": DEFAULT_NEWTON_TOLERANCE})
    plain = simulate_cycle(tight)
    assert plain.sensitivities is None
    assert tangent.scalars == plain.scalars
    for name, curve in plain.step_curves.items():
        assert np.array_equal(tangent.step_curves[name], curve, equal_nan=True), name
    assert tangent.sensitivities.values == {name: plain.scalars[name] for name in tangent.sensitivities.values}
    d = tangent.sensitivities.derivatives["ring.expander_load"]  # the outputs' linear relation holds
    assert d["fmep_total"] == pytest.approx(d["fmep_viscous"] + d["fmep_boundary"], rel=1e-6)


def test_fields_the_section_does_not_read_build_no_section_and_keep_their_derivatives(monkeypatch):
    # Without a field the section reads, the run takes the section model from the cache and builds
    # no FE section to move; a field's shadow does not depend on the others', to the bit.
    from hifi_solver.structure import section

    case = default_case()
    beside = simulate_cycle(case, sensitivities=["engine.speed_rpm", "ring.radial_width"]).sensitivities

    def refused(*args, **kwargs):
        raise AssertionError("a section was built")

    monkeypatch.setattr(section, "build_section", refused)
    alone = simulate_cycle(case, sensitivities=["engine.speed_rpm"]).sensitivities
    assert alone.derivatives["engine.speed_rpm"] == beside.derivatives["engine.speed_rpm"]


def test_the_tangent_refuses_what_it_cannot_differentiate():
    case = default_case()
    with pytest.raises(ValueError, match=r"paths: interface\.cavitation"):
        simulate_cycle(case, sensitivities=["interface.cavitation"])
    with pytest.raises(ValueError, match=r"paths: numerics\.step_tolerance .*numerical setting"):
        tangent_sensitivities(case, ["numerics.step_tolerance"])
    with pytest.raises(ValueError, match="relative_step"):
        tangent_sensitivities(case, ["ring.expander_load"], relative_step=0.5)
    from hifi_solver.structure.section import section_model

    coarse = section_model(case, mesh_size=2 * section_model(case).mesh_size)
    with pytest.raises(ValueError, match=r"ring\.land_width_upper is not allowed with a given section model"):
        simulate_cycle(case, section=coarse, sensitivities=["ring.land_width_upper"])
    found = simulate_cycle(case, section=coarse, sensitivities=["ring.expander_load"]).sensitivities
    assert math.isfinite(found.derivatives["ring.expander_load"]["fmep_total"])
    # A given model is never moved by this code's FE, even one on the case's own mesh size.
    own = section_model(case)
    with pytest.raises(ValueError, match=r"ring\.land_width_upper is not allowed with a given section model"):
        simulate_cycle(case, section=own, sensitivities=["ring.land_width_upper"])
    with pytest.raises(ValueError, match=r"paths = 'ring\.expander_load' is not allowed: expected a list"):
        simulate_cycle(case, sensitivities="ring.expander_load")


def test_tlocr_simulate_prints_and_writes_the_sensitivities(tmp_path, capsys):
    from pipelines.cli import main

    code = main(["simulate", "--sensitivities", "ring.expander_load", "ring.land_width_upper", "--out", str(tmp_path)])
    assert code == 0
    shown = capsys.readouterr().out
    assert "ring.expander_load (1 % (7.5 N/m))" in shown
    assert "ring.land_width_upper (0.01 mm)" in shown
    record = json.loads((tmp_path / "sensitivities.json").read_text())
    found = tangent_sensitivities(default_case(), ["ring.expander_load", "ring.land_width_upper"])
    for path in ("ring.expander_load", "ring.land_width_upper"):  # the same computation
        for name in FIGURES:
            assert record["derivatives"][path][name] == pytest.approx(found.derivatives[path][name], rel=1e-12)
    assert record["display_steps"]["ring.land_width_upper"] == {"step": 1e-5, "label": "0.01 mm"}
    assert "tangent" in record["method"]
    assert (tmp_path / "sensitivities.png").stat().st_size > 0


def test_tlocr_simulate_refuses_a_bad_sensitivity_path_before_solving(tmp_path):
    command = [sys.executable, "-m", "pipelines.cli", "simulate", "--sensitivities", "interface.cavitation"]
    result = subprocess.run([*command, "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert result.returncode != 0
    assert result.stderr.strip().count("\n") == 0
    assert "--sensitivities: paths: interface.cavitation" in result.stderr
    assert not (tmp_path / "o" / "summary.json").exists()
    # --track with a tracking store that cannot be written: refused before the solve, in one line
    bad = [sys.executable, "-m", "pipelines.cli", "simulate", "--track", "--tracking-uri", "ftp://nowhere"]
    result = subprocess.run([*bad, "--out", str(tmp_path / "t")], capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0
    assert "tracking URI 'ftp://nowhere' is not allowed" in result.stderr
    assert not (tmp_path / "t" / "summary.json").exists()


def test_forward_differences_are_first_order_close_to_the_central_ones(study):
    # Forward differences err by O(h): h = 1e-4 of the field times the ratio of the second to the
    # first derivative. Bound: 1e-3 of the derivative or 1e-4 of an elasticity (a derivative near
    # zero, the lower MOFT minimum's in engine speed, has no relative error to speak of), what an
    # optimiser's gradient needs.
    case, by_step = study
    forward = finite_difference_sensitivities(case, PATHS, scheme="forward")
    worst_relative, worst_elasticity = 0.0, 0.0
    for path in PATHS:
        for name in FIGURES:
            central, ahead = by_step[1e-4].derivatives[path][name], forward.derivatives[path][name]
            scale = abs(by_step[1e-4].values[name]) / abs(case.get(path))
            worst_relative = max(worst_relative, abs(ahead / central - 1))
            worst_elasticity = max(worst_elasticity, abs(ahead - central) / scale)
            assert ahead == pytest.approx(central, rel=1e-3, abs=1e-4 * scale), (path, name)
    print(f"forward against central differences at 1e-4: {worst_relative:.2g} of a derivative, "
          f"{worst_elasticity:.2g} of an elasticity at most")  # fmt: skip
    with pytest.raises(ValueError, match="scheme"):
        finite_difference_sensitivities(case, PATHS, scheme="backward")


def test_a_store_with_sensitivities_holds_the_derivatives_of_its_designs(tmp_path):
    from dataset.design_space import DesignSpace, default_design_space
    from dataset.runner import generate, plan_generation, run_generation
    from dataset.store import load_dataset, read_metadata
    from hifi_solver.dynamics.sensitivity import column_name
    from surrogate.testing import synthetic_simulate

    space = DesignSpace(tuple(v for v in default_design_space().variables
                              if v.path in ("ring.expander_load", "ring.land_width_upper")))  # fmt: skip
    paths = space.paths
    out = tmp_path / "store"
    generate(out, n=2, seed=0, space=space, workers=1, prepare=None, progress=False, sensitivities=True)
    metadata = read_metadata(out)
    assert metadata["sensitivities"]["paths"] == list(paths)
    designs = load_dataset(out, curves=False).designs
    assert set(metadata["sensitivities"]["columns"]) <= set(designs.columns)
    assert (designs["status"] == "ok").all()
    # A row's derivatives are those of its design, computed again here (the same computation).
    row = designs.iloc[0]
    found = tangent_sensitivities(space.case([row[path] for path in paths]), list(paths))
    for path in paths:
        for name in FIGURES:
            assert row[column_name(name, path)] == pytest.approx(found.derivatives[path][name], rel=1e-12)
    # A design added to the store (as the optimisation loop adds its runs) holds them too.
    from dataset.runner import add_designs

    added = add_designs(out, [[row[path] * 1.01 for path in paths]], source="optimisation", prepare=None,
                        progress=False)[0]  # fmt: skip
    again = tangent_sensitivities(space.case([row[path] * 1.01 for path in paths]), list(paths))
    assert added[column_name("fmep_total", paths[0])] == pytest.approx(again.derivatives[paths[0]]["fmep_total"],
                                                                      rel=1e-12)  # fmt: skip
    with pytest.raises(ValueError, match="real solver"):
        add_designs(out, [[row[path] * 1.02 for path in paths]], simulate=synthetic_simulate, prepare=None)
    # A space variable the differences cannot take is refused before any design runs.
    from dataset.design_space import DesignVariable

    counted = DesignSpace((DesignVariable("surface.pixels", 64, 128, 128),))
    with pytest.raises(ValueError, match=r"paths: surface\.pixels"):
        plan_generation(tmp_path / "other", n=2, seed=0, space=counted, sensitivities=True)
    # The store is resumed with the same choice, and never with a stand-in solver.
    with pytest.raises(ValueError, match="sensitivities"):
        plan_generation(out, n=2, seed=0, space=space)
    plan = plan_generation(out, n=2, seed=0, space=space, extend=1, sensitivities=True)
    with pytest.raises(ValueError, match="real solver"):
        run_generation(plan, simulate=synthetic_simulate, prepare=None, progress=False)


def test_a_field_whose_run_fails_on_the_grid_is_nan_and_named(monkeypatch):
    # A perturbed run can fail on the base run's grid (a Newton that does not reach 1e-10 at a step
    # the base run took, no step control to shrink it): that field's derivatives are NaN with the
    # reason, the others stand.
    from hifi_solver.dynamics import cycle

    case = default_case()
    real = cycle.run_cycle

    def failing(other, *, section=None, grid=None, progress=None):
        if grid is not None and other.ring.expander_load != case.ring.expander_load:
            raise SolverFailure("a step of the given grid failed at 112.5 deg: Newton did not converge")
        return real(other, section=section, grid=grid, progress=progress)

    monkeypatch.setattr(cycle, "run_cycle", failing)
    found = finite_difference_sensitivities(case, ["ring.expander_load", "engine.speed_rpm"], scheme="forward")
    assert list(found.failures) == ["ring.expander_load"]
    assert "Newton did not converge" in found.failures["ring.expander_load"]
    assert all(math.isnan(value) for value in found.derivatives["ring.expander_load"].values())
    assert all(math.isfinite(found.derivatives["engine.speed_rpm"][name]) for name in FIGURES)


def test_tlocr_simulate_logs_the_sensitivities_to_mlflow(tmp_path):
    import mlflow

    from pipelines.cli import main

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    argv = ["simulate", "--sensitivities", "ring.expander_load", "--track", "--tracking-uri", uri,
            "--out", str(tmp_path / "run")]  # fmt: skip
    assert main(argv) == 0
    client = mlflow.MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("tlocr-simulations")
    (run,) = client.search_runs([experiment.experiment_id])
    record = json.loads((tmp_path / "run" / "sensitivities.json").read_text())
    logged = run.data.metrics["d_fmep_total_per_d_ring.expander_load"]
    assert logged == pytest.approx(record["derivatives"]["ring.expander_load"]["fmep_total"], rel=1e-12)
    assert run.data.metrics["fmep_total"] == pytest.approx(record["values"]["fmep_total"], rel=1e-12)
    names = {artifact.path for artifact in client.list_artifacts(run.info.run_id)}
    assert {"sensitivities.png", "sensitivities.json", "summary.json", "cycle.parquet"} <= names
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["sensitivities"] == record["derivatives"]


def test_the_tangent_follows_gas_pressures_and_the_complementarity_model():
    # A 720 deg period (gas pressures about firing) and the LCP cavitation model's wider band
    # (pressure and fill unknowns per node): the tangent against central differences on the same
    # grid, bound 1e-3 as above (printed: within 4e-5 of the differences).
    case = default_case().replace(**{
        "gas.crank_angle_deg": (0.0, 340.0, 370.0, 400.0, 720.0), "gas.pressure_above": (0.0, 0.0, 2e5, 0.0, 0.0),
        "gas.pressure_below": (0.0, 0.0, 0.3e5, 0.0, 0.0), "interface.cavitation": "lcp",
        "numerics.newton_tolerance": DEFAULT_NEWTON_TOLERANCE,
    })  # fmt: skip
    paths = ["ring.land_width_upper", "ring.expander_load"]
    found = tangent_sensitivities(case, paths)
    central = finite_difference_sensitivities(case, paths)
    assert found.grid_steps == central.grid_steps > 1500  # two revolutions a period
    worst = 0.0
    for path in paths:
        for name in FIGURES:
            a, b = found.derivatives[path][name], central.derivatives[path][name]
            worst = max(worst, abs(a - b) / abs(b))
            assert a == pytest.approx(b, rel=1e-3), (path, name)
    print(f"gas pressures and LCP: the tangent within {worst:.2g} of the central differences")


def test_modes_taken_from_another_case_must_fit_the_model():
    """The tangent's fields that leave the section as it is take the run's land modes
    (section_properties' ``modes``): the same properties as computing them, and a refusal where
    they cannot be this model's (another number of modes kept)."""
    from hifi_solver.dynamics.ring import section_properties
    from hifi_solver.structure.section import section_model

    case = default_case()
    model = section_model(case)
    computed = section_properties(case, model)
    taken = section_properties(case.replace(**{"ring.expander_load": 41.0}), model, modes=computed)
    assert np.array_equal(taken.mode_shapes, computed.mode_shapes)
    assert np.array_equal(taken.mode_compliance, computed.mode_compliance)
    fewer = case.replace(**{"numerics.elastic_modes": computed.modes - 1})
    with pytest.raises(ValueError, match=f"modes: {computed.modes} mode shapes .* expected {computed.modes - 1}"):
        section_properties(fewer, model, modes=computed)
