"""jaxnmpc itself: `solver.solve` at B = 1 (full SQP, cold or warm-started), in RTI mode (one SQP
iteration from the warm start, `iterations=1`), and vmapped over batches (amortised)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import compiler, nmpc, solver
from jaxnmpc.bench.peer import Peer
from jaxnmpc.bench.problems import Problems, f32
from jaxnmpc.bench.timing import executable, timed
from jaxnmpc.params import ArmParams

__all__ = ["amortised", "make"]


def make(config: nmpc.NMPCConfig, problems: Problems, rti: bool = False, log=print) -> Peer:
    """The B = 1 solve compiled once (float32), as a Peer."""
    params = f32(ArmParams.paper())
    cfg = config.replace(iterations=1) if rti else config
    cold = solver.initial_guess(cfg, jnp.float32,
                                pairs=nmpc.pair_count(problems.at(0)[2]))
    compile_s, exe = executable(compiler.jit(solver.solve), cfg, params, *problems.at(0), cold)

    def solve(problems, i, state):
        result = exe(cfg, params, *problems.at(i), cold if state is None else state)
        result = jax.block_until_ready(result)
        return np.asarray(result.U, np.float64), bool(result.converged), result

    key, label = ("jaxnmpc_rti", "jaxnmpc RTI (1 SQP iteration), B = 1") if rti else (
        "jaxnmpc", "jaxnmpc, B = 1")
    log(f"[bench] {label}: compiled in {compile_s:.1f} s")
    return Peer(key, label, solve, compile_s, x64=False)


def amortised(config: nmpc.NMPCConfig, problems: Problems, batches, log=print) -> dict:
    """{B: {"compile_s", "per_solve_s"}}: the vmapped solve on the problems tiled to B, cold
    starts (the batch packs the instances still running: `solver._converge_batched`)."""
    params = f32(ArmParams.paper())
    batched = compiler.jit(jax.vmap(solver.solve, in_axes=(None, None, 0, 0, 0)))
    out = {}
    for B in batches:
        if B == 1:
            continue
        tiled = problems.take(np.arange(B) % len(problems))
        compile_s, run_s, _ = timed(batched, config, params, *tiled,
                                    repeats=3 if B <= 1024 else 1)
        out[str(B)] = {"compile_s": compile_s, "per_solve_s": run_s / B}
        log(f"[bench] jaxnmpc B={B}: compile {compile_s:.1f} s, "
            f"{1e3 * run_s / B:.3f} ms per solve")
    return out
