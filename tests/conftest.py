import contextlib
import os
import time
from pathlib import Path

# The suite compiles about a hundred programs and runs most of them for a few samples, so XLA's
# compile time is most of its time: the machine code is generated without LLVM's optimisations
# (a 4-step closed loop compiled in 7.1 s against 9.7 s here; the same HLO, the same arithmetic
# rules), and tests/test_compiler.py compares optimised and unoptimised results. Tests that
# compare two programs to the bit or run long compile optimised (helpers.optimised). Set before
# JAX starts its backend; processes the tests start inherit it. The benchmarks run optimised.
# The library's own CPU option (`jaxnmpc.compiler`: XLA's former kernel emitters) is given
# here too, so that the programs a test or a documented block jits itself with `jax.jit`
# compile as the library's do (the 2-s closed loop under `jax.jit`: 8.8 s against 13.1 s).
FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}
for _name, _value in FLAGS.items():
    if _name not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_name}={_value}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def paper_params():
    from jaxnmpc.params import ArmParams

    return ArmParams.paper()


# Each file runs in one test worker (pyproject's `--dist loadgroup`, a group per file), and a file
# that reuses another's compiled programs runs in that file's worker, where they are in memory.
SHARES_WITH = {"test_tune.py": "test_sensitivity.py", "test_sweep.py": "test_closed_loop.py"}


# The longest groups start first (pyproject's `--no-loadscope-reorder` keeps this order: by
# default pytest-xdist orders the groups by their number of tests), so that no worker is left
# with a long one at the end. The order is that of the groups' times in one run of the suite
# (the sensitivity fixture's compile, the heaviest single piece, is over a minute of a loaded
# worker; the README's quickstart, four programs, two minutes).
LONGEST_FIRST = ("test_sensitivity.py", "test_tune.py", "test_solver.py", "test_closed_loop.py",
                 "test_sweep.py", "test_cli_short_runs.py", "test_examples.py",
                 "test_solver_implicit.py", "test_predictor.py", "test_cli.py",
                 "test_distributed.py", "test_casadi_reference.py", "test_controller.py",
                 "test_mujoco_plant.py", "test_oracle.py", "test_solver_unrolled.py",
                 "test_geometry.py", "test_qp.py", "test_dynamics.py")


def pytest_collection_modifyitems(items):
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group(SHARES_WITH.get(name, name)))
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept


# The suite's compilation cache is kept between runs (docs/cache.md): compiling and tracing are
# most of a cold run, and a later run of the same build loads what the first compiled and the
# programs it lowered (`cache.lower`, as the CLI does). JAX keys an executable by its program,
# compile options, XLA flags, versions and devices; a lowered program is keyed by the package's
# source, and none is kept or loaded while a test's stand-in replaces part of the package
# (`cache.replaced_code`). `JAXNMPC_TEST_CACHE_DIR=DIR` puts it elsewhere; `=0` gives each run
# a cold cache of its own.
SUITE_CACHE_ENV = "JAXNMPC_TEST_CACHE_DIR"
SUITE_CACHE_BYTES = 2**30  # JAX evicts its least recently used executables above this
# lowered programs of other builds are never read again: those not written for a week go
SUITE_LOWERED_DAYS = 7


def _suite_cache_dir(session_root: Path) -> Path:
    from jaxnmpc import cache

    chosen = os.environ.get(SUITE_CACHE_ENV)
    if chosen == "0":
        return session_root / "compilation-cache"
    return Path(chosen).expanduser() if chosen else cache.user_cache_home() / "jaxnmpc-tests"


def _prune_lowered(path: Path) -> None:
    from jaxnmpc import cache

    stale = time.time() - SUITE_LOWERED_DAYS * 86400
    for entry in (path / cache.LOWERED).glob("*.pkl"):
        with contextlib.suppress(OSError):  # another worker removed it first
            if entry.stat().st_mtime < stale:
                entry.unlink()


@pytest.fixture(scope="session", autouse=True)
def compilation_cache_dir(tmp_path_factory):
    """JAX's persistent compilation cache (docs/cache.md), shared by the test workers and every
    process they start, and kept for the next run: a program one of them compiled is loaded,
    not compiled again, by the others. Never the user's own cache."""
    from jaxnmpc import cache

    base = tmp_path_factory.getbasetemp()
    # under pytest-xdist each worker's base is a directory of the session's own
    path = _suite_cache_dir(base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base)
    _prune_lowered(path)
    mp = pytest.MonkeyPatch()
    mp.setenv(cache.ENV, str(path))
    jax.config.update("jax_compilation_cache_max_size", SUITE_CACHE_BYTES)
    cache.enable_compilation_cache(path)
    yield path
    mp.undo()
