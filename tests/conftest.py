import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="session")
def paper_params():
    from jaxnmpc.params import ArmParams

    return ArmParams.paper()


# The files that compile longest go first, so that the two test workers (pyproject addopts) end
# together instead of one waiting on a long file drawn last.
LONGEST_FIRST = ("test_sensitivity.py", "test_distributed.py", "test_closed_loop.py",
                 "test_mujoco_plant.py", "test_nmpc_unrolled.py", "test_nmpc.py",
                 "test_benchmark.py", "test_casadi_reference.py", "test_cli.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


@pytest.fixture(scope="session", autouse=True)
def compilation_cache_dir(tmp_path_factory):
    """The CLI turns JAX's persistent compilation cache on (docs/cache.md): the tests' entries
    go to a directory of this session, not the user's cache."""
    mp = pytest.MonkeyPatch()
    path = tmp_path_factory.mktemp("compilation-cache")
    mp.setenv("JAXNMPC_CACHE_DIR", str(path))
    yield path
    mp.undo()
