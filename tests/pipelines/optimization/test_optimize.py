"""The search core of issue 9 (pipelines.optimization.search) on fake surrogates whose outputs are analytic
functions of the design, so that optima, fronts and sensitivities are known exactly."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pytest

from dataset.design_space import default_design_space
from hifi_solver.reference import ishigami_sobol_indices, zdt1_hypervolume
from pipelines.optimization.failure import FailureClassifier
from pipelines.optimization.pareto import hypervolume_2d, least_violating_candidates, select_candidates
from pipelines.optimization.problem import (
    DEFAULT_CONSTRAINT_KINDS,
    Constraint,
    Objective,
    OperatingPoint,
    default_constraints,
    default_reference,
    design_matrix,
    operating_variables,
    parse_operating,
    ring_variables,
)
from pipelines.optimization.search import NoFeasibleDesign, predict_designs, search
from pipelines.optimization.sensitivity import sobol_sensitivity

SPACE = default_design_space()
RING = [v.path for v in ring_variables(SPACE)]
DEFAULT_POINT = parse_operating([], SPACE)

# An analytic output: unit-cube coordinates path -> (n,) in, (mean (n,), std (n,)) out.
Output = Callable[[Mapping[str, np.ndarray]], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class FakePrediction:
    mean: dict[str, np.ndarray]
    std: dict[str, np.ndarray]


@dataclass
class FakeSurrogate:
    """The surrogate interface the search uses (space, scalar_names, predict), with analytic
    outputs; it records every design matrix it is asked about and can be made to stop after a
    number of calls (an interrupted search)."""

    outputs: dict[str, Output]
    space: object = SPACE
    interrupt_after: int | None = None
    calls: list[np.ndarray] = field(default_factory=list)

    @property
    def scalar_names(self) -> tuple[str, ...]:
        return tuple(self.outputs)

    def predict(self, values: np.ndarray) -> FakePrediction:
        if self.interrupt_after is not None and len(self.calls) >= self.interrupt_after:
            raise KeyboardInterrupt
        self.calls.append(np.array(values))
        unit = {v.path: v.to_unit(values[:, k]) for k, v in enumerate(self.space.variables)}
        results = {name: output(unit) for name, output in self.outputs.items()}
        return FakePrediction({n: r[0] for n, r in results.items()}, {n: r[1] for n, r in results.items()})


def scaled(unit: Mapping[str, np.ndarray], path: str) -> np.ndarray:
    return 2.0 * unit[path] - 1.0


# -- the constrained problem with a known optimum ---------------------------------------------------
# fmep = F0 (1 + 0.2 s) (1 + 0.3 u_load + 0.2 sum_j (u_j - c_j)^2) over the other ring variables j,
# s the scaled speed; moft = M0 (1 + 0.5 u_load) with std 0.05 M0; the constraint moft >= 0.8 M0 on
# mean - 1 std gives 0.5 u_load >= -0.2 + 0.05, so the optimum is u_load = -0.3 and u_j = c_j.
F0, M0 = 1.0e5, 1.0e-6
CENTRES = dict(zip([p for p in RING if p != "ring.expander_load"], np.linspace(-0.6, 0.6, len(RING) - 1), strict=True))
OPTIMAL_LOAD = -0.3


def constrained_fmep(unit):
    quadratic = sum((scaled(unit, p) - c) ** 2 for p, c in CENTRES.items())
    mean = (
        F0
        * (1 + 0.2 * scaled(unit, "engine.speed_rpm"))
        * (1 + 0.3 * scaled(unit, "ring.expander_load") + 0.2 * quadratic)
    )
    return mean, 0.01 * mean


def constrained_moft(unit):
    mean = M0 * (1 + 0.5 * scaled(unit, "ring.expander_load"))
    return mean, np.full_like(mean, 0.05 * M0)


def constrained_surrogate(**kwargs) -> FakeSurrogate:
    return FakeSurrogate({"fmep_total": constrained_fmep, "moft_min_upper": constrained_moft}, **kwargs)


MOFT_BOUND = Constraint("moft_min_upper", 0.8 * M0, "min")


# -- ZDT1 over the ring variables ------------------------------------------------------------------
# f1 = t (the unit coordinate of the first ring variable), f2 = g (1 - sqrt(f1 / g)) with
# g = 1 + 9 mean_j (t_j - 0.5)^2 over the others: the Pareto front is f2 = 1 - sqrt(f1) at t_j = 0.5.
def zdt1_first(unit):
    first = unit[RING[0]]
    return first, np.zeros_like(first)


def zdt1_second(unit):
    g = 1 + 9 * np.mean([(unit[p] - 0.5) ** 2 for p in RING[1:]], axis=0)
    second = g * (1 - np.sqrt(unit[RING[0]] / g))
    return second, np.zeros_like(second)


def zdt1_surrogate(**kwargs) -> FakeSurrogate:
    return FakeSurrogate({"fmep_total": zdt1_first, "oil_left_downstroke": zdt1_second}, **kwargs)


# -- variables and operating points ----------------------------------------------------------------


def test_ring_and_operating_variables_split_the_space():
    assert list(SPACE.paths[:9]) == RING
    assert [v.path for v in operating_variables(SPACE)] == ["engine.speed_rpm", "oil.viscosity_scale"]


def test_parse_operating_one_point_fills_defaults():
    (point,) = parse_operating(["engine.speed_rpm=1500"], SPACE)
    assert point.as_dict() == {"engine.speed_rpm": 1500.0, "oil.viscosity_scale": 1.0}
    (both,) = parse_operating(["engine.speed_rpm=1200", "oil.viscosity_scale=1.3"], SPACE)
    assert both.as_dict() == {"engine.speed_rpm": 1200.0, "oil.viscosity_scale": 1.3}
    assert parse_operating([], SPACE) == parse_operating([";"], SPACE)
    assert DEFAULT_POINT[0].as_dict() == {"engine.speed_rpm": 1200.0, "oil.viscosity_scale": 1.0}


def test_parse_operating_several_points_by_semicolon():
    expected = (
        OperatingPoint((("engine.speed_rpm", 1000.0), ("oil.viscosity_scale", 0.8))),
        OperatingPoint((("engine.speed_rpm", 1800.0), ("oil.viscosity_scale", 1.0))),
    )
    assert parse_operating(["engine.speed_rpm=1000 oil.viscosity_scale=0.8; engine.speed_rpm=1800"], SPACE) == expected
    assert parse_operating(["engine.speed_rpm=1000,oil.viscosity_scale=0.8", ";", "engine.speed_rpm=1800"],
                           SPACE) == expected  # fmt: skip
    assert parse_operating(["engine.speed_rpm=1000", "oil.viscosity_scale=0.8;", "engine.speed_rpm=1800;"],
                           SPACE) == expected  # fmt: skip


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["engine.bore=0.13"], r"engine\.bore = '0\.13'.*unknown operating variable.*engine\.speed_rpm"),
        (["ring.expander_load=800"], r"ring\.expander_load = '800'.*ring variable"),
        (["engine.speed_rpm=fast"], r"engine\.speed_rpm = 'fast'.*\[800, 2000\] rpm"),
        (["engine.speed_rpm=nan"], r"engine\.speed_rpm = 'nan'.*\[800, 2000\]"),
        (["engine.speed_rpm=2500"], r"engine\.speed_rpm = '2500'.*\[800, 2000\] rpm"),
        (["oil.viscosity_scale=0.5"], r"oil\.viscosity_scale = '0\.5'.*\[0\.6, 1\.5\]"),
        (["engine.speed_rpm"], r"'engine\.speed_rpm'.*expected path=value"),
        (["engine.speed_rpm=900 engine.speed_rpm=1000"], r"engine\.speed_rpm is given twice"),
        (["engine.speed_rpm=900; engine.speed_rpm=900"], r"given twice"),
    ],
)
def test_parse_operating_rejects(items, message):
    with pytest.raises(ValueError, match=message):
        parse_operating(items, SPACE)


def test_design_matrix_stacks_the_points():
    points = parse_operating(["engine.speed_rpm=1000; engine.speed_rpm=1800 oil.viscosity_scale=1.4"], SPACE)
    ring = np.array([[v.low for v in ring_variables(SPACE)], [v.high for v in ring_variables(SPACE)]])
    values = design_matrix(SPACE, ring, points)
    assert values.shape == (4, 11)
    np.testing.assert_array_equal(values[:, :9], np.vstack([ring, ring]))
    np.testing.assert_array_equal(values[:, 9:], [[1000, 1.0], [1000, 1.0], [1800, 1.4], [1800, 1.4]])


# -- objectives, constraints and their aggregation ---------------------------------------------------


def test_objective_and_constraint_validation():
    with pytest.raises(ValueError, match=r"direction = 'lower'"):
        Objective("fmep_total", "lower")
    with pytest.raises(ValueError, match=r"kind = 'atmost'"):
        Constraint("fmep_total", 1.0, "atmost")
    with pytest.raises(ValueError, match=r"bound = 0.*non-zero"):
        Constraint("fmep_total", 0.0, "max")
    with pytest.raises(ValueError, match=r"lacks moft_min_lower"):
        default_constraints({"moft_min_upper": 1e-6, "contact_pressure_max": 1e7, "oil_left_downstroke": 1e-6})
    reference = {name: float(k + 1) for k, (name, _) in enumerate(DEFAULT_CONSTRAINT_KINDS)}
    assert [(c.name, c.bound, c.kind) for c in default_constraints(reference)] == [
        ("moft_min_upper", 1.0, "min"), ("moft_min_lower", 2.0, "min"), ("contact_pressure_max", 3.0, "max"),
        ("oil_left_downstroke", 4.0, "max"),
    ]  # fmt: skip


def test_aggregation_over_points_is_mean_for_objectives_and_worst_for_constraints():
    # Outputs that depend on the speed only: at unit speed t the mean is 1 + t, the std 0.1 (1 + 3 t).
    def linear(unit):
        t = unit["engine.speed_rpm"]
        return 1 + t, 0.1 * (1 + 3 * t)

    fake = FakeSurrogate({"fmep_total": linear, "moft_min_upper": linear, "contact_pressure_max": linear})
    points = parse_operating(["engine.speed_rpm=800; engine.speed_rpm=2000"], SPACE)  # t = 0 and 1
    frame = predict_designs(
        fake, np.zeros((1, 9)) + [v.default for v in ring_variables(SPACE)], operating=points,
        objectives=[Objective("fmep_total")],
        constraints=[Constraint("moft_min_upper", 0.95, "min"), Constraint("contact_pressure_max", 2.5, "max")],
        k_sigma=2.0,
    )  # fmt: skip
    row = frame.iloc[0]
    assert row["fmep_total_mean"] == pytest.approx(1.5, rel=1e-12)  # (1 + 2) / 2
    assert row["fmep_total_std"] == pytest.approx(0.25, rel=1e-12)  # (0.1 + 0.4) / 2
    # min: mean - 2 std is 0.8 at t = 0 and 1.2 at t = 1, so t = 0 is the worst: (0.8 - 0.95) / 0.95 violates.
    assert (row["moft_min_upper_min_mean"], row["moft_min_upper_min_std"]) == pytest.approx((1.0, 0.1))
    assert row["moft_min_upper_min_violation"] == pytest.approx((0.95 - 0.8) / 0.95, rel=1e-12)
    # max: mean + 2 std is 1.2 at t = 0 and 2.8 at t = 1: t = 1 is the worst, (2.8 - 2.5) / 2.5.
    assert (row["contact_pressure_max_max_mean"], row["contact_pressure_max_max_std"]) == pytest.approx((2.0, 0.4))
    assert row["contact_pressure_max_max_violation"] == pytest.approx(0.3 / 2.5, rel=1e-12)
    assert not row["feasible"]


def test_default_reference_is_the_default_designs_worst_point():
    def speed_output(unit):
        t = unit["engine.speed_rpm"]
        return 1 + t, np.zeros_like(t)

    fake = FakeSurrogate({name: speed_output for name, _ in DEFAULT_CONSTRAINT_KINDS})
    points = parse_operating(["engine.speed_rpm=800; engine.speed_rpm=2000"], SPACE)
    reference = default_reference(fake, operating=points)
    assert reference == {"moft_min_upper": 1.0, "moft_min_lower": 1.0, "contact_pressure_max": 2.0,
                         "oil_left_downstroke": 2.0}  # fmt: skip
    np.testing.assert_array_equal(fake.calls[0][:, :9], [[v.default for v in ring_variables(SPACE)]] * 2)


# -- failure classifier ---------------------------------------------------------------------------


def designs_frame(values: np.ndarray, failed: np.ndarray) -> pd.DataFrame:
    frame = pd.DataFrame(values, columns=list(SPACE.paths))
    # Half of the failures by status, half as unconverged "ok" rows: both count.
    frame["status"] = np.where(failed & (np.arange(len(failed)) % 2 == 0), "failed", "ok")
    frame["converged"] = np.where(failed & (np.arange(len(failed)) % 2 == 1), 0.0, 1.0)
    return frame


def test_failure_classifier_laplace_without_failures():
    rng = np.random.default_rng(3)
    values = SPACE.values(rng.uniform(size=(120, 11)))
    classifier = FailureClassifier.fit(designs_frame(values, np.zeros(120, bool)), SPACE)
    assert classifier.model is None
    np.testing.assert_array_equal(classifier.probability(values[:5]), np.full(5, 1 / 122))
    with pytest.raises(ValueError, match=r"lacks the column\(s\) status"):
        FailureClassifier.fit(pd.DataFrame(values, columns=list(SPACE.paths)), SPACE)


def test_failure_classifier_recovers_a_logistic_truth(report):
    # Truth: logit p = -2.5 + 2 u_load - 1.5 u_speed (u scaled to [-1, 1]); base rate about 15 %.
    rng = np.random.default_rng(11)
    n = 4000
    unit = rng.uniform(size=(n, 11))
    u = 2 * unit - 1
    coefficients = np.zeros(12)
    coefficients[[0, 1 + 6, 1 + 9]] = (-2.5, 2.0, -1.5)
    design = np.column_stack([np.ones(n), u])
    truth = 1 / (1 + np.exp(-design @ coefficients))
    failed = rng.uniform(size=n) < truth
    classifier = FailureClassifier.fit(designs_frame(SPACE.values(unit), failed), SPACE)
    assert classifier.failures == int(failed.sum())
    assert classifier.model is not None

    test_unit = rng.uniform(size=(500, 11))
    test_design = np.column_stack([np.ones(500), 2 * test_unit - 1])
    fitted = classifier.probability(SPACE.values(test_unit))
    logit_error = np.log(fitted / (1 - fitted)) - test_design @ coefficients
    # The maximum-likelihood logit's standard error at each point from the Fisher information at the
    # truth, sqrt(x^T (X^T W X)^-1 x); 4 standard errors: a 1-in-15000 event per point for a normal
    # estimate, and the L2 penalty (C = 1 against 4000 rows) shifts coefficients by about 1e-3 of that.
    information = design.T @ (design * (truth * (1 - truth))[:, None])
    standard_error = np.sqrt(np.einsum("ij,jk,ik->i", test_design, np.linalg.inv(information), test_design))
    ratio = np.abs(logit_error) / standard_error
    report("failure classifier: largest logit error / its standard error", float(ratio.max()))
    truth_at_test = 1 / (1 + np.exp(-test_design @ coefficients))
    report("failure classifier: largest probability error", float(np.abs(fitted - truth_at_test).max()))
    assert ratio.max() < 4.0, f"logit error up to {ratio.max():.2f} standard errors"


# -- the search -----------------------------------------------------------------------------------


def test_search_finds_the_constrained_optimum(report):
    fake = constrained_surrogate()
    result = search(fake, operating=DEFAULT_POINT, objectives=[Objective("fmep_total")], constraints=[MOFT_BOUND],
                    k_sigma=1.0, n_trials=2000, seed=1)  # fmt: skip
    assert result.n_trials == 2000
    best = result.front.iloc[0]
    load = ring_variables(SPACE)[6]
    found_load = 2 * load.to_unit(best["ring.expander_load"]) - 1
    speed = SPACE.variables[SPACE.paths.index("engine.speed_rpm")]
    optimum = F0 * (1 + 0.2 * (2 * speed.to_unit(speed.default) - 1)) * (1 + 0.3 * OPTIMAL_LOAD)
    relative_gap = best["fmep_total_mean"] / optimum - 1
    report("constrained optimum: scaled expander load found (exact -0.3)", float(found_load))
    report("constrained optimum: relative FMEP gap to the exact optimum", float(relative_gap))
    report("constrained optimum: feasible trials of 2000", result.n_feasible)
    # Search tolerances, not discretisation: NSGA-II's best of 2000 trials in 9 dimensions only
    # recombines sampled values, so it stops near, not at, the optimum. Over seeds 0-7 it found
    # u_load in [-0.30, -0.272] and an FMEP 0.25 % to 1.2 % above the optimum; 0.05 and 2 % keep
    # that spread with margin. The constraint itself is exact: the pessimistic MOFT never below the
    # bound, so u_load never below -0.3.
    assert best["moft_min_upper_min_violation"] <= 0
    assert -0.3 - 1e-12 <= found_load <= -0.3 + 0.05
    assert 0 <= relative_gap < 0.02
    # Without the uncertainty margin the same search goes to the mean's bound, u_load = -0.4.
    plain = search(fake, operating=DEFAULT_POINT, objectives=[Objective("fmep_total")], constraints=[MOFT_BOUND],
                   k_sigma=0.0, n_trials=2000, seed=1)  # fmt: skip
    plain_load = 2 * load.to_unit(plain.front.iloc[0]["ring.expander_load"]) - 1
    report("constrained optimum, k_sigma = 0: scaled expander load found (exact -0.4)", float(plain_load))
    # Seeds 0-7 found u_load in [-0.394, -0.372]: 0.05 above -0.4 also tells it apart from -0.3.
    assert -0.4 - 1e-12 <= plain_load <= -0.4 + 0.05


def test_search_two_objectives_approaches_the_zdt1_front(report):
    result = search(zdt1_surrogate(), operating=DEFAULT_POINT, constraints=[], n_trials=2000, seed=0)
    points = result.front[["fmep_total_mean", "oil_left_downstroke_mean"]].to_numpy()
    ratio = hypervolume_2d(points, (1.0, 1.0)) / zdt1_hypervolume((1.0, 1.0))
    report("ZDT1: front hypervolume / exact front's (2000 trials)", ratio)
    report("ZDT1: front size", len(points))
    # No trial can beat the exact front, so the ratio is at most 1 (round-off aside). Seeds 0-4
    # reached 0.972-0.976, and the non-dominated set of 2000 uniform random designs 0.76-0.77
    # (seeds 0-2): 0.95 asks for the search's level with margin and fails a search no better
    # than random sampling.
    assert ratio <= 1 + 1e-12
    assert ratio > 0.95
    # The front is the feasible non-dominated set: no row dominates another.
    for k in range(len(points)):
        dominated = np.all(points <= points[k], axis=1) & np.any(points < points[k], axis=1)
        assert not dominated.any()


def test_search_is_deterministic():
    first = search(zdt1_surrogate(), operating=DEFAULT_POINT, constraints=[], n_trials=300, seed=5)
    second = search(zdt1_surrogate(), operating=DEFAULT_POINT, constraints=[], n_trials=300, seed=5)
    pd.testing.assert_frame_equal(first.front, second.front)


def test_infeasible_constraints_raise_no_feasible_design():
    fake = constrained_surrogate()
    impossible = Constraint("moft_min_upper", 2 * M0, "min")  # the film is never above 1.5 M0
    reachable = Constraint("fmep_total", 10 * F0, "max")
    with pytest.raises(NoFeasibleDesign, match=r"no feasible design in 200 trials") as caught:
        search(fake, operating=DEFAULT_POINT, objectives=[Objective("fmep_total")],
               constraints=[reachable, impossible], n_trials=200)  # fmt: skip
    assert "moft_min_upper_min in 200 of 200 trials" in str(caught.value)
    assert list(caught.value.violations) == ["moft_min_upper_min", "fmep_total_max"]
    assert caught.value.violations["fmep_total_max"] == 0
    # every trial, least total violation first: the thickest predicted film is the least short of 2 M0
    least = caught.value.least_violating
    assert len(least) == 200
    excess = least[["moft_min_upper_min_violation", "fmep_total_max_violation"]].clip(lower=0).sum(axis=1)
    assert np.all(np.diff(excess.to_numpy()) >= 0)
    assert least["moft_min_upper_min_mean"].iloc[0] == least["moft_min_upper_min_mean"].max()
    chosen = least_violating_candidates(least, 5, ring_variables(SPACE))
    assert len(chosen) == 5
    assert chosen["trial"].is_unique
    assert chosen["trial"].iloc[0] == least["trial"].iloc[0]
    with pytest.raises(ValueError, match="k = 0"):
        least_violating_candidates(least, 0, ring_variables(SPACE))


def test_search_never_varies_the_operating_variables():
    fake = constrained_surrogate()
    points = parse_operating(["engine.speed_rpm=1000 oil.viscosity_scale=0.8; engine.speed_rpm=1800"], SPACE)
    search(fake, operating=points, objectives=[Objective("fmep_total")], constraints=[MOFT_BOUND], n_trials=200)
    assert len(fake.calls) == 4  # 200 trials in batches of 50: one prediction per batch
    for values in fake.calls:
        half = len(values) // 2
        np.testing.assert_array_equal(values[:half, 9:], np.tile([1000.0, 0.8], (half, 1)))
        np.testing.assert_array_equal(values[half:, 9:], np.tile([1800.0, 1.0], (half, 1)))
        np.testing.assert_array_equal(values[:half, :9], values[half:, :9])
        assert np.all(np.ptp(values[:, :9], axis=0) > 0)  # the ring variables do vary


def test_search_with_a_failure_classifier_respects_it():
    # Failures where the expander load is high: the fitted probability exceeds 0.1 there.
    rng = np.random.default_rng(2)
    unit = rng.uniform(size=(400, 11))
    classifier = FailureClassifier.fit(designs_frame(SPACE.values(unit), unit[:, 6] > 0.8), SPACE)
    fake = FakeSurrogate({"fmep_total": lambda unit: (-unit["ring.expander_load"], 0 * unit["ring.expander_load"])})
    result = search(fake, operating=DEFAULT_POINT, objectives=[Objective("fmep_total")], constraints=[],
                    failure=classifier, n_trials=500)  # fmt: skip
    best = result.front.iloc[0]
    assert best["failure_probability"] <= 0.1
    assert result.n_feasible < result.n_trials  # the classifier did exclude designs


def test_search_resumes_from_a_journal(tmp_path, report):
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    journal = str(tmp_path / "study.log")
    options = {"operating": DEFAULT_POINT, "objectives": [Objective("fmep_total")], "constraints": [MOFT_BOUND],
               "n_trials": 400, "study_name": "round-1"}  # fmt: skip
    interrupted = constrained_surrogate(interrupt_after=3)
    with pytest.raises(KeyboardInterrupt):
        search(interrupted, storage=JournalStorage(JournalFileBackend(journal)), **options)

    def complete_trials() -> int:
        import optuna

        study = optuna.load_study(study_name="round-1", storage=JournalStorage(JournalFileBackend(journal)))
        return len(study.get_trials(states=(optuna.trial.TrialState.COMPLETE,)))

    assert complete_trials() == 150  # three whole batches were stored before the interruption
    resumed = constrained_surrogate()
    result = search(resumed, storage=JournalStorage(JournalFileBackend(journal)), **options)
    assert result.n_trials == 400
    assert complete_trials() == 400
    assert len(resumed.calls) == 5  # only the 250 missing trials were asked
    report("resumed search: complete trials after an interruption at 150 of 400", result.n_trials)

    finished = constrained_surrogate()
    again = search(finished, storage=JournalStorage(JournalFileBackend(journal)), **options)
    assert finished.calls == []
    assert again.n_trials == 400
    pd.testing.assert_frame_equal(again.front, result.front)

    with pytest.raises(ValueError, match=r"study_name = 'round-1' was stored with other settings"):
        search(constrained_surrogate(), storage=JournalStorage(JournalFileBackend(journal)),
               **(options | {"constraints": [Constraint("moft_min_upper", 0.7 * M0, "min")]}))  # fmt: skip


def test_search_rejects_bad_options():
    fake = constrained_surrogate()
    with pytest.raises(ValueError, match=r"output\(s\) oil_left_upstroke are not allowed"):
        search(fake, operating=DEFAULT_POINT, objectives=[Objective("oil_left_upstroke")], constraints=[])
    with pytest.raises(ValueError, match=r"k_sigma = -1"):
        search(fake, operating=DEFAULT_POINT, objectives=[Objective("fmep_total")], constraints=[], k_sigma=-1.0)
    with pytest.raises(ValueError, match=r"n_trials = 0"):
        search(fake, operating=DEFAULT_POINT, objectives=[Objective("fmep_total")], constraints=[], n_trials=0)
    with pytest.raises(ValueError, match=r"storage and study_name go together"):
        search(fake, operating=DEFAULT_POINT, objectives=[Objective("fmep_total")], constraints=[], study_name="x")


# -- candidates and hypervolume --------------------------------------------------------------------


def front_frame(first, second) -> pd.DataFrame:
    return pd.DataFrame({"trial": range(len(first)), "fmep_total_mean": first, "oil_left_downstroke_mean": second})


def test_select_candidates_with_one_objective_spreads_over_the_design():
    # Best first: rows 0-2 are near copies of one design (0.01 of the range apart), row 3 lies 0.2
    # of the first variable's range away, row 4 again near row 0.
    first = ring_variables(SPACE)[0]
    span = first.high - first.low
    offsets = np.array([0.0, 0.01, 0.02, 0.2, 0.03])
    front = pd.DataFrame({"trial": range(5), "fmep_total_mean": np.arange(5) + 4e3,
                          first.path: first.low + span * (0.3 + offsets)})  # fmt: skip
    one = (Objective("fmep_total"),)
    assert select_candidates(front, 2, one, variables=[first])["trial"].tolist() == [0, 3]
    # Too few rows that far apart: the best of the rest fill up.
    assert select_candidates(front, 3, one, variables=[first])["trial"].tolist() == [0, 1, 3]
    # Without variables: the k best.
    assert select_candidates(front, 2, one)["trial"].tolist() == [0, 1]


def test_select_candidates_keeps_extremes_and_truncates_by_crowding():
    # Normalised, the interior points 0.1, 0.2, 0.5 have crowding distances 0.4, 0.8, 1.6: 0.1 goes
    # first; then 0.2 (1.0 against 1.6 for 0.5).
    first = np.array([0.0, 0.1, 0.2, 0.5, 1.0]) * 3e4 + 7e4
    front = front_frame(first, 2e-6 - first * 1e-11)
    chosen = select_candidates(front, 3)
    assert chosen["trial"].tolist() == [0, 3, 4]
    assert select_candidates(front, 5).equals(front)
    assert select_candidates(front, 2)["trial"].tolist() == [0, 4]
    duplicated = pd.concat([front, front.iloc[[1]].assign(trial=9)], ignore_index=True)
    assert select_candidates(duplicated, 10)["trial"].tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match=r"k = 1 is not allowed"):
        select_candidates(front, 1)


def test_hypervolume_2d_hand_case():
    # Staircase of (1, 3), (2, 2), (3, 1) under (4, 4): 3 x 1 + 2 x 1 + 1 x 1 = 6; a dominated point
    # and points on or beyond the reference add nothing.
    points = [(2, 2), (1, 3), (3, 1), (2.5, 2.5), (5, 0), (0, 4)]
    assert hypervolume_2d(points, (4, 4)) == 6.0
    assert hypervolume_2d(np.empty((0, 2)), (4, 4)) == 0.0


def test_hypervolume_2d_matches_the_union_of_rectangles():
    # Independent exact area: the union of the boxes [x_i, r1] x [y_i, r2] on the grid of their
    # coordinates, each grid cell inside or outside the union.
    rng = np.random.default_rng(4)
    points = rng.uniform(size=(40, 2))
    reference = np.array([1.1, 0.9])
    xs = np.unique(np.append(points[:, 0], reference[0]))
    ys = np.unique(np.append(points[:, 1], reference[1]))
    xs, ys = xs[xs <= reference[0]], ys[ys <= reference[1]]
    area = 0.0
    for x0, x1 in itertools.pairwise(xs):
        for y0, y1 in itertools.pairwise(ys):
            if np.any((points[:, 0] <= x0) & (points[:, 1] <= y0)):
                area += (x1 - x0) * (y1 - y0)
    # Both sum the same rectangles in another order: round-off only.
    assert hypervolume_2d(points, reference) == pytest.approx(area, rel=1e-12)


# -- global sensitivity ---------------------------------------------------------------------------


def test_sobol_sensitivity_of_the_ishigami_function(report):
    # Ishigami on the first three ring variables mapped to [-pi, pi]; the six others have no effect.
    def ishigami(unit):
        x1, x2, x3 = (math.pi * scaled(unit, path) for path in RING[:3])
        value = np.sin(x1) + 7 * np.sin(x2) ** 2 + 0.1 * x3**4 * np.sin(x1)
        return value, np.zeros_like(value)

    fake = FakeSurrogate({"fmep_total": ishigami})
    n = 4096
    table = sobol_sensitivity(fake, operating=DEFAULT_POINT, output="fmep_total", n=n, seed=0, bootstrap=200)
    assert len(fake.calls) == 1  # one batched prediction
    assert len(fake.calls[0]) == n * (9 + 2)
    exact = ishigami_sobol_indices()
    for order in ("first_order", "total_order"):
        estimate = table[order].to_numpy()
        half_width = 0.5 * (table[f"{order}_high"] - table[f"{order}_low"]).to_numpy()
        error = np.abs(estimate[:3] - exact[order])
        report(f"Sobol {order} (n = {n}): largest error against Ishigami", float(error.max()))
        report(f"Sobol {order} (n = {n}): largest 95 % interval half-width", float(half_width.max()))
        # Estimator error is O(n^-1/2): within two 95 % half-widths (about 4 bootstrap standard
        # errors; the bootstrap treats the rows as i.i.d., the scrambled Sobol' rows do better). The
        # half-widths themselves (measured 0.028 and 0.038 at n = 4096) must stay below 0.05, so that
        # a uselessly wide interval cannot pass the first check.
        assert np.all(error <= 2 * half_width[:3])
        assert np.all(half_width[:3] < 0.05)
        # Variables the function ignores: A and AB^(i) give the same output, the indices are exactly 0.
        np.testing.assert_array_equal(estimate[3:], 0.0)
    assert table["variable"].tolist() == RING


# -- on a trained surrogate -----------------------------------------------------------------------


def test_search_on_a_surrogate_trained_on_synthetic_data():
    from surrogate.building import SurrogateConfig, fit_surrogate, prepare_data
    from surrogate.ensemble_training import TrainConfig
    from surrogate.testing import SYNTHETIC_OUTPUTS, synthetic_dataset

    dataset = synthetic_dataset(300, seed=0)
    data = prepare_data(dataset, scalars=SYNTHETIC_OUTPUTS, curves=("friction_total",))
    # A small, briefly trained ensemble: this test is about the interface, not the accuracy.
    small = TrainConfig(width=16, max_epochs=40, patience=10, device="cpu")
    config = SurrogateConfig(scalar=small, curve=small)
    surrogate = fit_surrogate(data, config, curves=False).surrogate
    with pytest.raises(ValueError, match=r"output\(s\) contact_pressure_max, moft_min_lower are not allowed"):
        default_reference(surrogate, operating=DEFAULT_POINT)
    failure = FailureClassifier.fit(dataset.designs, surrogate.space)  # its rows 0 and 1 failed
    assert failure.failures == 2
    points = parse_operating(["engine.speed_rpm=1000; engine.speed_rpm=1600"], surrogate.space)
    # At least the default design's predicted MOFT at its worst point, on the mean (k_sigma = 0), so
    # that the default design itself is feasible.
    probe = Constraint("moft_min_upper", 1e-6, "min")
    default = predict_designs(surrogate, [[v.default for v in ring_variables(SPACE)]], operating=points,
                              constraints=[probe])  # fmt: skip
    constraints = [Constraint("moft_min_upper", float(default["moft_min_upper_min_mean"].iloc[0]), "min")]
    result = search(surrogate, operating=points, constraints=constraints, failure=failure, k_sigma=0.0,
                    n_trials=200, seed=0)  # fmt: skip
    assert 0 < result.n_feasible <= result.n_trials == 200
    # What the study stored for each front design is what the surrogate predicts for it now.
    again = predict_designs(surrogate, result.front[RING].to_numpy(), operating=points, constraints=constraints,
                            k_sigma=0.0, failure=failure)  # fmt: skip
    columns = [c for c in again.columns if c not in RING and c != "feasible"]
    # The network computes in float32 (epsilon 6e-8) and the batch size changes the summation order
    # of its matrix products: agreement to about 16 float32 rounding steps.
    np.testing.assert_allclose(result.front[columns].to_numpy(), again[columns].to_numpy(), rtol=1e-6, atol=0)
    assert again["feasible"].all()
    chosen = select_candidates(result.front, 4)
    assert len(chosen) == min(4, len(result.front))
