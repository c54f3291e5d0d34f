"""The compiled step's fixed arrays, handed over as one table of addresses.

numba's dispatcher types and unboxes every array argument of a call from Python
(about 90 ns each here). Sixteen of the step's arguments are blocks that change
only when the batch's layout does (:data:`BLOCKS`, with three scratch arrays), and passing them one by one
cost about 1.5 us a call: more than a one-platoon step's arithmetic, a tenth of
the single env's step. :func:`block_table` reads their addresses and shapes
once per layout into two int64 arrays, and the compiled :func:`unpack` rebuilds
the arrays from them (``numba.carray``), which costs nothing at run time.

What the table skips is numba's check of each array's type, so
:func:`block_table` makes it: every block must be a writable, C-contiguous
ndarray of the dtype and dimension :data:`BLOCKS` declares, or it raises,
naming the block. The check and the reading of the addresses are one compiled
call (``_fill_table``, compiled for the declared types only). The table holds no
reference: its caller keeps the arrays alive for as long as it uses the table
(platoon_gym.task keeps both in one tuple), as draws.py's generator handles are
kept with their generators.
"""

from __future__ import annotations

from typing import Sequence

import numba
import numpy as np
from numba import carray, types  # noqa: F401 (carray: the generated unpack calls it)
from numba.extending import intrinsic

from platoon_gym._jit import CACHE, inline

#: (name, dtype, ndim) of each block, in the order of the step's arguments (platoon_gym.kernel.step).
BLOCKS: tuple[tuple[str, str, int], ...] = (
    ("memory", "float64", 3), ("messages", "float64", 4), ("trucks", "float64", 3), ("platoon", "float64", 2),
    ("counters", "int64", 2), ("leader", "float64", 4), ("w_table", "float64", 3), ("w_count", "int64", 2),
    ("switch_times", "float64", 2), ("controlled", "int16", 2), ("weights", "float64", 2), ("n_steps", "int64", 1),
    ("scores", "float64", 2), ("flags", "bool_", 2), ("agent_terms", "float64", 3), ("follower_obs", "float64", 3),
    # the one-thread step's scratch (kernel.scratch_shapes): arrays allocated per call took 0.3 us of it
    ("commands", "float64", 2), ("noise", "float64", 2), ("energies", "float64", 1),
)
BLOCK_NAMES = tuple(name for name, _, _ in BLOCKS)
_MAX_NDIM = max(ndim for _, _, ndim in BLOCKS)


def block_table(arrays: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(addresses (len(BLOCKS),), shapes (len(BLOCKS), 4)), both int64, of the blocks
    ``arrays`` in BLOCKS' order; raises TypeError, naming the block, where one is not
    what BLOCKS declares. Valid while the arrays live and are not resized."""
    if len(arrays) != len(BLOCKS):
        raise TypeError(f"block_table needs the {len(BLOCKS)} blocks {BLOCK_NAMES}, got {len(arrays)} arrays")
    addresses = np.empty(len(BLOCKS), dtype=np.int64)
    shapes = np.zeros((len(BLOCKS), _MAX_NDIM), dtype=np.int64)
    try:  # numba's dispatcher checks each block against its declared type (see _fill_table)
        _fill_table(addresses, shapes, *arrays)
    except TypeError:
        _refuse_the_first_undeclared(arrays)
        raise
    return addresses, shapes


def _refuse_the_first_undeclared(arrays: Sequence[np.ndarray]) -> None:
    """Raise TypeError naming the first of ``arrays`` that is not what BLOCKS declares."""
    for (name, dtype, ndim), array in zip(BLOCKS, arrays):
        if not (isinstance(array, np.ndarray) and array.dtype == np.dtype(dtype) and array.ndim == ndim
                and array.flags.c_contiguous and array.flags.writeable):  # fmt: skip
            got = (f"{array.dtype} {array.shape}, C-contiguous {array.flags.c_contiguous}, writable "
                   f"{array.flags.writeable}" if isinstance(array, np.ndarray) else type(array).__name__)  # fmt: skip
            raise TypeError(f"block {name!r} must be a writable C-contiguous {ndim}-D {dtype} ndarray, got {got}")


def _fill_table_source() -> str:
    """``_fill_table``: each block's address and shape into the table, one line each."""
    blocks = ", ".join(f"b{k}" for k in range(len(BLOCKS)))
    lines = [f"def _fill_table(addresses, shapes, {blocks}):"]
    for k, (_, _, ndim) in enumerate(BLOCKS):
        lines.append(f"    addresses[{k}] = b{k}.ctypes.data")
        lines += [f"    shapes[{k}, {d}] = b{k}.shape[{d}]" for d in range(ndim)]
    return "\n".join(lines) + "\n"


@intrinsic
def _pointer(typingctx, address, dtype):
    """A ``dtype *`` at the int64 ``address`` (``dtype``: a numpy scalar type, as np.float64)."""
    pointer_type = types.CPointer(dtype.instance_type)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(pointer_type))

    return pointer_type(types.int64, dtype), codegen


def _unpack_source() -> str:
    """``unpack``: a tuple of one ``carray`` per block, its dtype and dimension written in."""
    lines = ["def unpack(addresses, shapes):",
             '    """The blocks of a :func:`block_table`, as arrays (in BLOCKS\' order)."""',
             "    return ("]  # fmt: skip
    for k, (_, dtype, ndim) in enumerate(BLOCKS):
        shape = "".join(f"shapes[{k}, {d}], " for d in range(ndim))
        lines.append(f"        carray(_pointer(addresses[{k}], np.{dtype}), ({shape})),")
    return "\n".join(lines + ["    )"]) + "\n"


# compiled under this file's name, so that numba caches it (and platoon_gym._jit stamps it) with the rest
exec(compile(_unpack_source(), __file__, "exec"))
unpack = inline(unpack)  # noqa: F821
exec(compile(_fill_table_source(), __file__, "exec"))
# compiled for the declared types only: the dispatcher then refuses any other block with a TypeError
# (read-only, not C-contiguous, another dtype or dimension), at 90 ns a block, where reading
# ``ndarray.ctypes.data`` and the flags in Python took 3 us a block, 60 us a table
_fill_table = numba.njit([(types.int64[::1], types.int64[:, ::1],
                           *(types.Array(getattr(types, dtype), ndim, "C") for _, dtype, ndim in BLOCKS))],
                         cache=CACHE)(_fill_table)  # noqa: F821
