import os
from pathlib import Path

import pytest
from shared_data import require_shared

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
    return require_shared()


@pytest.fixture(scope="module")
def skeleton():
    """The bundled demo subject (CMU 02) as a Skeleton: small, always installed."""
    import edgemocap
    from edgemocap.skeleton.skeleton import Skeleton

    return Skeleton.from_asf(Path(edgemocap.__file__).parent / "data" / "demo_subject.asf")


os.environ.setdefault("DEPTHAI_LEVEL", "error")
