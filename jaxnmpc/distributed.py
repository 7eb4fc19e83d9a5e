"""Several JAX processes as one run (JAX's multi-controller model): join the run, say which
process writes the results, and turn the runtime's failures into one line.

Every process runs the same command on the same (seeded) batch; `batching.map_batched` gives
each process a block of it to run on its own devices and gathers the results to all of them.
Process 0 writes the tables, figures and JSON; the others only log. On one host the processes
talk through 127.0.0.1 and, on CPUs, gloo. docs/scaling.md has the recipes and the timeouts.

When the JAX runtime meets a dead peer or a coordinator nobody answers, it ends the process
from C++ (SIGABRT, a stack trace, no Python exception). So `jaxnmpc ... --distributed` runs the
command in a child process (`supervise`) and, when the child fails, prints one line naming the
cause, taken from the runtime's log.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import re
import signal
import subprocess
import sys
import threading
import traceback
from collections import deque
from collections.abc import Callable, Sequence

__all__ = ["barrier", "BARRIER_TIMEOUT", "DistributedError", "ENV", "initialize", "is_worker",
           "process", "run_worker", "Settings", "settings", "supervise"]

ENV = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
       "process_id": "JAX_PROCESS_ID", "init_timeout": "JAXNMPC_INIT_TIMEOUT",
       "heartbeat_timeout": "JAXNMPC_HEARTBEAT_TIMEOUT",
       "shutdown_timeout": "JAXNMPC_SHUTDOWN_TIMEOUT"}
_WORKER = "JAXNMPC_DISTRIBUTED_WORKER"  # set in the supervised child


class DistributedError(RuntimeError):
    """A multi-process run could not start or lost a process; the message is the cause."""


@dataclasses.dataclass(frozen=True)
class Settings:
    """How this process joins the run (the values jax.distributed.initialize takes)."""

    coordinator: str | None  # "host:port" of process 0's coordination service; None: detect
    num_processes: int | None  # None: detect (SLURM, Open MPI)
    process_id: int | None  # 0 .. num_processes - 1; None: detect
    # Every process must have joined within this many seconds of starting: covers nodes that a
    # scheduler starts a little apart, but a missing one fails the run instead of hanging it.
    init_timeout: int = 300
    # A process that sends no heartbeat for this long counts as dead and fails the run.
    heartbeat_timeout: int = 60
    # At exit, how long process 0's service waits for every process to finish (the writer
    # writes after the others are done computing).
    shutdown_timeout: int = 300

    def describe(self) -> str:
        """"process I of N", from the settings or a scheduler's environment."""
        env = os.environ
        i = self.process_id if self.process_id is not None else (
            env.get("SLURM_PROCID") or env.get("OMPI_COMM_WORLD_RANK"))
        n = self.num_processes if self.num_processes is not None else (
            env.get("SLURM_NTASKS") or env.get("OMPI_COMM_WORLD_SIZE"))
        if i is None:
            return "this process"
        return f"process {i}" + ("" if n is None else f" of {n}")


def _int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not (isinstance(value, int) or re.fullmatch(r"\d+", value)):
        raise DistributedError(f"{name}: expected an int, got {value!r}")
    x = int(value)
    if x < low:
        raise DistributedError(f"{name}: must be >= {low}, got {x}")
    return x


def settings(coordinator: str | None = None, num_processes: int | None = None,
             process_id: int | None = None, init_timeout: int | None = None,
             heartbeat_timeout: int | None = None,
             shutdown_timeout: int | None = None) -> Settings:
    """The given values, else the environment (`ENV`), else detection / the defaults;
    DistributedError naming the field when one is malformed."""
    given = dict(coordinator=coordinator, num_processes=num_processes, process_id=process_id,
                 init_timeout=init_timeout, heartbeat_timeout=heartbeat_timeout,
                 shutdown_timeout=shutdown_timeout)
    values = {}
    for field, value in given.items():
        source = field
        if value is None and os.environ.get(ENV[field], "").strip():
            value, source = os.environ[ENV[field]].strip(), ENV[field]
        if value is None:
            continue
        if field == "coordinator":
            if not re.fullmatch(r"\S+:\d{1,5}", str(value)):
                raise DistributedError(f"{source}: expected host:port, got {value!r}")
            values[field] = str(value)
        else:
            values[field] = _int(source, value, 0 if field == "process_id" else 1)
    s = Settings(**{"coordinator": None, "num_processes": None, "process_id": None, **values})
    if None not in (s.num_processes, s.process_id) and s.process_id >= s.num_processes:
        raise DistributedError(f"process_id: must be < num_processes = {s.num_processes}, "
                               f"got {s.process_id}")
    return s


def initialize(s: Settings) -> None:
    """Join the run: `jax.distributed.initialize` with every timeout explicit, CPU collectives
    through gloo. A no-op when already joined. Must come before any JAX computation."""
    import jax
    from jax._src import xla_bridge

    if jax.distributed.is_initialized():
        return
    if xla_bridge.backends_are_initialized():
        raise DistributedError("initialize: JAX has already started its backend in this "
                               "process; join the run before any JAX computation")
    # The gather of the results is a collective across processes: on CPUs it needs gloo (GPUs
    # and TPUs bring NCCL and ICI, so this touches CPUs only).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # JAX's preemption service takes over SIGTERM (for checkpoint-at-sync-point code, which
    # this is not): with it a scheduler's SIGTERM would be ignored and the process run on.
    jax.config.update("jax_enable_preemption_service", False)
    try:
        jax.distributed.initialize(
            coordinator_address=s.coordinator, num_processes=s.num_processes,
            process_id=s.process_id, initialization_timeout=s.init_timeout,
            heartbeat_timeout_seconds=s.heartbeat_timeout,
            shutdown_timeout_seconds=s.shutdown_timeout)
    except ValueError as e:  # JAX's own: nothing given and no cluster detected
        raise DistributedError(
            f"{e} Give --coordinator HOST:PORT, --num-processes and --process-id (or "
            f"{ENV['coordinator']}, {ENV['num_processes']}, {ENV['process_id']}), or run "
            "under SLURM / Open MPI") from None


# [s] how long a barrier waits for the slowest process (its compile, its part of the run). A dead
# peer is caught by the heartbeat long before; this bounds only a live process that is slow.
BARRIER_TIMEOUT = 3600
_barriers = itertools.count()


def barrier(name: str, timeout: int = BARRIER_TIMEOUT) -> None:
    """Wait until every process of the run reaches this point, through the coordination service.

    Not a collective: on CPUs the first collective sets up gloo, which gives up when the
    processes arrive more than 30 s apart (one compiling while another loaded the program from
    the cache), so collectives come only after a barrier. Each call is a fresh barrier.
    """
    from jax._src import distributed as jax_distributed  # the runtime client: no public handle

    jax_distributed.global_state.client.wait_at_barrier(f"jaxnmpc:{name}:{next(_barriers)}",
                                                        int(timeout * 1000))


def process() -> tuple[int, int]:
    """(this process's index, the process count)."""
    import jax

    return jax.process_index(), jax.process_count()


# --- supervision: one line for a failure ----------------------------------------------------------

def is_worker() -> bool:
    """True in the child that `supervise` started."""
    return os.environ.get(_WORKER) == "1"


def run_worker(fn: Callable[[], None]) -> None:
    """Run the command; on an exception print its traceback and leave at once. JAX's exit hook
    would otherwise wait (up to the shutdown timeout) for peers that may never arrive, and the
    peers learn of the failure only when this process is gone."""
    try:
        fn()
    except BaseException:  # noqa: BLE001 - every failure ends the process the same way
        traceback.print_exc()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(1)


# Lines of the runtime's log that say why it stopped, most specific first.
_CAUSES = (
    (r"RegisterTask|Barrier timed out|timed out waiting for all tasks",
     "not every process joined within the {init}-s initialization timeout: {missing}"),
    (r"Gloo .* failed.*(Connection closed by peer|Connection reset|Broken pipe)",
     "a peer process closed its connection mid-run (it died or was stopped)"),
    (r"heartbeat",
     "a peer process died or stopped answering (no heartbeat for {heartbeat} s)"),
    (r"UNAVAILABLE|Connection refused|failed to connect",
     "lost the coordinator at {coordinator} (process 0 died or is unreachable)"),
)
_NOISE = re.compile(r"^\s*@\s+0x|^\*\*\* Check failure stack trace")


def _diagnose(log: Sequence[str], s: Settings, returncode: int) -> str:
    """The cause of a failed worker, from the end of its stderr."""
    text = "\n".join(log)
    missing = ("the other processes never reached this process's coordinator "
               f"({s.coordinator})" if s.process_id == 0 else
               f"the coordinator at {s.coordinator} (process 0) or another process never "
               "answered")
    for pattern, message in _CAUSES:
        if re.search(pattern, text):
            return message.format(init=s.init_timeout, heartbeat=s.heartbeat_timeout,
                                  coordinator=s.coordinator, missing=missing)
    raised = [line for line in log if re.match(r"^[\w.]*(Error|Exception)\b.*:", line)]
    if raised:
        return raised[-1].strip()
    if returncode < 0:
        return f"stopped by {signal.Signals(-returncode).name}; its log is above"
    return f"exited with status {returncode}; its log is above"


def supervise(argv: Sequence[str], s: Settings, command: Sequence[str] | None = None) -> int:
    """Run `command` (default: this CLI with `argv`) as the worker and wait. Its stdout passes
    through; its stderr too, less the C++ stack frames. Returns 0, or prints
    `jaxnmpc: error: process I of N: CAUSE` and returns 1."""
    command = list(command or [sys.executable, "-m", "jaxnmpc.cli"]) + list(argv)
    child = subprocess.Popen(command, env={**os.environ, _WORKER: "1"}, stderr=subprocess.PIPE,
                             text=True, errors="replace", bufsize=1)
    tail: deque[str] = deque(maxlen=200)

    def pump():
        for line in child.stderr:
            tail.append(line.rstrip("\n"))
            if not _NOISE.search(line):
                sys.stderr.write(line)
                sys.stderr.flush()

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()

    def forward(signum, _frame):  # a scheduler's SIGTERM or a Ctrl-C reaches the worker
        child.send_signal(signum)

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        rc = child.wait()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    reader.join(timeout=5)
    child.stderr.close()
    if rc == 0:
        return 0
    print(f"jaxnmpc: error: {s.describe()}: {_diagnose(list(tail), s, rc)}", file=sys.stderr,
          flush=True)
    return 1
