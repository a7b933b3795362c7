"""Where the developer/CI data lives: ../shared beside the repository.

A user's fresh clone has no ../shared; every test that reads it goes through `require_shared`
or `require_shared_glob` for each file it opens (the `shared_mocap` fixture in conftest.py only
gives the folder; `needs_cmu` checks its two files) and is skipped, never failed, also when a
partial copy lacks the file.
"""

from pathlib import Path

import pytest

SHARED_MOCAP = Path(__file__).resolve().parents[2] / "shared" / "mocap"
CMU = SHARED_MOCAP / "cmu"
SKIP_REASON = "../shared/mocap is not present (developer/CI data only)"

# for tests that need subject 02's skeleton and walk (the bundled demo's source)
needs_cmu = pytest.mark.skipif(
    not all((CMU / "02" / name).is_file() for name in ("02.asf", "02_01.amc")),
    reason=SKIP_REASON if not SHARED_MOCAP.is_dir() else
    "../shared/mocap is incomplete: cmu/02/02.asf or 02_01.amc missing (developer/CI data only)")


def require_shared(path: Path = SHARED_MOCAP) -> Path:
    """`path` (inside ../shared/mocap) if it exists, else skip the calling test: a fresh clone
    has no ../shared at all, a partial copy may lack the file."""
    if not SHARED_MOCAP.is_dir():
        pytest.skip(SKIP_REASON)
    if not path.exists():
        pytest.skip(f"../shared/mocap is incomplete: {path.relative_to(SHARED_MOCAP)} missing "
                    "(developer/CI data only)")
    return path


def require_shared_glob(folder: Path, pattern: str) -> list[Path]:
    """The files matching `pattern` in `folder` (inside ../shared/mocap), sorted; skip the
    calling test when there are none."""
    paths = sorted(require_shared(folder).glob(pattern))
    if not paths:
        pytest.skip(f"../shared/mocap is incomplete: no {pattern} in "
                    f"{folder.relative_to(SHARED_MOCAP)} (developer/CI data only)")
    return paths
