"""`jaxnmpc bench`: jaxnmpc against the strongest peers one can install (acados, CasADi's SQP,
also compiled to C, IPOPT with fair settings, SciPy SLSQP) on the same problems and inside the
closed loop, and how jaxnmpc's own cost grows with batch, horizon and predictor window. Writes
benchmarks/results/*.json and benchmarks/REPORT.md with a figure (docs/benchmarks.md).

    problems   the problems (closed-loop and random) and the float64 referee
    timing     `timed`, the one timing helper: compile apart, medians
    machine    the machine and versions
    own, slsqp, ipopt, casadi_sqp   one driver per solver (`peer.Peer`)
    compare    section 1: per solve, cold and warm, judged by the referee
    acados     section 1b: acados in its own environment (`acados_worker` runs there)
    loop       section 2: each peer as the controller of the rectangle scene
    scaling    sections 3-6: batches of closed loops, predictor, horizons, devices
    report     REPORT.md
"""

from jaxnmpc.bench.command import FULL, QUICK, SECTIONS, run

__all__ = ["FULL", "QUICK", "SECTIONS", "run"]
