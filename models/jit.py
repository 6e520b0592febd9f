"""numba for the per-cycle kernels: the cache location, and the warm-up registry.

The streaming corrector and the simulated cell evaluate the arm's kinematics several times per
4 ms cycle. Through Pinocchio's Python bindings one FK-plus-Jacobian costs 15-20 us, nearly all of
it binding and array-conversion overhead around ~3 us of C++. A serial chain of revolute joints
about their own z axes (the RX90, and any URDF built from a DH table) needs only 4x4 products per
joint, which compiled here costs about 1 us per call. Pinocchio stays the model of record: the
chain's constant placements are read from the Pinocchio model, and the tests hold both to 1e-12.

Kernels are compiled on first use and cached (``cache=True``), so a process after the first one
loads them in about a second instead of compiling for ~15 s. numba caches next to this file, or in
the user's cache directory, or in ``NUMBA_CACHE_DIR`` when it is set. Where none of them is
writable (a read-only install run by a service account without a home) numba refuses to decorate
at all; ronaf then caches in a directory of its own under the system's temporary directory, one
per user, created 0700 and used only if it is owned by the user and closed to others (a cache file
is code the process loads). If that fails too, the kernels are compiled in every process, with a
warning.
"""

from __future__ import annotations

import os
import stat
import tempfile
import warnings
from typing import Callable

from numba import config as _numba_config
from numba import njit as _numba_njit


def private_cache_dir(base: str | None = None) -> str | None:
    """This user's own kernel cache directory under ``base`` (default: the system's temporary
    directory), created 0700 if missing; None unless it is a real directory owned by this user that
    no one else may write to or read (a cache file is code the process loads), or on a system
    without user ids."""
    getuid = getattr(os, "getuid", None)
    if getuid is None:
        return None
    path = os.path.join(base or tempfile.gettempdir(), f"ronaf-numba-{getuid()}")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != getuid() or st.st_mode & 0o077:
        return None
    return path


_fallback: dict = {}  # the private directory once chosen, or None when there is none


def njit(**options):
    """numba's ``njit(**options)``; with ``cache=True`` and no cache location numba can write to,
    cached in ``private_cache_dir()`` instead, else compiled without a cache (one warning)."""
    def decorate(fn):
        try:
            return _numba_njit(**options)(fn)
        except RuntimeError as e:  # "cannot cache function ...: no locator available"
            if not options.get("cache") or "cannot cache" not in str(e):
                raise
        if "dir" not in _fallback:
            _fallback["dir"] = private_cache_dir()
        if _fallback["dir"] is not None:
            old = _numba_config.CACHE_DIR  # the locator is chosen while decorating: only this function
            _numba_config.CACHE_DIR = _fallback["dir"]
            try:
                return _numba_njit(**options)(fn)
            except RuntimeError:
                pass
            finally:
                _numba_config.CACHE_DIR = old
        if not _fallback.get("warned"):
            _fallback["warned"] = True
            warnings.warn("ronaf: no writable cache directory for the compiled kernels (set NUMBA_CACHE_DIR); "
                          "each process compiles them, about 15 s", RuntimeWarning, stacklevel=2)
        return _numba_njit(**{**options, "cache": False})(fn)
    return decorate


_WARM_UPS: list[Callable[[], None]] = []


def warms_up(fn: Callable[[], None]) -> Callable[[], None]:
    """Register a module's warm-up: a function that calls each of its kernels once with the argument
    types the hot paths use (run by ``warm_up``)."""
    _WARM_UPS.append(fn)
    return fn


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of every module imported so far, for the argument
    types the hot paths use, so that no cycle of a running stream pays for it: a first compile takes
    seconds, a cache load ~10 ms, either far beyond a 4 ms cycle. Call it before a stream starts."""
    for fn in list(_WARM_UPS):
        fn()
