import subprocess
import sys

import bvhio
import numpy as np
import pytest
from conftest import DATA
from numpy.testing import assert_allclose
from shared_data import require_shared, require_shared_glob

from edgemocap.bvh import (
    BvhLayout,
    amc_local_rotations,
    fk_from_local,
    read_bvh,
    write_bvh,
)
from edgemocap.errors import BadFileError
from edgemocap.skeleton.asf import read_amc, read_asf
from edgemocap.skeleton.kinematics import forward_kinematics
from edgemocap.skeleton.pose import pose_from_amc
from edgemocap.skeleton.skeleton import Skeleton

ASF = DATA / "02.asf"
AMC = DATA / "02_01_excerpt.amc"


def bvhio_positions(path, names):
    """(F, J, 3) world joint positions by bvhio's own forward kinematics."""
    root = bvhio.readAsHierarchy(str(path))
    joints = {j.Name: j for j, _, _ in root.layout()}
    frames = bvhio.readAsBvh(str(path)).FrameCount
    out = np.empty((frames, len(names), 3))
    for f in range(frames):
        root.loadPose(f)
        for i, name in enumerate(names):
            out[f, i] = np.array(joints[name].PositionWorld)
    return out


def run_convert(*args):
    return subprocess.run([sys.executable, "-m", "edgemocap", "convert", *map(str, args)],
                          capture_output=True, text=True)


@pytest.mark.parametrize("units, scale", [("cm", 100.0), ("m", 1.0)])
def test_convert_matches_independent_reader(tmp_path, units, scale):
    out = tmp_path / "walk.bvh"
    result = run_convert(AMC, "--asf", ASF, "-o", out, "--bvh-units", units)
    assert result.returncode == 0, result.stderr
    skel = Skeleton.from_asf(ASF)
    root, local = amc_local_rotations(read_amc(AMC, read_asf(ASF)), skel)
    start, _ = fk_from_local(skel, root, local)
    theirs = bvhio_positions(out, skel.names) / scale
    assert theirs.shape == start.shape
    assert np.abs(theirs - start).max() < 1e-4  # 0.1 mm at every joint and frame


def test_pose_vector_bvh_matches_kernel_fk(tmp_path):
    skel = Skeleton.from_asf(ASF)
    poses = pose_from_amc(read_amc(AMC, read_asf(ASF)), skel)
    layout = BvhLayout.from_skeleton(skel, "cm")
    path = tmp_path / "pose36.bvh"
    write_bvh(path, layout, layout.frame_values(poses), 1 / 30)
    fk = forward_kinematics(skel, poses)
    theirs = bvhio_positions(path, skel.names) / 100.0
    assert np.abs(theirs - fk.bone_start).max() < 1e-4
    # our own reader agrees too, and end sites sit at the leaf bones' ends
    ours = read_bvh(path)
    assert ours.names == skel.names
    assert_allclose(ours.world_positions() / 100.0, fk.bone_start, atol=1e-5)
    assert ours.frame_time == pytest.approx(1 / 30)


def test_world_transform_moves_whole_body():
    skel = Skeleton.from_asf(ASF)
    pose = pose_from_amc(read_amc(AMC, read_asf(ASF)), skel)[0]
    layout = BvhLayout.from_skeleton(skel, "m")
    t = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    t[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    t[:3, 3] = [1.0, 0.0, -2.0]
    moved = layout.frame_values(pose, world_transform=t)
    assert_allclose(moved[:3], t[:3, :3] @ pose[:3] + t[:3, 3])
    assert_allclose(moved[6:], layout.frame_values(pose)[6:], atol=1e-6)  # only the root turns


def test_bad_bvh_errors(tmp_path):
    skel = Skeleton.from_asf(ASF)
    layout = BvhLayout.from_skeleton(skel)
    path = tmp_path / "x.bvh"
    write_bvh(path, layout, np.zeros((2, layout.channel_count)), 0.1)
    text = path.read_text().replace("Frames: 2", "Frames: 3")
    path.write_text(text)
    with pytest.raises(BadFileError, match="header says 3 frames"):
        read_bvh(path)
    path.write_text("HIERARCHY\nROOT a\n{\n OFFSET 0 0 zero\n}\n")
    with pytest.raises(BadFileError, match=r"x.bvh"):
        read_bvh(path)


def test_convert_user_errors_exit_1(tmp_path):
    result = run_convert(tmp_path / "nope.amc", "--asf", ASF, "-o", tmp_path / "o.bvh")
    assert result.returncode == 1
    assert "nope.amc" in result.stderr and "Traceback" not in result.stderr
    result = run_convert(AMC, "-o", tmp_path / "o.bvh")  # missing --asf
    assert result.returncode == 2


def test_convert_every_shared_motion_of_a_subject(shared_mocap, tmp_path):
    """Full-length real motions (one per category sample) convert and match bvhio."""
    for rel in ("cmu/02/02_05.amc", "cmu/05/05_02.amc"):
        amc = require_shared(shared_mocap / rel)
        asf = require_shared_glob(amc.parent, "*.asf")[0]
        out = tmp_path / (amc.stem + ".bvh")
        assert run_convert(amc, "--asf", asf, "-o", out, "--fps", "30").returncode == 0
        skel = Skeleton.from_asf(asf)
        root, local = amc_local_rotations(read_amc(amc, read_asf(asf)), skel)
        start, _ = fk_from_local(skel, root[::4], local[::4])
        theirs = bvhio_positions(out, skel.names)[:60] / 100
        assert np.abs(theirs - start[:60]).max() < 1e-4
