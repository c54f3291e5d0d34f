"""Large output arrays that are recycled once their caller has let go of them.

A vector env of thousands of platoons hands out megabytes every step (the
observation, the state its infos show). Allocating them anew each step costs
page faults and fragments the heap; writing into the arrays of the previous
step would overwrite what a caller may still hold. :class:`BufferPool` hands
out each buffer through a new array ``flat`` whose ``base`` is not an ndarray
(a memoryview of the pool's buffer), and keeps only a weak reference to it.
numpy makes every array derived from ``flat`` (the reshaped array handed out,
its slices, ``np.asarray`` of them) refer to ``flat`` itself: its
base-collapsing rule stops at a base of another type. So the weak reference
dies exactly when no array that can see the buffer is left, and only then does
the pool hand the buffer out again.
(tests/test_kernel.py checks that rule on the installed numpy.)

A block that changes a few rows at a time (the parameters, which change only
where a platoon resets) is renewed by :class:`RowTrackedCopies`: a recycled
buffer already holds an older version of the block, so only the rows changed
since then are copied into it.
"""

from __future__ import annotations

import math
import weakref
from typing import Any

import numpy as np

from platoon_gym._jit import jit

#: Smaller arrays are allocated fresh: cheaper than the bookkeeping.
MIN_POOLED_BYTES = 1 << 16


class BufferPool:
    """Recycled arrays (see the module docstring); at most ``keep`` idle buffers per size."""

    def __init__(self, keep: int = 4) -> None:
        self._keep = keep
        self._buffers: list[tuple[np.ndarray, weakref.ref | None]] = []

    def empty(self, shape: tuple[int, ...], dtype: Any = np.float64) -> np.ndarray:
        """A new array nobody else refers to (contents undefined)."""
        size = math.prod(shape) * (4 if dtype is np.float32 else np.dtype(dtype).itemsize)
        if size < MIN_POOLED_BYTES:
            return np.empty(shape, dtype)
        dtype = np.dtype(dtype)
        for k, (raw, handed) in enumerate(self._buffers):
            if raw.size == size and (handed is None or handed() is None):
                return self._hand_out(k, raw, shape, dtype)
        raw = np.empty(size, np.uint8)
        self._buffers.append((raw, None))
        if len(self._buffers) > self._keep:  # forget the oldest: it lives on while its holder keeps it
            self._buffers.pop(0)
        return self._hand_out(len(self._buffers) - 1, raw, shape, dtype)

    def empty_like(self, array: np.ndarray) -> np.ndarray:
        """:meth:`empty` of ``array``'s shape and dtype; a small one directly (the single
        env's observation: the pool's bookkeeping cost a microsecond of its 12 us step)."""
        if array.nbytes < MIN_POOLED_BYTES:
            return np.empty_like(array)
        return self.empty(array.shape, array.dtype)

    def _hand_out(self, k: int, raw: np.ndarray, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
        flat = np.frombuffer(memoryview(raw), dtype=dtype)  # every array derived from it refers to it
        self._buffers[k] = (raw, weakref.ref(flat))
        return flat.reshape(shape)

    def copy(self, source: np.ndarray) -> np.ndarray:
        if source.nbytes < MIN_POOLED_BYTES:
            return source.copy()
        out = self.empty(source.shape, source.dtype)
        np.copyto(out, source)
        return out

    def __getstate__(self) -> dict:
        return {"_keep": self._keep, "_buffers": []}  # a copy of the owner holds arrays of its own


class RowTrackedCopies:
    """Writable copies of a block (fields, rows, ...) whose versions differ in a few rows
    (axis 1): each copy is a recycled buffer brought up to date by copying the rows
    changed since the version it holds, or a full copy when there is no such buffer or
    most rows changed. The owner numbers the versions (generations) and reports every
    row it writes with :meth:`written`. A buffer is recycled only once no array that
    sees it is left (as :class:`BufferPool`'s)."""

    def __init__(self, keep: int = 3) -> None:
        self._keep = keep
        self._buffers: list[tuple[np.ndarray, weakref.ref, int]] = []  # (raw, handed out as, generation it holds)
        self._log: list[tuple[int, np.ndarray]] = []  # (generation, rows written while it was current)

    def written(self, generation: int, rows: np.ndarray) -> None:
        """Rows of the block of ``generation`` were written (while it was the owner's current one)."""
        if self._buffers:  # else no recycled buffer can need them: a first copy copies everything
            self._log.append((generation, np.asarray(rows, dtype=np.int64)))

    def copy(self, source: np.ndarray, generation: int) -> np.ndarray:
        """A writable array equal to ``source``, the block of ``generation``; it becomes the
        block of ``generation + 1``."""
        size = source.nbytes
        free = [k for k, (raw, handed, _) in enumerate(self._buffers) if raw.size == size and handed() is None]
        k = max(free, key=lambda k: self._buffers[k][2], default=None)
        if k is None:
            raw = np.empty(size, np.uint8)
            self._buffers.append((raw, weakref.ref(raw), -1))
            k = len(self._buffers) - 1
        raw, _, held = self._buffers[k]
        flat = np.frombuffer(memoryview(raw), dtype=source.dtype)
        out = flat.reshape(source.shape)
        changed = [rows for g, rows in self._log if held < g <= generation]
        rows = np.concatenate(changed) if held >= 0 and changed else None  # a row written twice is copied twice
        if held < 0 or (rows is not None and 2 * rows.size > source.shape[1]):
            np.copyto(out, source)
        elif rows is not None:
            _copy_rows(out.reshape(out.shape[0], out.shape[1], -1), source.reshape(out.shape[0], out.shape[1], -1), rows)
        self._buffers[k] = (raw, weakref.ref(flat), generation + 1)
        if len(self._buffers) > self._keep:  # forget the oldest: it lives on while its holder keeps it
            self._buffers.pop(min(range(len(self._buffers) - 1), key=lambda j: self._buffers[j][2]))
        oldest = min(g for _, _, g in self._buffers)
        self._log = [(g, rows) for g, rows in self._log if g > oldest]
        return out

    def __getstate__(self) -> dict:
        return {"_keep": self._keep, "_buffers": [], "_log": []}


@jit
def _copy_rows(out, source, rows):
    """out[:, rows] = source[:, rows] of (fields, rows, rest) blocks: numpy's fancy index on
    the middle axis takes 26 us for 112 rows of a 13 x 4096 x 10 block, this loop 7."""
    for f in range(source.shape[0]):
        for r in rows:
            for i in range(source.shape[2]):
                out[f, r, i] = source[f, r, i]
