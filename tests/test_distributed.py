"""Several JAX processes on this host as one run (jaxnmpc.distributed, `--distributed`): the
table equals one process's, only process 0 writes, and a missing or dead peer ends the run with
one line in bounded time. Every subprocess call has a timeout; a test that meets one fails."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jaxnmpc import distributed

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "jaxnmpc.cli"]
# Bounds, not timings: a closed loop compiles in ~35-60 s on this 2-core machine when it is
# idle, several times that when it is shared.
RUN_BOUND_S = 900
START_BOUND_S = 120  # Python + JAX imports and scene generation, under load


def _env(**extra):
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_", "JAXNMPC_", "XLA_"))}
    env.update(PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", **extra)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Procs:
    """CLI processes, each in a session of its own (the supervisor and its worker die together)
    and each logging to a file; all killed at the end whatever happened."""

    def __init__(self, tmp: Path):
        self.tmp, self.procs, self.logs = tmp, {}, {}

    def start(self, name, args, **env):
        self.logs[name] = self.tmp / f"{name}.log"
        with open(self.logs[name], "w") as f:
            self.procs[name] = subprocess.Popen(CLI + args, stdout=f, stderr=subprocess.STDOUT,
                                                env=_env(**env), cwd=self.tmp,
                                                start_new_session=True)

    def log(self, name) -> str:
        return self.logs[name].read_text(errors="replace")

    def wait(self, name, timeout) -> int:
        try:
            return self.procs[name].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill(name)
            pytest.fail(f"{name} still running after {timeout} s:\n{self.log(name)[-3000:]}")

    def wait_for(self, name, text, timeout):
        end = time.monotonic() + timeout
        while text not in self.log(name):
            if self.procs[name].poll() is not None or time.monotonic() > end:
                pytest.fail(f"{name} never logged {text!r}:\n{self.log(name)[-3000:]}")
            time.sleep(0.2)

    def kill(self, name):
        if self.procs[name].poll() is None:
            os.killpg(self.procs[name].pid, signal.SIGKILL)
            self.procs[name].wait(timeout=30)

    def close(self):
        for name in self.procs:
            self.kill(name)


@pytest.fixture
def procs(tmp_path):
    p = _Procs(tmp_path)
    yield p
    p.close()


def _dist_args(i, n, port, out, init=60, heartbeat=30):
    return ["--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
            "--process-id", str(i), "--init-timeout", str(init), "--heartbeat-timeout",
            str(heartbeat), "--out", str(out)]


def _last_line(text: str) -> str:
    return text.rstrip().splitlines()[-1]


def _assert_same_row(got: dict, want: dict, tol=1e-6):
    assert got.keys() == want.keys()
    for k, y in want.items():
        x = got[k]
        if x is None or y is None:
            assert x is y, (k, x, y)
        elif math.isnan(y):
            assert math.isnan(x), (k, x, y)
        else:
            assert abs(x - y) <= tol * max(1.0, abs(y)), (k, x, y)


@pytest.mark.slow
def test_two_processes_match_one_and_only_process_0_writes(procs, tmp_path):
    """Three CLI runs of the Monte-Carlo (~2 minutes): `-m slow`. By default the gathering
    across two processes runs on a small function
    (test_map_batched_over_two_processes_gathers_every_row_in_order)."""
    # 6 s: the table's tracking errors are taken after a 5-s transient, so they are finite.
    # Each of the 2 processes runs its 3 scenes as one call, so the reference runs its 6 in
    # calls of 3: the same program. (Across vmap widths the closed loop's solver turns
    # last-bit differences into 1e-5 differences in float32, ~1e-6 in float64.)
    # The one-process reference runs first and fills a compilation cache, from which process 0
    # loads the same local program (docs/scaling.md) instead of compiling it once more.
    common = ["monte-carlo", "--scenes", "6", "--duration", "6"]
    cache = {"JAXNMPC_CACHE_DIR": str(tmp_path / "cache")}
    procs.start("one", [*common, "--chunk", "3", "--out", str(tmp_path / "one")], **cache)
    assert procs.wait("one", RUN_BOUND_S) == 0, procs.log("one")[-3000:]
    port = _free_port()
    for i in range(2):
        procs.start(f"p{i}", [*common, *_dist_args(i, 2, port, tmp_path / f"p{i}",
                                                   heartbeat=120)], **cache)
    for name in ("p0", "p1"):
        assert procs.wait(name, RUN_BOUND_S) == 0, procs.log(name)[-3000:]

    assert list((tmp_path / "p1").iterdir()) == []  # process 1 wrote nothing
    assert "process 1 of 2: results gathered; process 0 writes the files" in procs.log("p1")
    got = json.loads((tmp_path / "p0" / "monte_carlo.json").read_text())
    want = json.loads((tmp_path / "one" / "monte_carlo.json").read_text())
    assert (got["meta"]["processes"], got["meta"]["devices"]) == (2, 2)
    assert (want["meta"]["processes"], want["meta"]["devices"]) == (1, 1)
    assert got["meta"]["written_by_process"] == 0
    assert len(got["rows"]) == len(want["rows"]) == 6
    assert len({r["min_clearance_m"] for r in want["rows"]}) == 6  # the scenes differ: order
    for g, w in zip(got["rows"], want["rows"], strict=True):
        _assert_same_row(g, w)


def _map_rows(init: str, chunk: str) -> str:
    """A script that maps a small function over 5 rows (after `init`) and prints the result."""
    return f"""
import json, sys
import numpy as np
from jaxnmpc import distributed
from jaxnmpc.batching import map_batched
{init}

def f(scale, row):
    return {{"y": scale * row["x"] + row["k"], "k": row["k"]}}

batch = {{"x": np.arange(5.0, dtype=np.float32), "k": np.arange(5, dtype=np.int32) * 10}}
out, t = map_batched(f, np.float32(3), batch, chunk={chunk})
print("RESULT" + json.dumps({{"y": out["y"].tolist(), "k": out["k"].tolist(), **t._asdict()}}))
"""


GATHER = _map_rows(
    "distributed.initialize(distributed.settings(sys.argv[1], 2, int(sys.argv[2]), 60, 30))", "2")
FOUR_DEVICES = _map_rows("", "None")


def test_map_batched_over_two_processes_gathers_every_row_in_order():
    """5 rows over 2 processes (a padded block of 3 each, in calls of 2): every process gets
    all 5, in order, and the Timing counts both processes."""
    port = _free_port()
    runs = [subprocess.Popen([sys.executable, "-c", GATHER, f"127.0.0.1:{port}", str(i)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env=_env(), start_new_session=True) for i in range(2)]
    try:
        logs = [r.communicate(timeout=START_BOUND_S)[0] for r in runs]
    finally:
        for r in runs:
            if r.poll() is None:
                os.killpg(r.pid, signal.SIGKILL)
    for r, log in zip(runs, logs, strict=True):
        assert r.returncode == 0, log[-3000:]
        res = json.loads(next(x for x in log.splitlines() if x.startswith("RESULT"))[6:])
        assert res["y"] == [3.0 * x + 10 * x for x in range(5)]
        assert res["k"] == [10 * x for x in range(5)]
        assert (res["devices"], res["processes"], res["batch"], res["padded"], res["chunk"]) \
            == (2, 2, 5, 8, 2)


def test_map_batched_over_four_devices_keeps_every_row_in_order():
    """5 rows split across 4 forced host devices of one process (each device loops over its
    rows, docs/scaling.md), padded to 8: all 5 come back, in order. (The closed loop itself
    over 4 devices against one: tests/test_sweep.py, `-m slow`.)"""
    proc = subprocess.run([sys.executable, "-c", FOUR_DEVICES], capture_output=True, text=True,
                          timeout=START_BOUND_S,
                          env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))[6:])
    assert res["y"] == [3.0 * x + 10 * x for x in range(5)]
    assert res["k"] == [10 * x for x in range(5)]
    assert (res["devices"], res["processes"], res["batch"], res["padded"]) == (4, 1, 5, 8)


@pytest.mark.parametrize("pid", [0, 1])
def test_a_lone_process_fails_within_the_initialization_timeout(procs, tmp_path, pid):
    """Process 0 alone waits for peers that never come; process 1 alone for a coordinator."""
    init = 5
    t0 = time.monotonic()
    procs.start("lone", ["monte-carlo", "--scenes", "2", "--duration", "2",
                         *_dist_args(pid, 2, _free_port(), tmp_path / "out", init=init)])
    rc = procs.wait("lone", init + START_BOUND_S)
    elapsed = time.monotonic() - t0
    log = procs.log("lone")
    assert rc == 1, log[-3000:]
    assert elapsed >= init  # it waited the timeout it was given
    assert _last_line(log).startswith(
        f"jaxnmpc: error: process {pid} of 2: not every process joined within the {init}-s "
        "initialization timeout"), log[-3000:]
    assert not (tmp_path / "out" / "monte_carlo.json").exists()


@pytest.mark.parametrize("victim, how", [(1, "SIGTERM"), (0, "SIGKILL")])
def test_a_dead_peer_ends_the_run_within_the_heartbeat_timeout(procs, tmp_path, victim, how):
    """Process 1 stopped as a scheduler stops it (SIGTERM to the CLI, passed to its worker), or
    process 0, the coordinator, killed outright with its worker."""
    heartbeat = 10
    port = _free_port()
    for i in range(2):
        procs.start(f"p{i}", ["monte-carlo", "--scenes", "4", "--duration", "4",
                              *_dist_args(i, 2, port, tmp_path / f"p{i}", heartbeat=heartbeat)])
    for i in range(2):  # both joined and past scene generation: compiling, mid-run
        procs.wait_for(f"p{i}", "random scenes of 4 s generated", START_BOUND_S)
    t0 = time.monotonic()
    if how == "SIGKILL":
        procs.kill(f"p{victim}")
    else:
        procs.procs[f"p{victim}"].send_signal(signal.SIGTERM)
        assert procs.wait(f"p{victim}", heartbeat + START_BOUND_S) == 1
        assert _last_line(procs.log(f"p{victim}")) == (
            f"jaxnmpc: error: process {victim} of 2: stopped by SIGTERM; its log is above")
    survivor = f"p{1 - victim}"
    rc = procs.wait(survivor, heartbeat + START_BOUND_S)
    log = procs.log(survivor)
    assert rc == 1, log[-3000:]
    line = _last_line(log)
    assert line.startswith(f"jaxnmpc: error: process {1 - victim} of 2: "), log[-3000:]
    causes = ("a peer process died or stopped answering", "lost the coordinator at")
    assert any(c in line for c in causes), log[-3000:]
    assert time.monotonic() - t0 < heartbeat + START_BOUND_S


# --- settings and the failure line, without processes ---------------------------------------------

def test_settings_take_flags_then_the_environment(monkeypatch):
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "4")
    monkeypatch.setenv("JAX_PROCESS_ID", "3")
    monkeypatch.setenv("JAXNMPC_HEARTBEAT_TIMEOUT", "7")
    s = distributed.settings(process_id=2, init_timeout=11)
    assert (s.coordinator, s.num_processes, s.process_id) == ("10.0.0.1:1234", 4, 2)
    assert (s.init_timeout, s.heartbeat_timeout, s.shutdown_timeout) == (
        11, 7, distributed.Settings.shutdown_timeout)
    assert s.describe() == "process 2 of 4"


@pytest.mark.parametrize("kwargs, env, field", [
    ({"coordinator": "no-port"}, {}, "coordinator"),
    ({}, {"JAX_NUM_PROCESSES": "two"}, "JAX_NUM_PROCESSES"),
    ({"num_processes": 0}, {}, "num_processes"),
    ({"num_processes": 2, "process_id": 2}, {}, "process_id"),
    ({}, {"JAXNMPC_INIT_TIMEOUT": "-5"}, "JAXNMPC_INIT_TIMEOUT"),
])
def test_bad_settings_name_the_field(monkeypatch, kwargs, env, field):
    for k in distributed.ENV.values():
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(distributed.DistributedError, match=f"^{field}:"):
        distributed.settings(**kwargs)


def test_bad_flag_is_one_line_and_status_2():
    r = subprocess.run([*CLI, "monte-carlo", "--distributed", "--coordinator", "nowhere"],
                       capture_output=True, text=True, env=_env(), timeout=START_BOUND_S)
    assert r.returncode == 2
    assert r.stderr.strip() == ("jaxnmpc: error: coordinator: expected host:port, "
                                "got 'nowhere'")


def test_nothing_to_join_is_one_line_and_status_1():
    """--distributed with no coordinator given and no scheduler to detect one."""
    env = {k: v for k, v in _env().items() if not k.startswith(("SLURM_", "OMPI_", "PMI_"))}
    r = subprocess.run([*CLI, "monte-carlo", "--distributed"], capture_output=True, text=True,
                       env=env, timeout=START_BOUND_S)
    assert r.returncode == 1, r.stderr
    line = _last_line(r.stderr)
    assert line.startswith("jaxnmpc: error: this process: "), r.stderr
    assert "coordinator_address should be defined" in line and "--coordinator" in line


def test_supervise_passes_success_and_names_a_python_failure(capfd):
    s = distributed.settings("127.0.0.1:1", 2, 1)
    ok = [sys.executable, "-c", "print('fine')"]
    assert distributed.supervise([], s, command=ok) == 0
    bad = [sys.executable, "-c", "raise KeyError('scene')"]
    assert distributed.supervise([], s, command=bad) == 1
    err = capfd.readouterr().err
    assert _last_line(err) == "jaxnmpc: error: process 1 of 2: KeyError: 'scene'"
    killed = [sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGABRT)"]
    assert distributed.supervise([], s, command=killed) == 1
    assert _last_line(capfd.readouterr().err).endswith("stopped by SIGABRT; its log is above")
