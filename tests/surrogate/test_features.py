"""Scalings, transforms, curve compression, the row filter and the id splits of surrogate.features."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from dataset.design_space import DesignSpace, DesignVariable
from surrogate.features import (
    SPLITS,
    CurveCompression,
    InputScaler,
    OutputTransform,
    fill_gaps,
    latin_hypercube_rows,
    split_masks,
    split_of,
    usable_rows,
)
from surrogate.testing import SYNTHETIC_OUTPUTS, synthetic_dataset

# Round trips are exact up to a few ulps of float64 (log/exp and affine maps each lose ~1 ulp).
ROUND_TRIP_RTOL = 1e-12


def test_input_scaling_maps_bounds_to_plus_minus_one_and_round_trips():
    space = DesignSpace(
        (
            DesignVariable("ring.expander_load", 400.0, 1400.0, 750.0),
            DesignVariable("oil.viscosity_scale", 0.6, 1.5, 1.0, log_scale=True),
        )
    )
    scaler = InputScaler(space)
    corners = np.array([[400.0, 0.6], [1400.0, 1.5]])
    np.testing.assert_allclose(scaler.transform(corners), [[-1.0, -1.0], [1.0, 1.0]], atol=1e-15)
    # the geometric mean of a log-scale variable's bounds sits at 0
    np.testing.assert_allclose(scaler.transform([[900.0, np.sqrt(0.9)]]), [[0.0, 0.0]], atol=1e-15)
    rng = np.random.default_rng(1)
    values = space.values(rng.uniform(size=(50, 2)))
    np.testing.assert_allclose(scaler.inverse(scaler.transform(values)), values, rtol=ROUND_TRIP_RTOL)
    with pytest.raises(ValueError, match="columns"):
        scaler.transform(np.zeros((3, 5)))


def test_output_transform_logs_skewed_positive_outputs_and_round_trips():
    rng = np.random.default_rng(2)
    skewed = np.exp(rng.normal(size=400))  # log-normal: skewness ~ 6
    symmetric = rng.normal(size=400)  # has negatives: never logged
    positive_symmetric = 10.0 + rng.uniform(size=400)  # skewness ~ 0
    values = np.column_stack([skewed, symmetric, positive_symmetric])
    transform = OutputTransform.fit(values, ("a", "b", "c"))
    assert transform.log == (True, False, False)
    z = transform.transform(values)
    # standardised on the fitted rows: mean 0 and std 1 up to rounding
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(z.std(axis=0), 1.0, rtol=1e-12)
    np.testing.assert_allclose(transform.inverse(z), values, rtol=ROUND_TRIP_RTOL)


def test_inverse_std_is_the_first_order_error_propagation():
    transform = OutputTransform(("a", "b"), (True, False), (0.0, 5.0), (2.0, 3.0))
    z_mean = np.array([[0.1, -0.2]])
    z_std = np.array([[1e-4, 1e-4]])
    y = transform.inverse(z_mean)
    # finite difference of the inverse transform; step small enough that curvature (~1e-8) is negligible
    slope = (transform.inverse(z_mean + 1e-6) - transform.inverse(z_mean - 1e-6)) / 2e-6
    np.testing.assert_allclose(transform.inverse_std(z_mean, z_std), slope * z_std, rtol=1e-6)
    np.testing.assert_allclose(transform.inverse_std(z_mean, z_std)[0, 0], 2.0 * y[0, 0] * 1e-4, rtol=1e-12)


def test_output_transform_rejects_non_finite_and_constant_outputs():
    with pytest.raises(ValueError, match="not all finite"):
        OutputTransform.fit(np.array([[1.0], [np.nan]]), ("a",))
    with pytest.raises(ValueError, match="constant"):
        OutputTransform.fit(np.ones((4, 1)), ("a",))


def test_fill_gaps_is_exact_on_a_linear_stretch_and_periodic_across_the_cycle():
    curve = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 3.0, 2.0, 1.0, 0.0])  # one cycle, last point = first
    gapped = curve.copy()
    gapped[1:3] = np.nan  # inside the rising stretch 0..4
    np.testing.assert_allclose(fill_gaps(gapped)[0], curve, rtol=1e-15)
    # a gap at 0 deg (and its copy at 720 deg) is filled from both ends of the cycle
    periodic = np.array([np.nan, 2.0, 3.0, 3.0, 2.0, 1.0, np.nan])
    np.testing.assert_allclose(fill_gaps(periodic)[0, [0, 6]], [1.5, 1.5], rtol=1e-15)
    one_end = np.array([1.0, 2.0, 3.0, 2.0, np.nan])  # the 720 deg copy alone is missing: it is the 0 deg value
    np.testing.assert_allclose(fill_gaps(one_end)[0, -1], 1.0, rtol=1e-15)
    with pytest.raises(ValueError, match="finite points"):
        fill_gaps(np.full((1, 5), np.nan))


def test_pca_reports_its_own_reconstruction_error_and_retained_variance(report):
    data = synthetic_dataset(300, seed=3)
    for name in ("friction_total", "oil_left"):
        curves = data.curves[name]
        compression = CurveCompression.fit(curves, variance=0.999)
        filled = fill_gaps(curves)
        error = compression.decode(compression.encode(curves)) - filled
        np.testing.assert_allclose(np.sqrt(np.mean(error**2)), compression.reconstruction_rmse, rtol=1e-10)
        centred = filled - filled.mean(axis=0)
        kept = 1.0 - np.sum(error**2) / np.sum(centred**2)
        np.testing.assert_allclose(kept, compression.retained_variance, rtol=1e-10)
        assert compression.retained_variance >= 0.999
        report(f"pca {name} components", float(compression.n_components))
        report(f"pca {name} reconstruction rmse", compression.reconstruction_rmse)
    # the synthetic friction curve is a sum of two harmonics with random amplitudes: rank 2 exactly
    assert CurveCompression.fit(data.curves["friction_total"], variance=1.0).n_components <= 3


def test_row_filter_leaves_out_failed_unconverged_and_non_finite_rows():
    designs = synthetic_dataset(20, seed=4).designs.copy()
    good = designs.index[(designs["status"] == "ok") & (designs["converged"] == 1)]
    designs.loc[good[0], SYNTHETIC_OUTPUTS[0]] = np.nan
    keep, summary = usable_rows(designs, SYNTHETIC_OUTPUTS)
    assert summary.kept == 17
    assert summary.left_out == 3
    assert dict(summary.reasons) == {"status not ok": 1, "not converged": 1, "non-finite output": 1}
    assert keep.sum() == 17
    with pytest.raises(ValueError, match="converged"):
        usable_rows(designs.drop(columns="converged"))


def test_latin_hypercube_rows_follow_the_source_column_and_default_to_all():
    designs = synthetic_dataset(6, seed=4).designs.copy()
    assert latin_hypercube_rows(designs.drop(columns="source")).all()
    designs.loc[[1, 4], "source"] = "optimisation"
    np.testing.assert_array_equal(latin_hypercube_rows(designs), [True, False, True, True, False, True])


def test_splits_are_fixed_by_the_id_and_stable_as_rows_are_added(report):
    ids = [hashlib.sha256(str(k).encode()).hexdigest()[:32] for k in range(4000)]
    first = split_masks(ids[:1000])
    grown = split_masks(ids)
    for name in SPLITS:
        np.testing.assert_array_equal(first[name], grown[name][:1000])
    fractions = {name: float(mask.mean()) for name, mask in grown.items()}
    expected = {name: len(residues) / 20 for name, residues in SPLITS.items()}
    for name in SPLITS:
        # binomial standard error at n = 4000 is <= 0.8 %; 3 % is ~4 standard errors
        assert abs(fractions[name] - expected[name]) < 0.03, (name, fractions)
        report(f"split fraction {name}", fractions[name])
    residues = {"00000000": "test", "00000004": "calibration", "00000006": "validation", "00000013": "train"}
    for prefix, name in residues.items():  # 0x13 = 19, the last residue
        assert split_of(prefix + "0" * 24) == name
    assert split_of("00000014") == "test"  # 0x14 = 20 wraps to 0
    with pytest.raises(ValueError, match="hexadecimal"):
        split_of("zz")
