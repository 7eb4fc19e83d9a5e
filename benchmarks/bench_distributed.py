"""Monte-Carlo throughput of two JAX processes on this host against one process.

Three runs of `jaxnmpc monte-carlo` on the same scenes, each XLA held to one thread:
  - 1 process x 1 device, pinned to core 0;
  - 2 processes x 1 device (`--distributed`, coordinator on 127.0.0.1), pinned to cores 0 and 1;
  - 1 process x 2 forced host devices, on cores 0-1.
Throughput is scenario-steps per second of run time (compilation apart, the gather included),
read from process 0's JSON. The load average before and after is printed: on a shared machine
the figures are only as good as the idle cores.

Run: python benchmarks/bench_distributed.py [--scenes 64] [--duration 10] [--cores 0,1]
(a duration of more than 5 s: the table's tracking errors start after a 5-s transient, and the
Monte-Carlo figures need some). Each configuration compiles its own program (~35-60 s here).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# One thread per XLA: no multi-threaded Eigen. (`intra_op_parallelism_threads=1` is a TensorFlow
# option, not an XLA flag: in XLA_FLAGS it makes XLA ignore every flag after it.)
ONE_THREAD = "--xla_cpu_multi_thread_eigen=false"
BOUND_S = 1800  # a run that takes longer than this has hung


def _env(xla_flags: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "JAXNMPC_"))}
    env.update(PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""),
               JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags)
    return env


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _run(name: str, commands: list[tuple[str, list[str], dict]], out: Path) -> dict:
    """Start the commands together, wait for all, return process 0's meta plus the wall time."""
    t0 = time.perf_counter()
    procs = []
    for cores, args, env in commands:
        cmd = ["taskset", "-c", cores, sys.executable, "-m", "jaxnmpc.cli", *args]
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=BOUND_S)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, log in zip(procs, logs, strict=True):
        if p.returncode != 0:
            raise SystemExit(f"[{name}] failed (status {p.returncode}):\n{log[-3000:]}")
    meta = json.loads((out / "monte_carlo.json").read_text())["meta"]
    print(f"[{name}] compile {meta['compile_s']:.1f} s, run {meta['run_s']:.2f} s, "
          f"load average {_load()}", flush=True)
    return {**meta, "wall_s": time.perf_counter() - t0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=64)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of simulated time")
    ap.add_argument("--cores", default="0,1", help="two CPU cores to pin to")
    args = ap.parse_args(argv)
    c0, c1 = args.cores.split(",")
    study = ["monte-carlo", "--scenes", str(args.scenes), "--duration", str(args.duration)]
    print(f"Monte-Carlo of {args.scenes} scenes x {args.duration:g} s; {os.cpu_count()} cores; "
          f"load average before {_load()}", flush=True)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        one = tmp / "one"
        rows["1 process x 1 device"] = _run(
            "one", [(c0, [*study, "--out", str(one)], _env(ONE_THREAD))], one)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        two = [(core, [*study, "--distributed", "--coordinator", f"127.0.0.1:{port}",
                       "--num-processes", "2", "--process-id", str(i),
                       "--out", str(tmp / f"p{i}")], _env(ONE_THREAD))
               for i, core in enumerate((c0, c1))]
        rows["2 processes x 1 device"] = _run("two", two, tmp / "p0")
        forced = tmp / "forced"
        rows["1 process x 2 devices"] = _run(
            "forced", [(f"{c0},{c1}", [*study, "--out", str(forced)],
                        _env(f"{ONE_THREAD} --xla_force_host_platform_device_count=2"))], forced)
    base = rows["1 process x 1 device"]["scenario_steps_per_s"]
    print(f"{'':24s} {'devices':>7s} {'compile s':>9s} {'run s':>7s} {'steps/s':>8s} "
          f"{'speed-up':>8s}")
    for name, r in rows.items():
        print(f"{name:24s} {r['devices']:7d} {r['compile_s']:9.1f} {r['run_s']:7.2f} "
              f"{r['scenario_steps_per_s']:8.1f} {r['scenario_steps_per_s'] / base:7.2f}x")
    print(f"load average after {_load()}", flush=True)
    return rows


if __name__ == "__main__":
    main()
