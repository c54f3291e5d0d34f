"""platoon_gym.block_table: the step's blocks by address, rebuilt as the same arrays."""

from __future__ import annotations

import inspect
import re

import numba
import numpy as np
import pytest

from platoon_gym import block_table, kernel
from platoon_gym.block_table import BLOCK_NAMES, BLOCKS
from platoon_gym.config import make_task_config
from platoon_gym.task import PlatoonTask


def _blocks(seed: int = 0) -> list[np.ndarray]:
    """One array per block, of distinct shapes and random contents."""
    rng = np.random.default_rng(seed)
    arrays = []
    for k, (_, dtype, ndim) in enumerate(BLOCKS):
        shape = tuple(2 + (k + d) % 3 for d in range(ndim))
        arrays.append((rng.uniform(-100, 100, shape) if dtype != "bool_" else rng.uniform(size=shape) < 0.5)
                      .astype(dtype))
    return arrays


def test_unpack_gives_the_same_arrays_with_write_access():
    arrays = _blocks()
    addresses, shapes = block_table.block_table(arrays)
    kept = [a.copy() for a in arrays]

    @numba.njit
    def last_elements_then_write(addresses, shapes):
        """Each unpacked block's last element; then writes one element of four blocks."""
        (memory, messages, trucks, platoon, counters, leader, w_table, w_count, switch_times, controlled, weights,
         n_steps, scores, flags, agent_terms, follower_obs, commands, noise, energies) = block_table.unpack(
            addresses, shapes)
        lasts = np.array([memory.ravel()[-1], messages.ravel()[-1], trucks.ravel()[-1], platoon.ravel()[-1],
                          counters.ravel()[-1], leader.ravel()[-1], w_table.ravel()[-1], w_count.ravel()[-1],
                          switch_times.ravel()[-1], controlled.ravel()[-1], weights.ravel()[-1], n_steps.ravel()[-1],
                          scores.ravel()[-1], flags.ravel()[-1], agent_terms.ravel()[-1], follower_obs.ravel()[-1],
                          commands.ravel()[-1], noise.ravel()[-1], energies.ravel()[-1]])
        memory[0, 0, 0], flags[0, 0], controlled[0, 0], counters[0, 0] = 7.5, True, -3, 1 << 40
        return lasts

    lasts = last_elements_then_write(addresses, shapes)
    np.testing.assert_array_equal(lasts, [float(a.ravel()[-1]) for a in kept])
    assert arrays[0][0, 0, 0] == 7.5 and arrays[BLOCK_NAMES.index("flags")][0, 0]
    assert arrays[BLOCK_NAMES.index("controlled")][0, 0] == -3
    assert arrays[BLOCK_NAMES.index("counters")][0, 0] == 1 << 40
    for name, array, before in zip(BLOCK_NAMES, arrays, kept):  # nothing else written
        if name not in ("memory", "flags", "controlled", "counters"):
            np.testing.assert_array_equal(array, before, err_msg=name)
    np.testing.assert_array_equal(shapes[:, 0], [a.shape[0] for a in arrays])
    assert all(tuple(shapes[k, :a.ndim]) == a.shape and not shapes[k, a.ndim:].any() for k, a in enumerate(arrays))


@pytest.mark.parametrize("change, what", [
    (lambda a: a.astype(np.float32), "float32"),
    (lambda a: a[None], "C-contiguous"),
    (lambda a: np.asfortranarray(np.stack([a, a], axis=-1))[..., 0], "C-contiguous False"),
    (lambda a: a.view(), "writable False"),
    (lambda a: a.tolist(), "list"),
])  # fmt: skip
def test_a_block_that_is_not_as_declared_is_refused_by_name(change, what):
    arrays = _blocks()
    k = BLOCK_NAMES.index("trucks")
    arrays[k] = change(arrays[k])
    if what == "writable False":
        arrays[k].flags.writeable = False
    with pytest.raises(TypeError, match=rf"block 'trucks' must be a writable C-contiguous 3-D float64 ndarray.*{what}"):
        block_table.block_table(arrays)
    with pytest.raises(TypeError, match=f"needs the {len(BLOCKS)} blocks"):
        block_table.block_table(arrays[:-1])


def test_the_kernel_and_the_task_take_the_blocks_in_the_declared_order():
    for entry in (kernel.step, kernel.step_parallel):
        source = inspect.getsource(entry.py_func)
        names = re.search(r"\(([^()]*)\) = block_table\.unpack", source).group(1)
        assert tuple(name.strip() for name in names.split(",")) == BLOCK_NAMES
    task = PlatoonTask(make_task_config(n_trucks=4), n_platoons=3)
    task.reset_rows(np.arange(3), [np.random.default_rng(k) for k in range(3)], None)
    _, _, blocks = task._kernel_arguments()
    scratch = dict(zip(("commands", "noise", "energies"), task._scratch))  # (kernel.scratch_shapes' order)
    for name, array in zip(BLOCK_NAMES, blocks):
        assert array is getattr(task.batch, name, None) or array is scratch.get(name) or array is getattr(task, name), name
