"""The compiled linear algebra of the cycle solver: banded LU with pivoting and the bordered solve.

The physics kernels are checked through the functions that call them (test_reynolds.py,
test_mixed.py, test_cycle.py: finite-difference Jacobians, analytic references, conservation);
here the solver's linear algebra is checked against dense LAPACK solves, and the kernels that
evaluate a residual alone against the full ones.
"""

import subprocess
import sys

import numpy as np
import pytest

from hifi_solver import _kernels as kernels


def _band_matrix(rng, size, lower, upper, weak_diagonal):
    matrix = np.zeros((size, size))
    for offset in range(-lower, upper + 1):
        index = np.arange(max(0, -offset), min(size, size - offset))
        matrix[index, index + offset] = rng.normal(size=index.size)
    if weak_diagonal:  # zero pivots unless rows are interchanged (as an LCP film in cavitation has)
        matrix[np.arange(0, size, 3), np.arange(0, size, 3)] = 0.0
    return matrix


def _window(matrix, lower, upper):
    size = matrix.shape[0]
    window = np.zeros((size, 2 * lower + upper + 1))
    for r in range(size):
        for c in range(max(0, r - lower), min(size, r + upper + 1)):
            window[r, c - r + lower] = matrix[r, c]
    return window


@pytest.mark.parametrize(("lower", "upper"), [(1, 1), (2, 3), (3, 2)])
@pytest.mark.parametrize("weak_diagonal", [False, True])
def test_band_lu_with_pivoting_solves_like_dense_lapack(lower, upper, weak_diagonal):
    rng = np.random.default_rng(lower * 10 + upper + weak_diagonal)
    size = 40
    matrix = _band_matrix(rng, size, lower, upper, weak_diagonal)
    rhs = rng.normal(size=(size, 3))
    window = _window(matrix, lower, upper)
    pivots, multipliers, ok = kernels.band_factor(window, lower, upper)
    assert ok
    solution = rhs.copy()
    kernels.band_solve(window, lower, upper, pivots, multipliers, solution)
    expected = np.linalg.solve(matrix, rhs)
    # Both are backward stable: the difference is round-off times the condition number.
    tolerance = 1e-13 * np.linalg.cond(matrix)
    np.testing.assert_allclose(solution, expected, rtol=0, atol=tolerance * np.abs(expected).max())


def test_bordered_solve_matches_the_dense_system():
    rng = np.random.default_rng(7)
    films, border, lower, upper = 60, 9, 2, 3
    band = _band_matrix(rng, films, lower, upper, weak_diagonal=True) + 4 * np.eye(films)
    columns, rows = rng.normal(size=(films, border)), rng.normal(size=(border, films))
    corner = rng.normal(size=(border, border)) + 5 * np.eye(border)
    dense = np.block([[band, columns], [rows, corner]])
    rhs = rng.normal(size=films + border)
    solution, ok = kernels.bordered_solve(_window(band, lower, upper), lower, upper, columns, rows, corner, rhs)
    assert ok
    expected = np.linalg.solve(dense, rhs)
    # The Schur complement is backward stable only as far as the band block is well conditioned
    # (here cond ~6, the whole system ~3e2): round-off times the condition number, with a
    # factor of ten for the two stages.
    tolerance = 1e-12 * np.linalg.cond(dense)
    np.testing.assert_allclose(solution, expected, rtol=0, atol=tolerance * np.abs(expected).max())


def test_factored_solves_of_many_sides_give_each_sides_own_bits():
    """The tangent's shadows solve all fields' changes in one pass over the factors
    (bordered_back_many, the Schur complement eliminated once for all sides): each side's
    solution must be the bits of its own solve, so a design's sensitivities do not depend on
    which other fields were asked for, and match the dense system to round-off."""
    rng = np.random.default_rng(11)
    films, border, lower, upper = 60, 9, 2, 3
    band = _band_matrix(rng, films, lower, upper, weak_diagonal=True) + 4 * np.eye(films)
    columns, rows = rng.normal(size=(films, border)), rng.normal(size=(border, films))
    corner = rng.normal(size=(border, border)) + 5 * np.eye(border)
    window = _window(band, lower, upper)
    pivots, multipliers, solved_columns, schur, ok = kernels.bordered_factor(window, lower, upper, columns, rows,
                                                                             corner)  # fmt: skip
    assert ok
    sides = rng.normal(size=(7, films + border))
    many, solved = kernels.bordered_back_many(window, lower, upper, pivots, multipliers, solved_columns, rows, schur,
                                              sides)  # fmt: skip
    assert solved.all()
    for side, solution in zip(sides, many, strict=True):
        alone, one_ok = kernels.bordered_back(window, lower, upper, pivots, multipliers, solved_columns, rows, schur,
                                              side)  # fmt: skip
        assert one_ok
        assert np.array_equal(solution, alone)
    dense = np.block([[band, columns], [rows, corner]])
    # as test_bordered_solve_matches_the_dense_system
    tolerance = 1e-12 * np.linalg.cond(dense)
    expected = np.linalg.solve(dense, sides.T).T
    np.testing.assert_allclose(many, expected, rtol=0, atol=tolerance * np.abs(expected).max())
    small = rng.normal(size=(border, border)) + 3 * np.eye(border)
    several = rng.normal(size=(border, 4))
    together, small_ok = kernels.dense_solve_columns(small, several)
    assert small_ok
    for j in range(several.shape[1]):
        assert np.array_equal(together[:, j], kernels.dense_solve(small, several[:, j])[0])
    # Gaussian elimination with partial pivoting and LAPACK's are both backward stable on a 9 x 9
    # system: round-off times the condition number, as for the band LU above.
    np.testing.assert_allclose(together, np.linalg.solve(small, several), rtol=0,
                               atol=1e-13 * np.linalg.cond(small) * np.abs(together).max())  # fmt: skip


def test_a_singular_band_is_reported_not_divided_by():
    matrix = np.diag(np.ones(5))
    matrix[2, 2] = 0.0
    _, _, ok = kernels.band_factor(_window(matrix, 1, 1), 1, 1)
    assert not ok


def test_the_command_line_and_case_checks_never_load_numba(tmp_path):
    """`tlocr --help` and `tlocr case validate` stay fast: nothing compiles before a solve needs it."""
    case_file = tmp_path / "case.toml"
    script = (
        "import sys\n"
        "from pipelines.cli import main\n"
        "from hifi_solver import default_case\n"
        f"default_case().to_toml({str(case_file)!r})\n"
        "for argv in (['--help'], ['case', 'validate', " + repr(str(case_file)) + "]):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print('numba' in sys.modules)\n"
    )
    completed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert completed.stdout.strip().splitlines()[-1] == "False"


def test_the_loop_reductions_and_interp_give_numpys_values_bit_for_bit():
    """The kernels that replace numba's min, max and np.interp (to compile faster) return the same bits."""
    rng = np.random.default_rng(3)
    values = rng.normal(size=41)
    assert kernels.smallest(values) == values.min()
    assert kernels.largest(values) == values.max()
    assert kernels.largest_magnitude(values) == np.abs(values).max()
    assert kernels.all_finite(values)
    for bad in (np.nan, np.inf):
        spoiled = values.copy()
        spoiled[17] = bad
        assert not kernels.all_finite(spoiled)
    spoiled[17] = np.nan
    assert all(np.isnan(f(spoiled)) for f in (kernels.smallest, kernels.largest, kernels.largest_magnitude))
    # A wrapped periodic table as coupled._engine_data builds it, with a repeated angle and a flat piece.
    xp = np.array([-20.0, 0.0, 90.0, 90.0, 180.0, 360.0, 540.0, 700.0, 720.0])
    fp = np.array([1e5, 2e5, 3e5, 3.5e5, 3.5e5, 60e5, 1e5, 1e5, 2e5])
    at = np.concatenate([xp, rng.uniform(-40.0, 760.0, 400), [np.nan, -np.inf, np.inf]])
    got = np.array([kernels.interp(x, xp, fp) for x in at])
    np.testing.assert_array_equal(got, np.interp(at, xp, fp))


@pytest.mark.parametrize("speed", [-0.7, 0.0, 1.3])
def test_the_residual_alone_gives_the_full_kernels_values_bit_for_bit(speed):
    # film_residual and land_friction_forces serve the evaluations without a Jacobian (Newton's
    # trials, the tangent's shadows): a run must not depend on which was called, so the same bits,
    # on pressures of both signs (cavitated nodes) and both senses of the speed (the upwind fill).
    rng = np.random.default_rng(7)
    nodes = 33
    spacing = rng.uniform(1e-6, 3e-6, nodes - 1)
    volumes, fill, d_fill = rng.uniform(0.5, 1.5, nodes), rng.uniform(0.1, 1.0, nodes), rng.normal(size=nodes)
    pressure = rng.normal(0.0, 1e5, nodes)
    a11, b, h_t = (rng.uniform(0.5, 2.0, nodes) * scale for scale in (1e-18, 1e-6, 1e-6))
    slopes = [rng.normal(size=nodes) for _ in range(3)]
    viscosity, history, h = rng.uniform(5e-3, 2e-2, nodes), rng.normal(size=nodes), rng.uniform(1e-7, 1e-6, nodes)
    full = kernels.film_balance(spacing, volumes, pressure, fill, d_fill, a11, slopes[0], b, slopes[1], h_t,
                                slopes[2], viscosity, speed, 3e4, history)  # fmt: skip
    alone = kernels.film_residual(spacing, volumes, pressure, fill, a11, b, h_t, viscosity, speed, 3e4, history)
    for got, expected in zip(alone, (full[0], full[5], full[6]), strict=True):
        assert np.array_equal(got.view(np.int64), expected.view(np.int64))  # bits: -0.0 is not 0.0
    s_p, s_c = rng.uniform(0.1, 1.0, nodes) * 1e-6, rng.uniform(0.5, 2.0, nodes) * 1e6
    forces = kernels.land_friction(volumes, pressure, h, speed, viscosity, fill, d_fill, s_p, slopes[0], s_c, slopes[1])
    alone = kernels.land_friction_forces(volumes, pressure, h, speed, viscosity, fill, s_p, s_c)
    assert np.array_equal(np.array(alone).view(np.int64), np.array(forces[:3]).view(np.int64))
