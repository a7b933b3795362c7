import numpy as np
import pytest
from conftest import DATA
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from edgemocap.errors import BadFileError
from edgemocap.npzio import save_npz
from edgemocap.posedb import (
    apply_heading,
    build_pose_database,
    canonicalise,
    heading_of,
    load_pose_database,
    save_pose_database,
)
from edgemocap.skeleton.pose import N_DOF
from edgemocap.skeleton.standard import standard_skeleton

MINI = DATA / "mini_mocap"


def test_bundled_database_loads():
    db = load_pose_database()
    assert len(db) > 20000 and db.poses.shape[1] == N_DOF
    assert db.poses.dtype == np.float32
    assert np.all(db.poses[:, 0] == 0) and np.all(db.poses[:, 2] == 0)
    assert len(set(db.motion_id.tolist())) > 200  # all usable motions, not only curated
    rot = Rotation.from_euler("xyz", db.poses[:, 3:6].astype(np.float64)).as_matrix()
    assert np.abs(heading_of(rot)).max() < 1e-4


def test_canonicalise_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(0, 0.4, size=(50, N_DOF))
    q[:, 4] = rng.uniform(-3, 3, 50)  # any heading
    canon, heading, root_xz = canonicalise(q)
    back = apply_heading(canon, heading, root_xz)
    r1 = Rotation.from_euler("xyz", q[:, 3:6]).as_matrix()
    r2 = Rotation.from_euler("xyz", back[:, 3:6]).as_matrix()
    assert_allclose(r1, r2, atol=1e-9)
    assert_allclose(back[:, :3], q[:, :3])
    assert_allclose(back[:, 6:], q[:, 6:])


def test_build_is_deterministic_and_removes_duplicates(tmp_path):
    std = standard_skeleton()
    db1, report = build_pose_database(MINI, std)
    assert report["motions"] == 2
    assert report["poses_before_dedup"] == 3 + 10  # 12 and 40 frames at 120 -> 30 fps
    assert 0 < len(db1) <= report["poses_before_dedup"]
    db2, _ = build_pose_database(MINI, std)
    p1, p2 = tmp_path / "a.npz", tmp_path / "b.npz"
    save_pose_database(p1, db1)
    save_pose_database(p2, db2)
    assert p1.read_bytes() == p2.read_bytes()
    loaded = load_pose_database(p1)
    assert_allclose(loaded.poses, db1.poses)
    # a tighter radius keeps more poses
    db3, _ = build_pose_database(MINI, std, duplicate_radius=1e-6)
    assert len(db3) == report["poses_before_dedup"] >= len(db1)


def test_bad_database_files(tmp_path):
    with pytest.raises(BadFileError, match="not found"):
        load_pose_database(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(BadFileError, match="junk.npz"):
        load_pose_database(tmp_path / "junk.npz")
    save_npz(tmp_path / "other.npz", "edgemocap-forest", 1, {"x": np.zeros(2)})
    with pytest.raises(BadFileError, match="expected a 'edgemocap-posedb' file"):
        load_pose_database(tmp_path / "other.npz")
    save_npz(tmp_path / "future.npz", "edgemocap-posedb", 99, {"x": np.zeros(2)})
    with pytest.raises(BadFileError, match="version 99 is not supported"):
        load_pose_database(tmp_path / "future.npz")
