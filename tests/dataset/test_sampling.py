"""Latin hypercube blocks: seeding, the one-point-per-stratum property, discrepancy, extension."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import qmc

from dataset.design_space import default_design_space
from dataset.sampling import discrepancy, latin_hypercube, sample_blocks


def test_each_coordinate_has_one_point_per_stratum():
    points = latin_hypercube(11, 40, seed=7)
    assert points.shape == (40, 11)
    strata = np.floor(points * 40).astype(int)
    for column in strata.T:
        assert sorted(column) == list(range(40))  # the Latin hypercube property, exactly


def test_same_seed_same_points_other_seed_or_block_other_points():
    first = latin_hypercube(11, 20, seed=7)
    assert np.array_equal(first, latin_hypercube(11, 20, seed=7))  # bitwise: reproducible
    assert not np.array_equal(first, latin_hypercube(11, 20, seed=8))
    assert not np.array_equal(first, latin_hypercube(11, 20, seed=7, block=1))


def test_random_cd_lowers_the_discrepancy(report):
    """The optimisation does what it promises against a plain LHS of the same size, on average."""
    optimised = [discrepancy(latin_hypercube(11, 40, seed=s)) for s in range(5)]
    plain = [discrepancy(qmc.LatinHypercube(d=11, rng=np.random.default_rng([s, 0])).random(40)) for s in range(5)]
    report("centred L2 discrepancy, random-cd LHS (n=40, d=11, mean of 5 seeds)", float(np.mean(optimised)))
    report("centred L2 discrepancy, plain LHS (n=40, d=11, mean of 5 seeds)", float(np.mean(plain)))
    assert np.mean(optimised) < np.mean(plain)


def test_extension_adds_a_block_and_keeps_the_first():
    space = default_design_space()
    first = sample_blocks(space, 4, [30])
    extended = sample_blocks(space, 4, [30, 20])
    assert np.array_equal(extended.values[:30], first.values)  # extending never moves a design
    assert extended.block.tolist() == [0] * 30 + [1] * 20
    assert extended.index.tolist() == list(range(30)) + list(range(20))
    assert len({row.tobytes() for row in extended.values}) == 50  # no duplicate design
    assert extended.discrepancy > 0


def test_values_lie_inside_the_bounds():
    space = default_design_space()
    values = sample_blocks(space, 1, [25]).values
    for k, variable in enumerate(space.variables):
        assert np.all((variable.low <= values[:, k]) & (values[:, k] <= variable.high)), variable.path


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"dimension": 0, "n": 5, "seed": 1}, "dimension = 0"),
        ({"dimension": 2, "n": 0, "seed": 1}, "n = 0"),
        ({"dimension": 2, "n": 5, "seed": -1}, "seed = -1"),
        ({"dimension": 2, "n": 5, "seed": 1.5}, "seed = 1.5"),
        ({"dimension": 2, "n": 5, "seed": 1, "block": -2}, "block = -2"),
    ],
)
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        latin_hypercube(**kwargs)


def test_no_blocks_is_refused():
    with pytest.raises(ValueError, match="block_sizes"):
        sample_blocks(default_design_space(), 1, [])
