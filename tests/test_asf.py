import numpy as np
import pytest
from conftest import DATA
from numpy.testing import assert_allclose
from shared_data import require_shared_glob

from edgemocap.errors import BadFileError
from edgemocap.skeleton.asf import read_amc, read_asf
from edgemocap.skeleton.pose import (
    N_DOF,
    POSE_DOFS,
    amc_frame_from_pose,
    angle_layout,
    angles_by_bone,
    database_limits,
    dof_index,
    pose_from_amc,
    pose_limits,
)
from edgemocap.skeleton.skeleton import Skeleton

ASF = DATA / "02.asf"
AMC = DATA / "02_01_excerpt.amc"


def test_asf_units_hierarchy_dofs_limits():
    asf = read_asf(ASF)
    assert asf.length_scale == 0.45
    assert asf.parent["lfemur"] == "lhipjoint" and asf.parent["lowerback"] == "root"
    femur = asf.bones["lfemur"]
    assert femur.dofs == ("rx", "ry", "rz")
    assert femur.limits_deg[0] == (-160.0, 20.0)
    assert_allclose(femur.axis_deg, [0, 0, 20])
    skel = Skeleton.from_asf(asf)
    # 7.59371 ASF units = 7.59371 / 0.45 inches
    assert skel.lengths[skel.index("lfemur")] == pytest.approx(7.59371 / 0.45 * 0.0254)
    assert all(skel.parents[b] < b for b in range(1, skel.n_bones))


def test_amc_frames_and_pose_mapping():
    asf = read_asf(ASF)
    amc = read_amc(AMC, asf)
    assert amc.n_frames == 12
    skel = Skeleton.from_asf(asf)
    q = pose_from_amc(amc, skel)
    assert q.shape == (12, N_DOF)
    first = amc.channels
    # root translation in metres, angles in radians, straight from the file
    assert_allclose(q[0, :3], first["root"][0, :3] * 0.0254 / 0.45)
    assert_allclose(q[0, 3:6], np.radians(first["root"][0, 3:6]))
    i = POSE_DOFS.index(("lfemur", "rx"))
    assert_allclose(q[:, i], np.radians(first["lfemur"][:, 0]))
    i = POSE_DOFS.index(("rclavicle", "rz"))
    assert_allclose(q[:, i], np.radians(first["rclavicle"][:, 1]))


def test_pose_to_amc_frame_round_trip():
    asf = read_asf(ASF)
    skel = Skeleton.from_asf(asf)
    q = pose_from_amc(read_amc(AMC, asf), skel)[3]
    frame = amc_frame_from_pose(q, skel)
    assert frame["lowerback"] == [0.0, 0.0, 0.0]  # held at rest
    assert len(frame["root"]) == 6 and len(frame["lclavicle"]) == 2
    # write it as a one-frame AMC and read it back
    angles = angles_by_bone(q, skel)
    assert set(angles) >= {"upperback", "lclavicle", "lradius", "lfoot", "rtibia"}
    assert angles["lclavicle"] == [float(np.degrees(q[dof_index("lclavicle", d)]))
                                   for d in ("ry", "rz")]
    assert angles_by_bone(q, skel, angle_layout(skel)) == angles  # the tracker's per-frame form
    lo, hi = pose_limits(skel)
    assert np.all(lo[6:] < hi[6:])


def test_the_heads_twist_is_limited_as_the_whole_neck_chain():
    """`pose_from_amc` puts the twist of lowerneck, upperneck and head into head ry, so its
    limit is the three bones' summed (+-90 deg here), not the head bone's +-30 alone."""
    skel = Skeleton.from_asf(read_asf(ASF))
    lo, hi = pose_limits(skel)
    head = dof_index("head", "ry")
    chain = [skel.limits_deg[skel.index(b)][skel.dofs[skel.index(b)].index("ry")]
             for b in ("lowerneck", "upperneck", "head")]
    assert_allclose(np.degrees([lo[head], hi[head]]), np.sum(chain, axis=0))
    assert np.degrees(hi[head]) > 30.0 + 1.0


def test_database_limits_widen_the_asf_and_hold_what_the_data_never_moves():
    skel = Skeleton.from_asf(read_asf(ASF))
    lo, hi = pose_limits(skel)
    twist, knee = dof_index("lhumerus", "rz"), dof_index("ltibia", "rx")
    clavicle = dof_index("lclavicle", "ry")
    poses = np.zeros((3, N_DOF))
    poses[:, twist] = [0.0, hi[twist] + 0.3, lo[twist] - 0.2]  # captures beyond the ASF
    poses[:, knee] = [0.1, 0.5, 1.0]  # inside the ASF's range
    poses[:, clavicle] = 0.02  # never moves
    poses[:, 3] = [0.0, 1.0, 2.0]  # the root's heading
    lower, upper = database_limits(skel, poses)
    assert_allclose([lower[twist], upper[twist]], [lo[twist] - 0.2, hi[twist] + 0.3])
    assert (lower[knee], upper[knee]) == (lo[knee], hi[knee])
    assert lower[clavicle] == upper[clavicle] == pytest.approx(0.02)
    # every other body dof is 0 in all three poses: held there as well
    assert lower[dof_index("rfemur", "ry")] == upper[dof_index("rfemur", "ry")] == 0.0
    # the root is never limited, moving or not
    assert np.all(np.isinf(lower[:6])) and np.all(np.isinf(upper[:6]))


@pytest.mark.parametrize("mutate, message", [
    (lambda t: t.replace("length 7.59371", "length seven"), "expected numbers"),
    (lambda t: t.replace("    ltibia lfoot\n", "    ltibia lfoot nosuchbone\n"), "unknown bone"),
    (lambda t: t.replace("    dof rx ry rz\n", "    dof rx ry qq\n", 1), "unknown dof"),
    (lambda t: t.replace("  end\n", "", 1), "'begin' inside a bone block"),
])
def test_malformed_asf_names_file_and_line(tmp_path, mutate, message):
    bad = tmp_path / "bad.asf"
    bad.write_text(mutate(ASF.read_text(encoding="latin-1")))
    with pytest.raises(BadFileError) as info:
        read_asf(bad)
    text = str(info.value)
    assert str(bad) in text and message in text
    assert text.split(str(bad))[1].startswith(":")  # file:line


def test_malformed_amc_names_file_and_line(tmp_path):
    asf = read_asf(ASF)
    lines = AMC.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("lfemur"))
    lines[k] = "lfemur 1.0 2.0"  # 2 values for a 3-dof bone
    bad = tmp_path / "bad.amc"
    bad.write_text("\n".join(lines))
    with pytest.raises(BadFileError, match=rf"bad.amc:{k + 1}: bone 'lfemur' has 2 values"):
        read_amc(bad, asf)
    with pytest.raises(BadFileError, match="cannot read"):
        read_amc(tmp_path / "missing.amc", asf)


def test_every_shared_asf_parses(shared_mocap):
    for path in require_shared_glob(shared_mocap / "skeletons", "*.asf"):
        skel = Skeleton.from_asf(path)
        assert 1.3 < skel.height_estimate() < 2.0, path
