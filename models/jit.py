"""numba for the per-cycle kernels: where they are cached, and the warm-up registry.

The streaming corrector and the simulated cell run whole cycles as compiled code (numba). Kernels
are compiled on first use and cached (``cache=True``), so a process after the first one loads them
in about a second instead of compiling for a minute.

numba keys a cached kernel by its own source file only: a kernel that calls a kernel of another
module keeps the old callee compiled in after that module changes. ronaf therefore keeps its cache
in a directory of its own named by a hash of every source the kernels are made of
(``kernel_sources``, ``source_hash``): any change there, an edit or an upgrade, starts a fresh cache,
and an old one is never loaded. The directory
lies in ``NUMBA_CACHE_DIR`` when it is set, else in the user's cache directory
(``$XDG_CACHE_HOME/ronaf``, by default ``~/.cache/ronaf``), else, where neither is writable (a
service account without a home), in a directory of ronaf's own under the system's temporary
directory, one per user, created 0700 and used only if it is owned by the user and closed to others
(a cache file is code the process loads). If that fails too, the kernels are compiled in every
process, with a warning.
"""

from __future__ import annotations

import hashlib
import os
import stat
import tempfile
import warnings
from pathlib import Path
from typing import Callable

from numba import config as _numba_config
from numba import njit as _numba_njit

_ROOT = Path(__file__).resolve().parents[1]  # the ronaf package: models/, planner/, compensation/
KEEP_CACHES = 4  # cache directories of other sources kept beside the current one


def kernel_sources(root: Path = _ROOT) -> list[Path]:
    """The sources the compiled kernels are made of: every module of ronaf that compiles a kernel
    (it names ``njit``), and every ronaf module those import when they are imported, at any depth
    (a kernel freezes the globals it reads, its module's and those of the kernels it calls). An
    import inside a function is not followed: it makes no global a kernel can read."""
    import ast

    files = {}
    for d in ("models", "planner", "compensation"):
        for f in (root / d).rglob("*.py"):
            parts = list(f.relative_to(root).with_suffix("").parts)
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    texts = {m: f.read_text() for m, f in files.items()}

    def module_level(tree: ast.Module):
        """The nodes run at import (a function's body is not: what it imports cannot become a
        global a kernel freezes; no kernel is made inside a function)."""
        todo = list(tree.body)
        while todo:
            node = todo.pop()
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            yield node
            todo.extend(ast.iter_child_nodes(node))

    def deps(m: str) -> set[str]:
        out = set()
        for node in module_level(ast.parse(texts[m])):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ronaf."):
                base = node.module[len("ronaf."):]
                out |= {base} | {f"{base}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                out |= {a.name[len("ronaf."):] for a in node.names if a.name.startswith("ronaf.")}
        return out & files.keys()

    todo = [m for m, t in texts.items() if "njit" in t]
    seen = set(todo)
    while todo:
        for d in deps(todo.pop()) - seen:
            seen.add(d)
            todo.append(d)
    return sorted(files[m] for m in seen)


def source_hash(root: Path = _ROOT) -> str:
    """A short hash of the kernels' sources (``kernel_sources``: paths and contents): the cache's name."""
    h = hashlib.sha256()
    for f in kernel_sources(root):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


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


def _writable_dir(path: Path) -> str | None:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".ronaf-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        return str(path)
    except OSError:
        return None


def cache_base() -> str | None:
    """Where ronaf's kernel caches live (see the module docstring); None where nothing is writable."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return _writable_dir(Path(os.environ["NUMBA_CACHE_DIR"]))
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return _writable_dir(Path(xdg) / "ronaf") or private_cache_dir()


def _prune(base: Path, keep: str) -> None:
    """Remove all but the KEEP_CACHES newest other ronaf caches under base."""
    try:
        old = sorted((d for d in base.glob("numba-*") if d.is_dir() and d.name != keep), key=lambda d: d.stat().st_mtime)
        import shutil

        for d in old[:max(len(old) - KEEP_CACHES, 0)]:
            shutil.rmtree(d, ignore_errors=True)
    except OSError:
        pass


_cache: dict = {}  # the directory once chosen ("dir": str or None)


def _known_hash(base: Path) -> str:
    """``source_hash``, remembered in ``base`` against the size and time of every ronaf source (the
    import graph is parsed only when one of them changed)."""
    import json

    files = sorted(p for d in ("models", "planner", "compensation") for p in (_ROOT / d).rglob("*.py"))
    sig = hashlib.sha256("".join(f"{f}:{f.stat().st_size}:{f.stat().st_mtime_ns};" for f in files).encode()).hexdigest()
    memo = base / "source-hash.json"
    try:
        known = json.loads(memo.read_text())
        if known.get("signature") == sig:
            return str(known["hash"])
    except (OSError, ValueError, KeyError):
        pass
    h = source_hash()
    try:
        tmp = memo.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"signature": sig, "hash": h}))
        os.replace(tmp, memo)
    except OSError:
        pass
    return h


def cache_dir() -> str | None:
    """This version of ronaf's kernel cache directory (created; None: none is writable)."""
    if "dir" not in _cache:
        base = cache_base()
        d = None
        if base is not None:
            name = f"numba-{_known_hash(Path(base))}"
            d = _writable_dir(Path(base) / name)
            if d is not None:
                _prune(Path(base), name)
        _cache["dir"] = d
    return _cache["dir"]


EXACT_FASTMATH = frozenset({"nnan", "ninf", "nsz"})
"""The fast-math flags a kernel may use: those that let a loop of selects and minima compile to vector
instructions without changing any finite result. Reassociation (``reassoc``, part of ``fastmath=True``)
and contraction into fused multiply-adds (``contract``) make a sum depend on how the loop was
vectorised, and that on the specialisation numba picked for the arguments' memory layout (which
depends on what the process, or the kernel cache, compiled before): the same seed would then give
other figures. ``njit`` refuses every flag outside this set."""


def _check_fastmath(fastmath) -> None:
    """Refuse fast-math flags outside ``EXACT_FASTMATH`` (ValueError)."""
    if fastmath is True or (isinstance(fastmath, (set, frozenset, dict)) and not set(fastmath) <= EXACT_FASTMATH):
        raise ValueError(f"fastmath={fastmath!r}: only {sorted(EXACT_FASTMATH)} keep a kernel's results independent "
                         "of its vectorisation (use models.jit.EXACT_FASTMATH)")


def njit(**options):
    """numba's ``njit(**options)``; with ``cache=True`` cached in ``cache_dir()``, else (nothing
    writable) compiled without a cache (one warning). Fast-math flags beyond ``EXACT_FASTMATH`` are
    refused (ValueError)."""
    _check_fastmath(options.get("fastmath", False))
    if isinstance(options.get("fastmath"), frozenset):
        options["fastmath"] = set(options["fastmath"])  # numba takes a bool, a set or a dict

    def decorate(fn):
        if not options.get("cache"):
            return _numba_njit(**options)(fn)
        d = cache_dir()
        if d is not None:
            old = _numba_config.CACHE_DIR  # the locator is chosen while decorating: only this function
            _numba_config.CACHE_DIR = d
            try:
                return _numba_njit(**options)(fn)
            except RuntimeError:  # "cannot cache function ...: no locator available"
                pass
            finally:
                _numba_config.CACHE_DIR = old
        if not _cache.get("warned"):
            _cache["warned"] = True
            warnings.warn("ronaf: no writable cache directory for the compiled kernels (set NUMBA_CACHE_DIR); "
                          "each process compiles them, a few minutes on 2 cores", RuntimeWarning, stacklevel=2)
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


def cached(modules: tuple[str, ...], log: Callable[[str], None] | None = None) -> None:
    """Make sure the kernels of ``modules`` (imported here) are in the cache before several processes
    need them: compiled once in this process where they are not (a few minutes on 2 cores, said through
    ``log``), instead of in each process at the same time. A marker in the cache directory says they
    are."""
    import importlib

    d = cache_dir()
    marker = None if d is None else Path(d) / (".warm-" + hashlib.sha256(",".join(modules).encode()).hexdigest()[:12])
    if marker is not None and marker.exists():
        return
    if log is not None:
        log("compiling the kernels for this version of ronaf (once, a few minutes on 2 cores) ...")
    for m in modules:
        importlib.import_module(m)
    warm_up()
    if marker is not None:
        try:
            marker.write_text("")
        except OSError:
            pass
