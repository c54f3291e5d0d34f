"""Draws from numpy Generators inside compiled code: the same numbers, the same
stream, without a Python call per episode.

A batch resets many sub-envs at once, each with its own ``np.random.Generator``
(its env's ``np_random``). Calling ``rng.random`` and ``rng.shuffle`` once per
sub-env costs microseconds of Python each, more than the rest of its reset.
numpy publishes each bit generator's C interface (``bit_generator.ctypes``: the
address of its state and of its ``next_double`` / ``next_uint32`` functions,
the ``bitgen_t`` of numpy's "extending" API). :func:`generator_handles` reads
those addresses, and the compiled functions here call them directly:

* :func:`random_into` is ``Generator.random(out=...)``: ``next_double`` per number;
* :func:`shuffle` is ``Generator.shuffle`` of a 1-D array: Fisher-Yates from the
  last element down, each index drawn by numpy's ``random_interval`` (a mask of
  the next power of two, ``next_uint32`` below 2^32, rejection above ``i``);
* :func:`integer_below` is ``Generator.integers(low, high)`` of one int64 (the random
  ego): numpy's Lemire method, the high half of ``next_uint32`` times the range,
  redrawn while the low half falls below 2^32 mod the range;
* :func:`int64_seeds` is ``Generator.integers`` over the whole int64 range (the
  seed of a row's stream, platoon_gym.comm): numpy draws a range of 2^64 numbers
  as its low end plus one ``next_uint64``, modulo 2^64.

All four advance the generator exactly as numpy's methods do (tests/test_draws.py
checks numbers and the stream after them for every bit generator numpy ships).
They bypass the Generator's lock: use them where nothing else draws from the
same generator at the same time (a batch's reset).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from platoon_gym._jit import jit

#: Columns of :func:`generator_handles`: the state's address, then three functions of it.
HANDLE_COLUMNS = ("state", "next_double", "next_uint32", "next_uint64")
STATE, NEXT_DOUBLE, NEXT_UINT32, NEXT_UINT64 = range(len(HANDLE_COLUMNS))


def generator_handles(rngs: Sequence[np.random.Generator]) -> np.ndarray:
    """(len(rngs), len(HANDLE_COLUMNS)) int64: per generator the addresses of its state,
    ``next_double``, ``next_uint32`` and ``next_uint64``. Valid while the generators live:
    keep them referenced."""
    out = np.empty((len(rngs), len(HANDLE_COLUMNS)), dtype=np.int64)
    for k, rng in enumerate(rngs):
        bitgen = _bitgen_fields(rng.bit_generator.capsule)
        out[k] = (bitgen[_BITGEN_STATE], bitgen[_BITGEN_NEXT_DOUBLE], bitgen[_BITGEN_NEXT_UINT32],
                  bitgen[_BITGEN_NEXT_UINT64])  # fmt: skip
    return out


#: numpy's bitgen_t (numpy/random/bitgen.h): the state, then next_uint64, next_uint32, next_double
#: and next_raw, all pointers; a BitGenerator's ``capsule`` holds one
_BITGEN_STATE, _BITGEN_NEXT_UINT64, _BITGEN_NEXT_UINT32, _BITGEN_NEXT_DOUBLE = 0, 1, 2, 3
#: -2^63 as the uint64 numpy adds to a draw of the whole int64 range
_INT64_LOW = np.uint64(1 << 63)


def _bitgen_fields(capsule) -> tuple[int, ...]:
    """The five pointers of the bitgen_t in a BitGenerator's capsule. (Its ``ctypes``
    attribute gives them too, but keeps a ctypes object of ~1.4 kB alive per generator:
    23 MB for a vector env of 16384 platoons.)"""
    import ctypes

    get = ctypes.pythonapi.PyCapsule_GetPointer
    get.restype, get.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    return tuple(ctypes.c_void_p.from_address(get(capsule, b"BitGenerator") + 8 * k).value or 0 for k in range(5))


def _caller(return_type, llvm_type):
    @intrinsic
    def call(typingctx, function, state):
        """function(state) for a C function ``return_type f(void *)`` at address ``function``."""
        def codegen(context, builder, signature, args):
            fnty = ir.FunctionType(llvm_type, [cgutils.voidptr_t])
            pointer = builder.inttoptr(args[0], fnty.as_pointer())
            return builder.call(pointer, [builder.inttoptr(args[1], cgutils.voidptr_t)])

        return return_type(types.int64, types.int64), codegen

    return call


_next_double = _caller(types.float64, ir.DoubleType())
_next_uint32 = _caller(types.uint32, ir.IntType(32))
_next_uint64 = _caller(types.uint64, ir.IntType(64))


@jit
def random_into(handle, out):
    """``Generator.random(out=out)`` of the generator behind ``handle`` (a row of
    :func:`generator_handles`), for a 1-D float64 ``out``."""
    for k in range(out.size):
        out[k] = _next_double(handle[NEXT_DOUBLE], handle[STATE])


@jit
def _random_interval(handle, high):
    """numpy's ``random_interval``: uniform in 0..high (high < 2^32)."""
    if high == 0:
        return 0
    mask = high
    mask |= mask >> 1
    mask |= mask >> 2
    mask |= mask >> 4
    mask |= mask >> 8
    mask |= mask >> 16
    while True:
        value = np.int64(_next_uint32(handle[NEXT_UINT32], handle[STATE])) & mask
        if value <= high:
            return value


@jit
def shuffle(handle, x):
    """``Generator.shuffle(x)`` of a 1-D array with fewer than 2^32 elements."""
    for i in range(x.size - 1, 0, -1):
        j = _random_interval(handle, i)
        x[i], x[j] = x[j], x[i]


_LOW_32_BITS = np.uint64(0xFFFFFFFF)


@jit
def integer_below(handle, low, high):
    """``Generator.integers(low, high)`` (one int64, ``high`` excluded) of the generator behind
    ``handle``, for 0 < high - low < 2^32: no draw where high - low = 1."""
    if high - low == 1:
        return low
    span = np.uint64(high - low)  # numpy's rng_excl
    product = np.uint64(_next_uint32(handle[NEXT_UINT32], handle[STATE])) * span
    if product & _LOW_32_BITS < span:  # span is an upper bound of the threshold: most draws stop here
        threshold = (_LOW_32_BITS - (span - np.uint64(1))) % span  # 2^32 mod span
        while product & _LOW_32_BITS < threshold:
            product = np.uint64(_next_uint32(handle[NEXT_UINT32], handle[STATE])) * span
    return low + np.int64(product >> np.uint64(32))


@jit
def int64_seeds(handles, out):
    """out[k] = ``integers(int64 min, int64 max, dtype=np.int64, endpoint=True)`` of the
    generator behind ``handles[k]``: the low end plus one ``next_uint64``, modulo 2^64."""
    for k in range(out.size):
        out[k] = np.int64(_next_uint64(handles[k, NEXT_UINT64], handles[k, STATE]) + _INT64_LOW)
