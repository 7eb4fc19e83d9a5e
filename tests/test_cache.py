"""The persistent compilation cache: a second process loads what the first compiled; a cache
directory that cannot be used is one warning and no failure; --no-cache turns it off."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import pytest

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


def test_watch_tells_a_compile_from_a_reuse():
    f = jax.jit(lambda x: x * 2.0 + 1.0)
    with cache.watch() as first:
        f(jax.numpy.ones(3)).block_until_ready()
    with cache.watch() as again:
        f(jax.numpy.ones(3)).block_until_ready()
    assert first.compilations >= 1 and again.compilations == 0
    assert again.describe() == "already compiled in this process"
