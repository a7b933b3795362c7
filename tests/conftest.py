import os
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SHARED_MOCAP = SHARED / "mocap"
DATA = Path(__file__).resolve().parent / "data"


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run slow tests")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)


@pytest.fixture(scope="session")
def shared_mocap() -> Path:
    """../shared/mocap, or skip: a user's fresh clone does not have it."""
    if not SHARED_MOCAP.is_dir():
        pytest.skip("../shared/mocap is not present (developer/CI data only)")
    return SHARED_MOCAP


os.environ.setdefault("DEPTHAI_LEVEL", "error")
