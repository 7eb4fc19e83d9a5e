"""Cold solves against multi-start SLSQP on the same cost and constraints (docs/nmpc.md,
"Certified solves"): `scenarios.random_problem` instances (a sphere and a cube), each solved by
jaxnmpc from U = 0 at the preset, and by SLSQP (float64, exact JAX derivatives) from U = 0,
+-12 V and from jaxnmpc's plan; the best feasible SLSQP cost is the reference.

    python experiments/cold_starts.py [float32|float64] [PROBLEMS]

Prints, per problem, the relative gap of jaxnmpc's cost to the best, whether SLSQP started from
jaxnmpc's plan improves it by more than 1e-3 (else jaxnmpc ended at a local minimum SLSQP
cannot leave), jaxnmpc's status and violation, and the counts.
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)  # SLSQP's side; jaxnmpc's solve in `precision`


def main(precision="float32", problems=40):
    import jax.numpy as jnp
    import numpy as np

    from jaxnmpc import compiler, nmpc, solver
    from jaxnmpc.bench import slsqp
    from jaxnmpc.params import ArmParams
    from jaxnmpc.scenarios import random_problem

    dtype = jnp.float32 if precision == "float32" else jnp.float64
    params = ArmParams.paper()
    config = nmpc.NMPCConfig.paper()
    fns = slsqp.functions(params)
    ours = compiler.jit(solver.solve)
    cast = lambda tree: jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)  # noqa: E731
    counts = dict(comparable=0, within=0, local=0)
    for seed in range(int(problems)):
        data = random_problem(seed)
        res = ours(cast(config), cast(params), *cast(data))
        u = np.asarray(res.U, np.float64).ravel()
        cost, c = (np.asarray(v) for v in fns.values(config, u, *data))
        runs = []
        for u0 in (np.zeros(8), np.full(8, 12.0), np.full(8, -12.0), u):
            r = slsqp.minimize(fns, config, u0, data, ftol=1e-12)
            feasible = np.all(np.asarray(fns.values(config, r.x, *data)[1]) >= -1e-6)
            runs.append(r if feasible else None)
        feasible = [r for r in runs if r is not None]
        if not feasible or np.min(c) < -1e-6:
            print(f"{seed}: not comparable (ours violates {-np.min(c):.2e}, "
                  f"{len(feasible)} feasible SLSQP runs)")
            continue
        best = min(r.fun for r in feasible)
        gap = float(cost) / best - 1
        local = runs[3] is not None and float(cost) / runs[3].fun - 1 <= 1e-3
        counts["comparable"] += 1
        counts["within"] += gap <= 1e-3
        counts["local"] += gap > 1e-3 and local
        print(f"{seed}: gap {gap:.2e}, {solver.STATUS[int(res.status)]} after "
              f"{int(res.iterations)}, {'a local minimum' if local else 'SLSQP improves it'}",
              flush=True)
    print(f"{precision}: {counts['within']} of {counts['comparable']} comparable problems "
          f"within 1e-3 of the best multi-start cost, {counts['local']} more at a local minimum "
          "SLSQP started from jaxnmpc's plan does not leave")


if __name__ == "__main__":
    main(*sys.argv[1:])
