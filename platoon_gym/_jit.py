"""The numba decorators of platoon_gym's compiled code.

numba caches compiled functions on disk (``__pycache__``), but it stamps a
cache entry with the defining file only: a kernel that inlines functions of
other modules would keep stale code after those change. The locators installed
here stamp every entry with all of :data:`COMPILED_MODULES`, so a change to any
of them recompiles. Like numba's own, they cache in ``NUMBA_CACHE_DIR`` where it is
set (an install that is read-only), else beside the source, else in the user's
cache. Set ``PLATOON_GYM_KERNEL_CACHE=0`` to compile afresh every run; without
numba's locator hook (another numba version) nothing is cached.
"""

from __future__ import annotations

import os
from types import FunctionType
from typing import Any

import numba

_HERE = os.path.dirname(os.path.abspath(__file__))
#: Every module whose functions the compiled step inlines, and the compiled modules that inline
#: them too (safety_filter.py predicts with dynamics.py's step).
COMPILED_MODULES = ("schema.py", "leader.py", "draws.py", "block_table.py", "params.py", "actions.py", "dynamics.py",
                    "scenarios.py", "comm.py", "energy.py", "rewards.py", "kernel.py", "reset_kernel.py",
                    "safety_filter.py", "_jit.py")
_SOURCES = tuple(os.path.join(_HERE, name) for name in COMPILED_MODULES)


def _install_cache_locators() -> bool:
    try:
        from numba.core import caching

        def stamp(self):
            return tuple((path, os.stat(path).st_mtime, os.stat(path).st_size) for path in _SOURCES)

        locators = []
        # numba's order: NUMBA_CACHE_DIR where it is set, else beside the source, else the user's cache
        for name in ("UserProvidedCacheLocator", "InTreeCacheLocator", "UserWideCacheLocator"):
            base = getattr(caching, name)

            class Locator(base):  # type: ignore[misc, valid-type]
                get_source_stamp = stamp

                @classmethod
                def from_function(cls, py_func, py_file):
                    if os.path.abspath(py_file) not in _SOURCES:
                        return None
                    return super().from_function(py_func, py_file)

            locators.append(Locator)
        caching.CacheImpl._locator_classes[:0] = locators
        return True
    except Exception:  # pragma: no cover - a numba without the hook: no disk cache
        return False


CACHE = os.environ.get("PLATOON_GYM_KERNEL_CACHE", "1") != "0" and _install_cache_locators()
#: A compiled function (callable from Python and from other compiled functions).
jit = numba.njit(cache=CACHE)
#: A compiled function that is inlined where compiled code calls it (the per-row parts of the step).
inline = numba.njit(cache=CACHE, inline="always")
#: :data:`jit` under numpy's error model, for the step's entry points (and what they inline): a
#: float division by zero gives inf or nan, where Python's model raises ZeroDivisionError. That
#: model tests every divisor, and the tests keep the compiler from vectorising a loop that
#: divides (the step's drive energies, platoon_gym.kernel); no divisor in the step is zero for
#: valid input, and every quotient is the same.
step_jit = numba.njit(cache=CACHE, error_model="numpy")


def parallel_jit(func: FunctionType | None = None, *, error_model: str = "python") -> Any:
    """A compiled function whose ``prange`` loops run on numba's threads (NUMBA_NUM_THREADS);
    ``@parallel_jit(error_model="numpy")``: under numpy's error model (see :data:`step_jit`).

    numba names a cache entry after the function's qualified name and keys it by the
    signature, not by ``parallel``: a function compiled both ways (reset_kernel.start_rows)
    would load whichever compilation was cached first for both. The threaded one is
    compiled from a copy of the function named apart."""
    if func is None:
        return lambda f: parallel_jit(f, error_model=error_model)
    copy = FunctionType(func.__code__, func.__globals__, func.__name__, func.__defaults__, func.__closure__)
    copy.__qualname__, copy.__doc__, copy.__kwdefaults__ = f"{func.__qualname__}_threaded", func.__doc__, func.__kwdefaults__
    return numba.njit(cache=CACHE, parallel=True, error_model=error_model)(copy)
