"""The compiled draws (platoon_gym.draws) give numpy's own numbers and leave each
generator's stream where numpy's methods would."""

from __future__ import annotations

import numpy as np
import pytest

from platoon_gym.draws import generator_handles, int64_seeds, integer_below, random_into, shuffle

BIT_GENERATORS = [np.random.PCG64, np.random.PCG64DXSM, np.random.MT19937, np.random.Philox, np.random.SFC64]


@pytest.mark.parametrize("bit_generator", BIT_GENERATORS)
def test_random_and_shuffle_equal_the_generator_methods(bit_generator):
    for seed in range(20):
        ours, theirs = np.random.Generator(bit_generator(seed)), np.random.Generator(bit_generator(seed))
        handle = generator_handles([ours])[0]
        for n in (1, 7, 12, 33):  # odd counts leave a buffered half of a 64-bit draw behind
            got = np.empty(n)
            random_into(handle, got)
            np.testing.assert_array_equal(got, theirs.random(n))
            x, y = np.arange(n), np.arange(n)
            shuffle(handle, x)
            theirs.shuffle(y)
            np.testing.assert_array_equal(x, y)
            seeds = np.empty(2, dtype=np.int64)
            int64_seeds(np.stack([handle, handle]), seeds)
            want = theirs.integers(np.iinfo(np.int64).min, np.iinfo(np.int64).max, size=2, dtype=np.int64,
                                   endpoint=True)  # fmt: skip
            np.testing.assert_array_equal(seeds, want)
        # the streams agree afterwards, through every kind of draw
        np.testing.assert_array_equal(ours.integers(0, 1000, 5), theirs.integers(0, 1000, 5))
        np.testing.assert_array_equal(ours.normal(size=3), theirs.normal(size=3))
        assert ours.permutation(40).tolist() == theirs.permutation(40).tolist()


@pytest.mark.parametrize("bit_generator", BIT_GENERATORS)
def test_integer_below_equals_integers(bit_generator):
    """The random ego's draw, integers(1, n_trucks): ranges of one (no draw), small ranges,
    and ranges just below 2^31 and 2^32, where numpy's redraws are frequent."""
    spans = [(1, 2), (1, 3), (1, 4), (1, 10), (1, 1000), (-5, 7), (0, 2**31 + 1), (0, 3 * 2**30 + 7), (3, 2**32 + 2)]
    for seed in range(20):
        ours, theirs = np.random.Generator(bit_generator(seed)), np.random.Generator(bit_generator(seed))
        handle = generator_handles([ours])[0]
        for low, high in spans:
            got = [integer_below(handle, low, high) for _ in range(7)]
            assert got == [int(theirs.integers(low, high)) for _ in range(7)], (low, high)
        # the streams agree afterwards, a buffered half of a 64-bit draw included
        np.testing.assert_array_equal(ours.integers(0, 1000, 5), theirs.integers(0, 1000, 5))
        np.testing.assert_array_equal(ours.random(3), theirs.random(3))
