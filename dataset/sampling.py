"""Latin hypercube samples of a design space, in seeded blocks (docs/model.md 5).

A dataset's designs come in blocks: block 0 holds the first ``n`` points, and every extension
adds a new block of its own size. Block ``b`` of seed ``s`` is a ``scipy.stats.qmc``
Latin hypercube (optimisation "random-cd": a random LHS improved by coordinate swaps that lower
its centred L2 discrepancy) drawn from ``numpy.random.default_rng([s, b])``, so each block is
reproducible on its own and no block depends on how many points the others hold. The union of
blocks is not a Latin hypercube itself; its discrepancy is reported so that an extension's
effect on uniformity is visible.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dataset.design_space import DesignSpace

__all__ = ["SAMPLER", "Sample", "discrepancy", "latin_hypercube", "sample_blocks"]

SAMPLER = "scipy.stats.qmc.LatinHypercube(optimization='random-cd'), block b seeded by numpy default_rng([seed, b])"


def latin_hypercube(dimension: int, n: int, seed: int, block: int = 0) -> NDArray:
    """``n`` points (n, dimension) of the unit cube [0, 1)^dimension: block ``block`` of ``seed``."""
    from scipy.stats import qmc

    for name, value, least in (("dimension", dimension, 1), ("n", n, 1), ("seed", seed, 0), ("block", block, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise ValueError(f"{name} = {value!r} is not allowed: expected an integer >= {least}")
    generator = np.random.default_rng([int(seed), int(block)])
    return qmc.LatinHypercube(d=dimension, optimization="random-cd", rng=generator).random(n)


def discrepancy(unit_points: NDArray) -> float:
    """Centred L2 discrepancy [-] of points (n, d) in the unit cube (lower is more uniform)."""
    from scipy.stats import qmc

    return float(qmc.discrepancy(np.atleast_2d(unit_points), method="CD"))


@dataclass(frozen=True)
class Sample:
    """Designs of a space drawn in blocks.

    ``unit_points`` (n, d) in the unit cube, ``values`` (n, d) in the variables' units,
    ``block`` (n,) the block of each row, ``index`` (n,) its position within the block.
    """

    space: DesignSpace
    seed: int
    block_sizes: tuple[int, ...]
    unit_points: NDArray
    values: NDArray
    block: NDArray
    index: NDArray

    @property
    def discrepancy(self) -> float:
        """Centred L2 discrepancy of the union of all blocks."""
        return discrepancy(self.unit_points)


def sample_blocks(space: DesignSpace, seed: int, block_sizes: Sequence[int]) -> Sample:
    """The designs of blocks 0, 1, ... with ``block_sizes[b]`` points each.

    A point of a later block that repeats an earlier point exactly (a measure-zero event for a
    random LHS, but an extension must never duplicate a design) is dropped from that block.
    """
    sizes = tuple(int(n) for n in block_sizes)
    if not sizes:
        raise ValueError("block_sizes = () is not allowed: expected at least one block")
    units, blocks, indices = [], [], []
    seen: set[bytes] = set()
    for block, n in enumerate(sizes):
        points = latin_hypercube(space.dimension, n, seed, block)
        for position, point in enumerate(points):
            key = point.tobytes()
            if key in seen:
                continue
            seen.add(key)
            units.append(point)
            blocks.append(block)
            indices.append(position)
    unit_points = np.array(units)
    return Sample(
        space=space,
        seed=int(seed),
        block_sizes=sizes,
        unit_points=unit_points,
        values=space.values(unit_points),
        block=np.array(blocks, dtype=np.int64),
        index=np.array(indices, dtype=np.int64),
    )
