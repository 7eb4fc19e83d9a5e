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
                 "test_nmpc_unrolled.py", "test_nmpc.py", "test_benchmark.py", "test_cli.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
