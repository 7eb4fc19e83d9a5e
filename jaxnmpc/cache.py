"""JAX's persistent compilation cache for jaxnmpc's programs (docs/cache.md).

A closed loop takes tens of seconds to compile on a CPU; with the cache on, a second process
(the same program, shapes, JAX version and machine) loads the executable from disk instead.
The CLI turns it on unless given `--no-cache`; a library user opts in with one call:

    import jaxnmpc.cache
    jaxnmpc.cache.enable_compilation_cache()      # $JAXNMPC_CACHE_DIR, else the user cache dir

`watch()` tells a compile from a load: it counts JAX's own cache events
(`/jax/compilation_cache/cache_hits`, `.../cache_misses`, the latter recorded for each entry
written) over a block of code.

The compilation cache saves XLA's work, not the tracing that comes before it (about 40 s for a
closed-loop gradient). `lower(fn, args)` keeps that too: the lowered program of a jaxnmpc
function, exported (`jax.export`) into the same directory, keyed by the library's source, the
JAX version, the arguments' structure, shapes and dtypes, and loaded instead of traced by a
later process.

`compiled(key, build)` is the one store of this process's compiled programs: the batched maps
(`batching.map_batched`) and the commands' closed loops (`paper`) keep theirs there, so a second
call with the same key neither retraces nor recompiles, and `clear_compiled()` forgets them all.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import pickle
import sys
import sysconfig
import tempfile
import threading
import time
import types
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
from jax import monitoring

from jaxnmpc import compiler

__all__ = ["CacheWarning", "clear_compiled", "COMPILE", "compiled", "default_dir",
           "disable_compilation_cache", "enable_compilation_cache", "ENV", "HIT", "lower",
           "LOWERED", "Lowered", "LOWERED_ENV", "MIN_COMPILE_S", "origin_name", "replaced_code",
           "TRACE_FLAGS", "user_cache_home", "Watch", "watch", "WRITE"]

ENV = "JAXNMPC_CACHE_DIR"
LOWERED_ENV = "JAXNMPC_LOWERED_CACHE"  # "0": trace every program, even with the cache on
LOWERED = "lowered"  # the subdirectory of the cache directory that holds exported programs
# JAX settings that change what tracing produces (dtypes, precision, promotion; a rank
# promotion that "raise" refuses): in the key
TRACE_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion",
               "jax_numpy_rank_promotion")
# Programs compiling faster than this are not written: the closed loop, the solver and the
# sensitivities take seconds, while the many one-op programs of eager code take milliseconds
# and would only fill the directory.
MIN_COMPILE_S = 0.1

HIT = "/jax/compilation_cache/cache_hits"
WRITE = "/jax/compilation_cache/cache_misses"  # JAX records it as it writes a new entry
COMPILE = "/jax/core/compile/backend_compile_duration"  # each XLA compile or cache load
_events = {HIT: 0, WRITE: 0, COMPILE: 0}
_lock = threading.Lock()
_listening = False


class CacheWarning(UserWarning):
    """The cache directory cannot be used; the run goes on compiling everything."""


def user_cache_home() -> Path:
    """$XDG_CACHE_HOME, else ~/.cache: where a user's caches live."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    # the XDG spec: a relative path is invalid and ignored
    return Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"


def default_dir() -> Path:
    """$JAXNMPC_CACHE_DIR, else $XDG_CACHE_HOME/jaxnmpc, else ~/.cache/jaxnmpc."""
    if os.environ.get(ENV):
        return Path(os.environ[ENV]).expanduser()
    return user_cache_home() / "jaxnmpc"


def _count(event: str, **kwargs) -> None:
    if event in _events:
        with _lock:
            _events[event] += 1


def _count_duration(event: str, duration: float, **kwargs) -> None:
    _count(event)


def _listen() -> None:
    global _listening
    with _lock:
        if not _listening:
            monitoring.register_event_listener(_count)
            monitoring.register_event_duration_secs_listener(_count_duration)
            _listening = True


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in `path` (default `default_dir()`).

    Sets `jax_compilation_cache_dir` and the thresholds (programs compiling in >= 0.1 s, of
    any size, are written); safe to call again, with the same or another directory. A
    directory that cannot be created or written gives one `CacheWarning` naming it, and the
    run goes on without the cache.

    Returns:
      The cache directory, or None when it could not be used.
    """
    path = Path(path).expanduser() if path is not None else default_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        warnings.warn(f"compilation cache {path} is not writable ({e.strerror or e}); "
                      "compiling without it", CacheWarning, stacklevel=2)
        return None
    from jax.experimental.compilation_cache import compilation_cache as cc

    if jax.config.jax_compilation_cache_dir not in (None, str(path)):
        cc.reset_cache()  # JAX opens its cache once; a new directory needs it reopened
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # no size floor
    _listen()
    return path


def disable_compilation_cache() -> None:
    """Turn the persistent cache off again (this process only; the files stay)."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    jax.config.update("jax_compilation_cache_dir", None)
    cc.reset_cache()


class Watch:
    """What happened to the compilations since the `watch()` block began (live inside it,
    frozen when it ends)."""

    def __init__(self):
        self._start = self._now()
        self._end = None

    def _now(self):
        with _lock:
            return _events[HIT], _events[WRITE], _events[COMPILE], time.perf_counter()

    def stop(self) -> None:
        self._end = self._now()

    def _delta(self, i):
        end = self._end if self._end is not None else self._now()
        return end[i] - self._start[i]

    @property
    def hits(self) -> int:
        """Executables loaded from the persistent cache."""
        return self._delta(0)

    @property
    def written(self) -> int:
        """Executables compiled and written to the persistent cache."""
        return self._delta(1)

    @property
    def compilations(self) -> int:
        """Programs compiled by XLA or loaded from the persistent cache (0: every program
        the block ran was already compiled in this process)."""
        return self._delta(2)

    @property
    def seconds(self) -> float:
        """Wall time of the block."""
        return self._delta(3)

    @property
    def loaded(self) -> bool:
        """Every cacheable program of the block came from the cache."""
        return self.hits > 0 and self.written == 0

    def describe(self, seconds: float | None = None) -> str:
        """'loaded from cache in X s' or 'compiled in X s' (X: `seconds`, default the
        block's wall time)."""
        s = self.seconds if seconds is None else seconds
        if self.loaded:
            return f"loaded from cache in {s:.1f} s"
        if self.compilations == 0:
            return "already compiled in this process"
        return f"compiled in {s:.1f} s"

    def __repr__(self):
        return (f"Watch(seconds={self.seconds:.2f}, compilations={self.compilations}, "
                f"hits={self.hits}, written={self.written})")


@contextlib.contextmanager
def watch():
    """Count persistent-cache loads and writes over a block: `with watch() as w: ...`."""
    _listen()
    w = Watch()
    try:
        yield w
    finally:
        w.stop()


# --- this process's compiled programs ------------------------------------------------------------

_COMPILED: dict = {}  # compiled programs of this process, by their callers' keys


def compiled(key, build: Callable[[], Any]) -> tuple[Any, bool]:
    """The program `build()` returns (a compiled executable), built once per hashable `key` in
    this process. Returns (program, built): built is False when it was already there."""
    if key in _COMPILED:
        return _COMPILED[key], False
    program = _COMPILED[key] = build()
    return program, True


def clear_compiled() -> None:
    """Forget every program `compiled` kept (as `jax.clear_caches` does for jit's): the next
    call compiles, or loads from the persistent cache."""
    _COMPILED.clear()


# --- lowered programs, kept on disk --------------------------------------------------------------

@functools.cache
def _source_digest() -> str:
    """A digest of every Python file of this package and of the JAX version: a lowered program
    is reused only by the code that traced it."""
    import jaxlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256(f"{jax.__version__} {jaxlib.__version__}".encode())
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _lowered_dir() -> Path | None:
    """Where lowered programs are kept, or None where they are not: the compilation cache off,
    `JAXNMPC_LOWERED_CACHE=0`, or more than one process or device (an exported program is
    tied to its device count, and a sharded call is left to jit)."""
    root = jax.config.jax_compilation_cache_dir
    if (not root or os.environ.get(LOWERED_ENV, "") == "0" or jax.process_count() > 1
            or jax.device_count() > 1):
        return None
    return Path(root) / LOWERED


def origin_name(fn) -> str | None:
    """The name that keys fn's programs: `module.qualname` of a module-level function of this
    package, or of a `functools.partial` of one whose bound arguments are such functions or
    plain constants; None for anything else (a closure or a lambda holds what no name shows)."""
    if isinstance(fn, functools.partial):
        bound = [*fn.args, *fn.keywords.values()]
        names = [origin_name(fn.func), *(
            origin_name(a) if callable(a) else repr(a) if isinstance(
                a, str | int | float | bool | type(None)) else None for a in bound)]
        return None if None in names else f"{names[0]}{names[1:]}{sorted(fn.keywords)}"
    module, name = getattr(fn, "__module__", None) or "", getattr(fn, "__qualname__", "<>")
    if (not module.startswith(__package__ + ".") or "<" in name
            or getattr(fn, "__closure__", None)):
        return None
    return f"{module}.{name}"


# Where installed code lives (the standard library, site-packages): what the package imports
# from there is the same in every process of one environment; a function from anywhere else (a
# script, a notebook, a test) held by one of the package's modules is a caller's replacement.
_LIBRARY_DIRS = tuple({str(Path(sysconfig.get_path(k)).resolve()) + os.sep
                       for k in ("stdlib", "platstdlib", "purelib", "platlib")})
_PACKAGE_DIR = str(Path(__file__).resolve().parent) + os.sep
_WALK_DEPTH = 4  # a module's tables: dict -> NamedTuple -> partial -> function
_WRAPPERS = 4  # layers around a function's code: jit of custom_jvp of a function, ...


@functools.cache
def _resolved(path: str) -> str:
    return str(Path(path).resolve())


def _code_file(fn) -> str | None:
    """The source file of a Python function (through jit, custom_jvp and other wrappers), or
    None for a callable with no Python code."""
    for _ in range(_WRAPPERS):
        code = getattr(fn, "__code__", None)
        if code is not None:
            return _resolved(code.co_filename)
        inner = getattr(fn, "__wrapped__", None) or getattr(fn, "fun", None)
        if inner is None or inner is fn:
            return None
        fn = inner
    return None


def _holds_foreign(value, depth: int = _WALK_DEPTH) -> bool:
    """Whether value is or holds (in tuples, lists, dicts, partials) a function from outside
    this package and the installed libraries."""
    if isinstance(value, functools.partial):
        return any(_holds_foreign(v, depth) for v in (value.func, *value.args,
                                                      *value.keywords.values()))
    if isinstance(value, type | types.ModuleType):
        return False
    if callable(value):
        path = _code_file(value)
        return path is not None and not path.startswith((_PACKAGE_DIR, *_LIBRARY_DIRS))
    if depth and isinstance(value, tuple | list):
        return any(_holds_foreign(v, depth - 1) for v in value)
    if depth and isinstance(value, dict):
        return any(_holds_foreign(v, depth - 1) for v in value.values())
    return False


def replaced_code() -> list[str]:
    """`module.name` of each attribute of this package's loaded modules that holds code from
    outside it (a caller's replacement: a stand-in for the solve, a cost term appended to
    `nmpc.COST_TERMS`); this module's own store is not looked at. No program is kept or
    loaded (`lower`) while the list is not empty: the package's source would not key it."""
    return [f"{name}.{attr}" for name, module in list(sys.modules.items())
            if name.startswith(__package__ + ".") and name != __name__ and module is not None
            for attr, value in list(vars(module).items())
            if not attr.startswith("__") and _holds_foreign(value)]


def _lowered_key(name: str, tree, leaves) -> str:
    avals = [jax.typeof(x) for x in leaves]
    parts = [_source_digest(), name, str(tree),
             *(f"{a.dtype}{a.shape}{'w' if a.weak_type else ''}" for a in avals),
             jax.default_backend(), *(str(getattr(jax.config, flag)) for flag in TRACE_FLAGS),
             repr(sorted(compiler.options().items()))]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


class Lowered(NamedTuple):
    """A program ready for XLA: `compile()` gives the executable, called as fn is (the same
    arguments' structure). loaded: its lowering came from the disk, nothing was traced."""
    flat: jax.stages.Lowered  # of the flattened arguments
    in_tree: jax.tree_util.PyTreeDef
    out_tree: jax.tree_util.PyTreeDef
    loaded: bool

    def compile(self) -> Callable:
        exe, in_tree, out_tree = self.flat.compile(), self.in_tree, self.out_tree

        def run(*args, **kwargs):
            leaves, tree = jax.tree.flatten((args, kwargs))
            if tree != in_tree:
                raise TypeError(f"arguments: expected the structure {in_tree}, got {tree}")
            return jax.tree.unflatten(out_tree, exe(*leaves))

        return run


def lower(fn: Callable, args: tuple, kwargs: dict | None = None, *,
          origin: Callable | None = None) -> Lowered:
    """`compiler.jit(fn).lower(*args, **kwargs)`, its lowering kept in the compilation cache's
    directory for later processes (every argument a traced array or a pytree of them).

    origin: the function of this package that `fn` is made of, which keys the entry with the
    package's source (default: fn itself): a module-level function, or a `functools.partial`
    of one (`origin_name`). For anything else, where `_lowered_dir()` is None, or while the
    package holds a caller's code (`replaced_code`), the program is traced and nothing is
    kept. A later process with the same source, JAX version, arguments' structure, shapes and
    dtypes loads the program (milliseconds) instead of tracing it, and JAX's cache then loads
    its executable. An entry that cannot be read, written or exported gives one
    `CacheWarning`, and the program is traced as usual.
    """
    leaves, in_tree = jax.tree.flatten((args, kwargs or {}))
    flat = _flat(fn, in_tree)
    root = _lowered_dir()
    name = origin_name(fn if origin is None else origin)
    if root is None or name is None or replaced_code():
        return _traced(flat, leaves, in_tree)
    path = root / f"{_lowered_key(name, in_tree, leaves)}.pkl"
    entry = _read(path) if path.exists() else None
    loaded = entry is not None
    if entry is None:
        try:
            # the process that writes an entry compiles what later ones read: one executable
            entry = _entry(_export(flat, leaves, path))
        except Exception as e:  # tracing again raises fn's own errors, if any
            traced = _traced(flat, leaves, in_tree)
            warnings.warn(f"{path.name}: not exported ({e}); traced in every process",
                          CacheWarning, stacklevel=2)
            return traced
    exported, out_tree = entry
    return Lowered(compiler.jit(exported.call).lower(*leaves), in_tree, out_tree, loaded)


def _flat(fn, in_tree):
    """fn of the flattened arguments, returning its flattened outputs; `flat.out_trees`
    collects the outputs' structure at each trace."""
    def flat(*xs):
        a, k = jax.tree.unflatten(in_tree, xs)
        out, tree = jax.tree.flatten(fn(*a, **k))
        flat.out_trees.append(tree)
        return out

    flat.out_trees = []
    return flat


def _traced(flat, leaves, in_tree) -> Lowered:
    lowered = compiler.jit(flat).lower(*leaves)
    return Lowered(lowered, in_tree, flat.out_trees[-1], False)


def _entry(data: dict) -> tuple:
    """(the deserialised `jax.export.Exported`, its output's pytree structure) of an entry."""
    return jax.export.deserialize(data["program"]), data["out_tree"]


def _read(path: Path) -> tuple | None:
    """An entry on the disk (`_entry`), or None, with a warning, where it is damaged."""
    try:
        return _entry(pickle.loads(path.read_bytes()))
    except Exception as e:  # a damaged entry: traced again, and rewritten
        warnings.warn(f"lowered program {path} is unreadable ({e}); tracing it again",
                      CacheWarning, stacklevel=3)
        return None


def _export(flat, leaves, path: Path) -> dict:
    """Trace and export `flat` (`_flat`), and write the entry (atomically, for processes
    reading beside this one). Raises what tracing or exporting raises."""
    program = jax.export.export(jax.jit(flat))(*leaves).serialize()
    entry = {"out_tree": flat.out_trees[-1], "program": program}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".partial-")
        with os.fdopen(fd, "wb") as f:
            pickle.dump(entry, f)
        os.replace(tmp, path)
    except OSError as e:
        warnings.warn(f"lowered program {path} could not be written ({e.strerror or e})",
                      CacheWarning, stacklevel=3)
    return entry
