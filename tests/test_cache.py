"""The persistent compilation cache: a second process loads what the first compiled; a cache
directory that cannot be used is one warning and no failure; --no-cache turns it off."""

import importlib
import json
import os
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxnmpc
from jaxnmpc import cache, cli

ROOT = Path(__file__).resolve().parents[1]

# a small jaxnmpc program (a few seconds to compile here, well above cache.MIN_COMPILE_S)
PROGRAM = """
import json
import jax, jax.numpy as jnp
import jaxnmpc
from jaxnmpc import cache, dynamics
from jaxnmpc.params import ArmParams

path = jaxnmpc.enable_compilation_cache()
P = ArmParams.paper()
loss = lambda V: jnp.sum(dynamics.rollout(P, jnp.zeros(8), V, 0.5, 4) ** 2)
lowered = jax.jit(jax.value_and_grad(loss)).lower(jnp.ones((5, 4)))
with cache.watch() as w:
    lowered.compile()
print(json.dumps({"dir": str(path), "hits": w.hits, "written": w.written,
                  "message": w.describe()}))
"""


def run_program(env):
    r = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True,
                       env=env, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_from_the_cache(tmp_path):
    env = {**os.environ, "JAXNMPC_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    first = run_program(env)
    assert first["dir"] == str(tmp_path / "cache")
    assert first["hits"] == 0 and first["written"] >= 1
    assert first["message"].startswith("compiled in")
    second = run_program(env)
    assert second["hits"] >= 1 and second["written"] == 0
    assert second["message"].startswith("loaded from cache")


def test_default_directory(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXNMPC_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.default_dir() == tmp_path / "xdg" / "jaxnmpc"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")  # the XDG spec: absolute only
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.default_dir() == tmp_path / "home" / ".cache" / "jaxnmpc"
    monkeypatch.setenv("JAXNMPC_CACHE_DIR", str(tmp_path / "mine"))
    assert cache.default_dir() == tmp_path / "mine"


def unusable(tmp_path) -> Path:
    """A directory that cannot be created, even by root: its parent is a regular file."""
    (tmp_path / "file").write_text("")
    return tmp_path / "file" / "cache"


def test_an_unwritable_directory_warns_once_and_changes_nothing(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    bad = unusable(tmp_path)
    with pytest.warns(cache.CacheWarning, match=re.escape(str(bad))) as caught:
        assert cache.enable_compilation_cache(bad) is None
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    assert jax.config.jax_compilation_cache_dir == before


@pytest.fixture
def ran(monkeypatch):
    """The predictor command replaced by a stand-in that records the cache it ran with (the
    command's own work is not what these tests are about)."""
    runs = []
    monkeypatch.setattr(cli.commands, "cmd_predictor",
                        lambda args: runs.append(jax.config.jax_compilation_cache_dir))
    return runs


def test_cli_says_so_in_one_line_and_runs_on(tmp_path, monkeypatch, capsys, ran):
    bad = unusable(tmp_path)
    monkeypatch.setenv("JAXNMPC_CACHE_DIR", str(bad))
    before = jax.config.jax_compilation_cache_dir
    assert cli.main(["predictor", "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and err[0].startswith("jaxnmpc: warning")
    assert ran == [before]  # the command ran, with the cache as it was


@pytest.mark.parametrize("argv", [["--no-cache", "predictor"], ["predictor", "--no-cache"]])
def test_no_cache_turns_it_off(argv, tmp_path, monkeypatch, ran):
    monkeypatch.setenv("JAXNMPC_CACHE_DIR", str(tmp_path / "cache"))
    assert cli.main(["predictor", "--out", str(tmp_path)]) == 0
    assert cli.main([*argv, "--out", str(tmp_path)]) == 0
    assert ran == [str(tmp_path / "cache"), None]


def test_compiled_builds_once_per_key_until_cleared():
    """The process's one program store: a key is built once, another key builds its own, and
    `clear_compiled` makes the next call build again."""
    builds = []

    def build(tag):
        builds.append(tag)
        return object()

    key = ("test_compiled", 1)
    cache.clear_compiled()
    first, built = cache.compiled(key, lambda: build("a"))
    again, built_again = cache.compiled(key, lambda: build("b"))
    other, built_other = cache.compiled(("test_compiled", 2), lambda: build("c"))
    assert (built, built_again, built_other) == (True, False, True)
    assert again is first and other is not first and builds == ["a", "c"]
    cache.clear_compiled()
    fresh, built = cache.compiled(key, lambda: build("d"))
    assert built and fresh is not first and builds == ["a", "c", "d"]


def test_watch_tells_a_compile_from_a_reuse():
    f = jax.jit(lambda x: x * 2.0 + 1.0)
    with cache.watch() as first:
        f(jax.numpy.ones(3)).block_until_ready()
    with cache.watch() as again:
        f(jax.numpy.ones(3)).block_until_ready()
    assert first.compilations >= 1 and again.compilations == 0
    assert again.describe() == "already compiled in this process"


# --- lowered programs (cache.lower) ---------------------------------------------------------

LOWERED_PROGRAM = """
import json
import jax, jax.numpy as jnp
import jaxnmpc
from jaxnmpc import cache, kinematics
from jaxnmpc.params import ArmParams

jaxnmpc.enable_compilation_cache()
lowered = cache.lower(kinematics.jacobian, (ArmParams.paper(), jnp.asarray([0.1, 0.4, -0.3, 0.2])))
J = lowered.compile()(ArmParams.paper(), jnp.asarray([0.1, 0.4, -0.3, 0.2]))
print(json.dumps({"loaded": lowered.loaded, "J": J.tolist()}))
"""


def test_a_second_process_loads_the_lowered_program_and_computes_the_same(tmp_path):
    env = {**os.environ, "JAXNMPC_CACHE_DIR": str(tmp_path / "cache"),
           cache.LOWERED_ENV: "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    runs = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", LOWERED_PROGRAM], capture_output=True,
                           text=True, env=env, timeout=300, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        runs.append(json.loads(r.stdout.strip().splitlines()[-1]))
    assert [run["loaded"] for run in runs] == [False, True]
    assert runs[0]["J"] == runs[1]["J"]  # bit for bit: one program
    assert len(list((tmp_path / "cache" / cache.LOWERED).glob("*.pkl"))) == 1


@pytest.fixture
def lowered_on(tmp_path, monkeypatch):
    """The compilation cache in a directory of this test, with lowered programs kept."""
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv(cache.LOWERED_ENV, "1")
    cache.enable_compilation_cache(tmp_path / "cache")
    yield tmp_path / "cache" / cache.LOWERED
    cache.enable_compilation_cache(before)


def _jacobian_lowered(dtype="float64"):
    from jaxnmpc import kinematics
    from jaxnmpc.params import ArmParams

    P = jax.tree.map(lambda x: x.astype(dtype), ArmParams.paper())
    q = jax.numpy.asarray([0.1, 0.4, -0.3, 0.2], dtype)
    return cache.lower(kinematics.jacobian, (P, q)), q


def test_a_lowered_program_is_not_reused_by_other_source_or_shapes(lowered_on, monkeypatch):
    first, q = _jacobian_lowered()
    again, _ = _jacobian_lowered()
    assert (first.loaded, again.loaded) == (False, True)
    monkeypatch.setattr(cache, "_source_digest", lambda: "edited")  # the package changed
    assert not _jacobian_lowered()[0].loaded
    assert not _jacobian_lowered("float32")[0].loaded  # other dtypes: another program
    with jax.numpy_dtype_promotion("standard"):  # a setting that changes what tracing makes
        assert not _jacobian_lowered()[0].loaded
    with jax.numpy_rank_promotion("allow"):  # the suite's "raise" would refuse what it traces
        assert not _jacobian_lowered()[0].loaded
    assert len(list(lowered_on.glob("*.pkl"))) == 5


def test_a_damaged_entry_warns_and_is_traced_again(lowered_on):
    first, q = _jacobian_lowered()
    (entry,) = lowered_on.glob("*.pkl")
    entry.write_bytes(b"not a program")
    with pytest.warns(cache.CacheWarning, match="unreadable"):
        again, _ = _jacobian_lowered()
    assert not again.loaded
    from jaxnmpc.params import ArmParams

    P = ArmParams.paper()
    assert jax.numpy.array_equal(again.compile()(P, q), first.compile()(P, q))
    assert _jacobian_lowered()[0].loaded  # rewritten whole


def test_a_function_that_fails_raises_its_own_error(lowered_on):
    from jaxnmpc import kinematics
    from jaxnmpc.params import ArmParams

    with pytest.raises(jax.dtypes.TypePromotionError):  # float32 q, float64 params
        cache.lower(kinematics.jacobian, (ArmParams.paper(), jax.numpy.zeros(4, "float32")))
    assert not lowered_on.exists() or not list(lowered_on.glob("*.pkl"))


def test_a_program_that_cannot_be_exported_warns_and_is_lowered_as_jit_lowers_it(
        lowered_on, monkeypatch):
    def refuse(fn):
        raise ValueError("Cannot serialize code with custom calls")  # as jax.export says it

    monkeypatch.setattr(jax.export, "export", refuse)
    with pytest.warns(cache.CacheWarning, match="not exported"):
        plain, q = _jacobian_lowered()
    assert not plain.loaded and not list(lowered_on.glob("*.pkl"))
    from jaxnmpc import compiler, kinematics
    from jaxnmpc.params import ArmParams

    P = ArmParams.paper()  # the same program as jit's: the same bits
    np.testing.assert_array_equal(plain.compile()(P, q), compiler.jit(kinematics.jacobian)(P, q))


def test_nothing_is_kept_or_loaded_while_the_package_holds_a_caller_s_code(lowered_on,
                                                                            monkeypatch):
    """A stand-in for one of the package's functions is code its source cannot key: while it is
    in place the program kept before is not loaded, nothing is written, and what runs is the
    stand-in's program; once it is gone the kept program is loaded again."""
    from jaxnmpc import kinematics
    from jaxnmpc.params import ArmParams

    def folded(params, q):  # every joint at the shoulder: the tip moves with no joint
        zero = [jax.numpy.zeros((), q.dtype)] * 4
        return zero, zero

    for module in pkgutil.walk_packages(jaxnmpc.__path__, "jaxnmpc."):
        if not module.name.endswith("__main__"):
            importlib.import_module(module.name)
    # the whole package, as a process imports it, holds nothing from elsewhere: the store is on
    assert cache.replaced_code() == []
    kept, q = _jacobian_lowered()
    P = ArmParams.paper()
    assert not kept.loaded and np.abs(kept.compile()(P, q)).max() > 0.1
    with monkeypatch.context() as mp:
        mp.setattr(kinematics, "_planar", folded)
        mp.setattr(kinematics, "JOINTS", {"stand-in": (folded,)}, raising=False)
        assert cache.replaced_code() == ["jaxnmpc.kinematics._planar",
                                         "jaxnmpc.kinematics.JOINTS"]
        stood_in, _ = _jacobian_lowered()
        assert not stood_in.loaded
        np.testing.assert_array_equal(stood_in.compile()(P, q), np.zeros((3, 4)))
    assert len(list(lowered_on.glob("*.pkl"))) == 1
    assert cache.replaced_code() == [] and _jacobian_lowered()[0].loaded


def test_functions_from_elsewhere_and_the_switch_are_traced(lowered_on, monkeypatch):
    """Only this package's module-level functions (and partials of them) key an entry by its
    source: anything else is lowered as jit lowers it; `JAXNMPC_LOWERED_CACHE=0` turns the
    whole store off."""
    import functools

    from jaxnmpc import kinematics, sensitivity

    assert cache.origin_name(kinematics.jacobian) == "jaxnmpc.kinematics.jacobian"
    assert cache.origin_name(sensitivity.VALUE["tracking"]) is not None
    assert cache.origin_name(functools.partial(kinematics.jacobian, jax.numpy.ones(3))) is None
    plain = cache.lower(lambda x: x * 2.0, (jax.numpy.ones(3),))
    np.testing.assert_array_equal(plain.compile()(jax.numpy.ones(3)), 2.0 * np.ones(3))
    monkeypatch.setenv(cache.LOWERED_ENV, "0")
    assert not _jacobian_lowered()[0].loaded
    assert not lowered_on.exists()  # nothing was written by either
