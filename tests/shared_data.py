"""Where the developer/CI data lives: ../shared beside the repository.

A user's fresh clone has no ../shared; every test that reads it goes through `require_shared`
(or the `shared_mocap` fixture in conftest.py, or `needs_cmu`) and is skipped, never failed.
"""

from pathlib import Path

import pytest

SHARED_MOCAP = Path(__file__).resolve().parents[2] / "shared" / "mocap"
CMU = SHARED_MOCAP / "cmu"
SKIP_REASON = "../shared/mocap is not present (developer/CI data only)"

# for tests that need subject 02's skeleton and walk (the bundled demo's source)
needs_cmu = pytest.mark.skipif(
    not all((CMU / "02" / name).is_file() for name in ("02.asf", "02_01.amc")),
    reason=SKIP_REASON)


def require_shared(path: Path = SHARED_MOCAP) -> Path:
    """`path` (inside ../shared/mocap) if it exists, else skip the calling test."""
    if not path.exists():
        pytest.skip(SKIP_REASON)
    return path
