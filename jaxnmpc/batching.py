"""Run a per-instance function over a batch: vmapped, chunked, sharded across devices.

Sweeps, Monte-Carlo studies and tuning all map one function over a leading batch axis. Here
that axis is split across every device of a 1-D `Mesh` ("batch") with `NamedSharding`; a batch
that does not divide by the device count (or by the chunk) is padded with copies of its last
instance, and the padding is dropped from the result. Compiled executables are cached by the
function, the pytree structure and the shapes, so a second sweep with other values reuses them;
compile time is measured apart from run time. Several processes (jaxnmpc.distributed): each runs
its block of the batch on its own devices and every process gets the whole result
(`process_allgather`); docs/scaling.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxnmpc import cache

__all__ = ["batch_size", "local_map", "map_batched", "Timing"]


class Timing(NamedTuple):
    devices: int  # devices the batch axis was split across
    processes: int  # JAX processes (hosts)
    batch: int  # instances asked for
    padded: int  # instances run, padding included
    chunk: int  # instances per compiled call
    compile_s: float  # compilation, 0 when a cached executable served (several processes:
    #                   and the wait for the slowest to compile)
    run_s: float  # execution and transfer to the host, compilation excluded


def batch_size(batch) -> int:
    """The common leading size of every leaf of `batch`; ValueError if they differ."""
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree.leaves(batch)}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"batch: every leaf needs the same leading axis, got sizes {sizes}")
    return sizes.pop()


def _key(fn, shared, part, mesh):
    leaves = jax.tree.leaves((shared, part))
    return (fn, jax.tree.structure((shared, part)),
            tuple(jax.typeof(x) for x in leaves),  # shapes, dtypes and weak types
            tuple(d.id for d in mesh.devices.flat))


def local_map(fn, mesh):
    """vmap over a device's rows (a single row runs unbatched); but a loop (`lax.map`) where
    several CPU devices of one process share its thread pool: there batched linear algebra
    re-enters the pool from inside a device's program and can wait forever for a worker
    (docs/scaling.md). Processes have a pool each, so one CPU device per process vmaps."""
    if len(mesh.local_devices) > 1 and mesh.devices.flat[0].platform == "cpu":
        return lambda shared, rows: jax.lax.map(lambda row: fn(shared, row), rows)
    batched = jax.vmap(fn, in_axes=(None, 0))

    def mapped(shared, rows):
        if batch_size(rows) > 1:
            return batched(shared, rows)
        # one row: unbatched, so that the program's `cond`s branch (under vmap a `cond` computes
        # both branches, and a closed loop's converged solves would pay every skipped pass)
        out = fn(shared, jax.tree.map(lambda x: x[0], rows))
        return jax.tree.map(lambda x: x[None], out)

    return mapped


def map_batched(fn: Callable, shared, batch, *, chunk: int | None = None,
                devices=None) -> tuple:
    """`vmap(fn, in_axes=(None, 0))(shared, batch)`, sharded over devices and chunked.

    With several processes (jaxnmpc.distributed), process p of P takes the p-th of P equal
    blocks of the (padded) batch, runs it on its own devices exactly as one process would run
    that block alone, and `process_allgather` gives every process the whole result. No program
    spans processes: each compiles the same local program, and the one collective is the final
    gather (so a block's results equal a one-process run of the same rows, to the bit, when the
    chunk is the same).

    Args:
      fn: a module-level function (it keys the cache) of (shared, one instance of batch).
      shared: pytree passed whole to every instance (replicated on every device).
      batch: pytree whose leaves all have the same leading size B.
      chunk: instances per compiled call in each process (default: all of its rows); rounded up
        to a multiple of its device count.
      devices: this process's devices to split across (default: all of its local devices).

    Returns:
      (outputs as NumPy arrays with leading size B, Timing).
    """
    n = batch_size(batch)
    if chunk is not None and (not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"chunk: expected an int >= 1, got {chunk!r}")
    devices = jax.local_devices() if devices is None else list(devices)
    p, processes = jax.process_index(), jax.process_count()
    block = math.ceil(n / processes)
    idx = np.minimum(np.arange(p * block, (p + 1) * block), n - 1)  # pad: the last instance
    mine = jax.tree.map(lambda x: np.asarray(x)[idx], batch)
    out, timing = _map_local(fn, shared, mine, chunk, devices)
    if processes == 1:
        return out, timing
    from jax.experimental import multihost_utils

    from jaxnmpc import distributed

    t0 = time.perf_counter()
    distributed.barrier("ran")  # the gather is a collective: every process must be at it
    out = jax.tree.map(lambda x: x[:n], multihost_utils.process_allgather(out, tiled=True))
    return out, timing._replace(devices=timing.devices * processes, processes=processes,
                                batch=n, padded=timing.padded * processes,
                                run_s=timing.run_s + time.perf_counter() - t0)


def _map_local(fn, shared, batch, chunk, devices) -> tuple:
    """map_batched on these devices of this process alone: (outputs, Timing)."""
    n = batch_size(batch)
    mesh = Mesh(np.asarray(devices), ("batch",))
    d = mesh.devices.size
    size = math.ceil(min(chunk or n, n) / d) * d
    total = math.ceil(n / size) * size
    idx = np.minimum(np.arange(total), n - 1)  # pad with copies of the last instance
    host = jax.tree.map(lambda x: np.asarray(x)[idx], batch)
    rows, replicated = NamedSharding(mesh, P("batch")), NamedSharding(mesh, P())
    shared = jax.device_put(shared, replicated)

    compile_s = run_s = 0.0
    outputs = []
    for start in range(0, total, size):  # every part has the same shapes: one executable
        part = jax.device_put(jax.tree.map(lambda x, s=start: x[s: s + size], host), rows)
        def build(part=part):
            # shard_map: each device maps its own rows, and no collective is ever inserted
            local = jax.shard_map(local_map(fn, mesh), mesh=mesh,
                                  in_specs=(P(), P("batch")), out_specs=P("batch"), check_vma=False)
            return cache.lower(local, (shared, part), origin=fn).compile()

        t0 = time.perf_counter()
        program, built = cache.compiled(_key(fn, shared, part, mesh), build)
        compile_s += time.perf_counter() - t0 if built else 0.0
        if start == 0 and jax.process_count() > 1:
            # the processes compile apart, one sooner than another (or loads from the cache):
            # start running together, so that the run time is the run and not the wait
            from jaxnmpc import distributed

            t0 = time.perf_counter()
            distributed.barrier("compiled")
            compile_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        outputs.append(jax.tree.map(np.asarray, program(shared, part)))
        run_s += time.perf_counter() - t0
    out = jax.tree.map(lambda *x: np.concatenate(x)[:n], *outputs)
    return out, Timing(d, 1, n, total, size, compile_s, run_s)
