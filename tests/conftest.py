import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def paper_params():
    from jaxnmpc.params import ArmParams

    return ArmParams.paper()


# The files that compile longest go first (pyproject's addopts keep this order across the two
# test workers), so that the workers end together instead of one waiting on a long file drawn
# last. A file that reuses another's programs from the cache below comes after it.
LONGEST_FIRST = ("test_sensitivity.py", "test_distributed.py", "test_benchmark.py",
                 "test_solver.py", "test_closed_loop.py", "test_mujoco_plant.py",
                 "test_solver_unrolled.py", "test_casadi_reference.py", "test_cli.py",
                 "test_sweep.py", "test_tune.py", "test_cli_short_runs.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


@pytest.fixture(scope="session", autouse=True)
def compilation_cache_dir(tmp_path_factory):
    """JAX's persistent compilation cache (docs/cache.md), in a directory of this test session
    that both test workers and every process they start share: a program one of them compiled
    is loaded, not compiled again, by the others. Never the user's cache."""
    from jaxnmpc import cache

    base = tmp_path_factory.getbasetemp()
    # under pytest-xdist each worker's base is a directory of the session's own
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    path = root / "compilation-cache"
    mp = pytest.MonkeyPatch()
    mp.setenv(cache.ENV, str(path))
    cache.enable_compilation_cache(path)
    yield path
    mp.undo()
