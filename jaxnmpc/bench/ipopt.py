"""IPOPT through CasADi with fair settings: the NLP expanded to SX (`expand`), exact
derivatives, warm-started from the previous solution and its multipliers, printing off."""

from __future__ import annotations

from jaxnmpc.bench import _casadi

__all__ = ["make", "OPTIONS"]

OPTIONS = {"expand": True, "print_time": False, "error_on_fail": False,
           "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-8, "ipopt.max_iter": 200,
           # a warm start keeps the previous multipliers and pushes the point into the
           # interior by little
           "ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
           "ipopt.warm_start_mult_bound_push": 1e-6}


def make(config, problems, log=print):
    return _casadi.peer("ipopt", "CasADi + IPOPT (expand, warm)", config, "ipopt", OPTIONS,
                        problems)
