"""JAX's persistent compilation cache for jaxnmpc's programs (docs/cache.md).

A closed loop takes tens of seconds to compile on a CPU; with the cache on, a second process
(the same program, shapes, JAX version and machine) loads the executable from disk instead.
The CLI turns it on unless given `--no-cache`; a library user opts in with one call:

    import jaxnmpc.cache
    jaxnmpc.cache.enable_compilation_cache()      # $JAXNMPC_CACHE_DIR, else the user cache dir

`watch()` tells a compile from a load: it counts JAX's own cache events
(`/jax/compilation_cache/cache_hits`, `.../cache_misses`, the latter recorded for each entry
written) over a block of code.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import time
import warnings
from pathlib import Path

import jax
from jax._src import monitoring

ENV = "JAXNMPC_CACHE_DIR"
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


def default_dir() -> Path:
    """$JAXNMPC_CACHE_DIR, else $XDG_CACHE_HOME/jaxnmpc, else ~/.cache/jaxnmpc."""
    if os.environ.get(ENV):
        return Path(os.environ[ENV]).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    # the XDG spec: a relative path is invalid and ignored
    base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "jaxnmpc"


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
