"""Shared test settings: CPU only, one thread (the CI machine has 2 cores and tests run
beside each other), deterministic seeds."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

# The slowest files first (the Makefile passes --no-loadscope-reorder, so pytest-xdist hands out
# whole files in this order instead of by test count): the smoke DAG and its sweep are minutes of
# work on one worker, the suite's long pole, and start at once while the other worker takes the rest.
SLOW_FILES_FIRST = ("test_dvc_pipeline.py", "test_repro_driver.py", "test_training_distributed.py",
                    "test_walkthrough.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FILES_FIRST)))  # stable: the rest keep their order


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)
    yield


@pytest.fixture(autouse=True)
def _one_thread():
    """Back to one thread after every test: a script's main() run in-process (the bench tests) sets
    torch's thread count for the whole worker, and a worker left at two threads spins against the
    other worker's processes for the rest of the suite (two later unit tests once ran 5-12x
    slower)."""
    yield
    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)
