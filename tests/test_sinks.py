"""Sinks: JSONL records, VMC bundles and the handedness conversion, the BVH TCP stream, the
kill-safe BVH file (read back with bvhio)."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation

import edgemocap
from edgemocap.bvh import BvhLayout, read_bvh
from edgemocap.frames import BODY_PARTS, Markers, PoseResult
from edgemocap.sinks.bvh_file import COUNT_WIDTH, BvhFileSink
from edgemocap.sinks.bvh_stream import BvhStreamSink
from edgemocap.sinks.jsonl import JsonlSink, pose_record
from edgemocap.sinks.vmc import (
    UNITY_BONES,
    VmcSink,
    quaternion_xyzw,
    resolve_unity_bones,
    to_unity_position,
    to_unity_rotation,
    unity_bone_poses,
)
from edgemocap.skeleton.kinematics import forward_kinematics
from edgemocap.skeleton.pose import dof_index

ASF = Path(edgemocap.__file__).parent / "data" / "demo_subject.asf"
M = np.diag([-1.0, 1.0, 1.0])



def result(frame, ok=True, pose=None, world=None, **kw):
    if ok and pose is None:
        pose = np.zeros(36)
        pose[:3] = [0.1 * frame, 0.9, 2.0]
    return PoseResult(frame=frame, t=frame / 30.0, ok=ok, pose=pose if ok else None,
                      world_from_camera=np.eye(4) if world is None else world, **kw)


def quat_matrix(q):
    """The standard (handedness-free) matrix of a unit quaternion x, y, z, w."""
    return Rotation.from_quat(q).as_matrix()


# ------------------------------------------------------------------------------ JSONL


def test_jsonl_records_follow_the_contract(tmp_path):
    present = np.zeros(15, bool)
    present[0] = True
    positions = np.full((15, 3), np.nan)
    positions[0] = [0.1, -0.5, 2.0]
    markers = Markers(positions, present, present.astype(float))
    ok = PoseResult(frame=3, t=0.1, ok=True, pose=np.zeros(36),
                    joints={"root": np.array([0.0, 1.0, 2.0]), "lfemur": [1, 2, np.nan]},
                    angles_deg={"lradius": np.array([12.5])}, markers=markers,
                    timings_ms={"total": 7.25, "forest": 3.0})
    lost = PoseResult(frame=4, t=0.133, ok=False, state="no_person")
    path = tmp_path / "out" / "poses.jsonl"
    with JsonlSink(path) as sink:
        sink.write(ok)
        # flushed per frame: readable while the sink is open
        assert len(path.read_text().splitlines()) == 1
        sink.write(lost)
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(lines) == 2 and sink.frames == 2
    first, second = lines
    assert first["frame"] == 3 and first["ok"] is True and first["t"] == 0.1
    assert first["joints"] == {"root": [0.0, 1.0, 2.0], "lfemur": [1.0, 2.0, None]}
    assert first["angles"] == {"lradius": [12.5]}
    assert list(first["markers"]) == list(BODY_PARTS)
    assert first["markers"]["head"] == [0.1, -0.5, 2.0] and first["markers"]["neck"] is None
    assert first["ms"]["total"] == 7.25 and first["ms"]["solve"] == 0.0
    assert set(first["ms"]) == {"segment", "forest", "markers", "knn", "prior", "solve", "total"}
    assert first["world_from_camera"] == np.eye(4).tolist()
    assert second["ok"] is False and "joints" not in second and "angles" not in second
    assert all(v is None for v in second["markers"].values())
    assert second["state"] == "no_person"


def test_pose_record_is_plain_json():
    record = pose_record(PoseResult(frame=np.int64(2), t=np.float32(0.5), ok=True,
                                    joints={"root": np.zeros(3, np.float32)}, angles_deg={}))
    assert json.loads(json.dumps(record, allow_nan=False))["frame"] == 2


# ------------------------------------------------------------------------------ VMC handedness


def test_rotation_about_y_mirrors_into_unity():
    ours = Rotation.from_euler("y", 90, degrees=True).as_matrix()  # right-handed, +90 deg
    assert ours @ [1, 0, 0] == pytest.approx([0, 0, -1])
    q = to_unity_rotation(ours)
    # mirroring X flips the sense of a rotation about Y: (x, y, z, w) -> (x, -y, -z, w)
    assert q == pytest.approx([0.0, -np.sqrt(0.5), 0.0, np.sqrt(0.5)])
    unity = quat_matrix(q)
    for v in np.eye(3):
        # Unity's rotation maps the mirrored vector to the mirror of our rotated vector
        assert unity @ to_unity_position(v) == pytest.approx(to_unity_position(ours @ v))
    # our x axis (performer's left in CMU) is Unity's -X; it turns to -Z in both frames
    assert unity @ [-1, 0, 0] == pytest.approx([0, 0, -1])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1))
def test_mirror_conversion_property(values):
    rot = Rotation.from_quat(values).as_matrix()
    q = to_unity_rotation(rot)
    assert np.linalg.norm(q) == pytest.approx(1.0) and q[3] >= 0
    np.testing.assert_allclose(quat_matrix(q), M @ rot @ M, atol=1e-9)
    x, y, z, w = quaternion_xyzw(rot)
    closed_form = np.array([x, -y, -z, w])
    np.testing.assert_allclose(np.abs(q @ closed_form), 1.0, atol=1e-9)


def test_quaternion_matches_scipy_for_awkward_rotations():
    for rot in [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                np.diag([-1.0, -1, 1]), Rotation.from_euler("xyz", [179, 2, -90],
                                                            degrees=True).as_matrix()]:
        q = quaternion_xyzw(rot)
        np.testing.assert_allclose(quat_matrix(q), rot, atol=1e-9)


def test_unity_bone_mapping(skeleton):
    bones = resolve_unity_bones(skeleton.names)
    names = [u for u, _, _ in bones]
    assert len(bones) == len(UNITY_BONES) == 21
    assert names[0] == "Hips" and skeleton.names[bones[0][1]] == "root"
    mapping = {u: skeleton.names[b] for u, b, _ in bones}
    assert mapping["LeftUpperArm"] == "lhumerus" and mapping["RightLowerLeg"] == "rtibia"
    assert mapping["Chest"] == "upperback" and mapping["Neck"] == "lowerneck"
    assert mapping["LeftHand"] == "lwrist" and mapping["LeftShoulder"] == "lclavicle"


def test_unity_local_rotations_from_fk(skeleton):
    bones = resolve_unity_bones(skeleton.names)
    zero = forward_kinematics(skeleton, np.zeros(36))
    poses = unity_bone_poses(zero.bone_start, zero.bone_rotation, bones)
    for name, (_, q) in poses.items():
        assert q == pytest.approx([0, 0, 0, 1]), name  # T-pose: all identity
    # the left upper arm starts on the performer's left: Unity -X
    assert poses["LeftUpperArm"][0][0] < 0 and poses["RightUpperArm"][0][0] > 0
    pose = np.zeros(36)
    pose[dof_index("lhumerus", "rz")] = np.radians(-40)
    pose[dof_index("lradius", "rx")] = np.radians(30)
    fk = forward_kinematics(skeleton, pose)
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # camera y down
    moved = unity_bone_poses(fk.bone_start, fk.bone_rotation, bones, tilt)
    i_hum, i_rad = skeleton.index("lhumerus"), skeleton.index("lradius")
    expected_local = fk.bone_rotation[i_hum].T @ fk.bone_rotation[i_rad]
    np.testing.assert_allclose(quat_matrix(moved["LeftLowerArm"][1]), M @ expected_local @ M,
                               atol=1e-9)
    # the world transform lands on Hips only
    np.testing.assert_allclose(quat_matrix(moved["Hips"][1]), M @ tilt[:3, :3] @ M, atol=1e-9)
    assert moved["Spine"][1] == pytest.approx([0, 0, 0, 1])


# ------------------------------------------------------------------------------ VMC over UDP


def _osc_messages(dgram):
    bundle = OscBundle(dgram)
    return [(m.address, list(m.params)) for m in bundle]


def test_vmc_sends_one_bundle_per_frame(skeleton):
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(2.0)
    port = receiver.getsockname()[1]
    with VmcSink(skeleton, "127.0.0.1", port) as sink:
        sink.write(result(0))
        sink.write(result(1, ok=False))
    first = _osc_messages(receiver.recvfrom(65536)[0])
    second = _osc_messages(receiver.recvfrom(65536)[0])
    receiver.close()
    addresses = [a for a, _ in first]
    assert addresses[:3] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    bones = {p[0]: p[1:] for a, p in first if a == "/VMC/Ext/Bone/Pos"}
    assert set(bones) == {u for u, _, _ in UNITY_BONES}
    assert all(len(v) == 7 for v in bones.values())
    assert bones["Hips"][:3] == pytest.approx([0.0, 0.9, 2.0])  # frame 0 root, X mirrored
    assert first[0][1] == [1, 3, 0, 1]
    # a frame without a pose: OK (tracking 0), T, Root only
    assert [a for a, _ in second] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    assert second[0][1][3] == 0 and second[1][1][0] == pytest.approx(1 / 30.0)
    assert sink.frames == 2


def test_vmc_with_a_python_osc_server(skeleton):
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer

    got = []
    lock = threading.Lock()

    def handler(address, *args):
        with lock:
            got.append((address, args))

    dispatcher = Dispatcher()
    dispatcher.map("/VMC/Ext/*", handler)
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        pose = np.zeros(36)
        pose[dof_index("lfemur", "rx")] = np.radians(-45)
        with VmcSink(skeleton, "127.0.0.1", server.server_address[1]) as sink:
            for i in range(3):
                sink.write(result(i, pose=pose))
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            with lock:
                if sum(a == "/VMC/Ext/T" for a, _ in got) == 3 and len(got) >= 3 * 24:
                    break
            time.sleep(0.01)
    finally:
        server.shutdown()
        server.server_close()
    counts = {}
    for address, _ in got:
        counts[address] = counts.get(address, 0) + 1
    assert counts == {"/VMC/Ext/OK": 3, "/VMC/Ext/T": 3, "/VMC/Ext/Root/Pos": 3,
                      "/VMC/Ext/Bone/Pos": 3 * 21}
    leg = next(args for address, args in got if address == "/VMC/Ext/Bone/Pos"
           and args[0] == "LeftUpperLeg")
    fk = forward_kinematics(skeleton, pose)
    local = fk.bone_rotation[skeleton.index("root")].T @ fk.bone_rotation[skeleton.index(
        "lfemur")]
    np.testing.assert_allclose(quat_matrix(leg[4:8]), M @ local @ M, atol=1e-6)
    assert not np.allclose(local, np.eye(3))


def test_vmc_receiver_not_listening_raises_from_write(skeleton):
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody listens there now
    errors = 0
    with VmcSink(skeleton, "127.0.0.1", port) as sink:
        for i in range(6):
            try:
                sink.write(result(i))
            except ConnectionRefusedError as exc:
                errors += 1
                assert f"no VMC receiver listening at 127.0.0.1:{port}" in str(exc)
            time.sleep(0.01)
    assert errors >= 1
    assert sink.frames + errors == 6


# ------------------------------------------------------------------------------ BVH stream


def _read_exactly(sock, n, timeout=2.0) -> bytes:
    sock.settimeout(timeout)
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            break
        data += chunk
    return data


def test_bvh_stream_sends_hierarchy_then_lines(skeleton):
    layout = BvhLayout.from_skeleton(skeleton, "cm")
    expected_hierarchy = layout.hierarchy_text().encode()
    with BvhStreamSink(layout, "127.0.0.1", 0) as sink:
        host, port = sink.address
        assert host == "127.0.0.1" and port > 0
        client = socket.create_connection((host, port))
        assert _read_exactly(client, len(expected_hierarchy)) == expected_hierarchy
        deadline = time.monotonic() + 2.0
        while sink.client_count < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(3):
            sink.write(result(i))
        sink.write(result(3, ok=False))
        body = b""
        client.settimeout(2.0)
        while body.count(b"||\n") < 4:
            chunk = client.recv(65536)
            assert chunk, "stream closed early"
            body += chunk
        client.close()
        lines = body.decode().splitlines()
        assert len(lines) == 4
        for line in lines:
            tokens = line.split()
            assert tokens[:2] == ["0", "edgemocap"] and tokens[-1] == "||"
            assert len(tokens) == layout.channel_count + 3
        # root X position in cm, and the not-ok frame repeats the last pose
        assert float(lines[2].split()[2]) == pytest.approx(20.0)
        assert lines[3].split()[2:] == lines[2].split()[2:]
        # a client that went away is dropped without failing the sink
        deadline = time.monotonic() + 2.0
        i = 4
        while sink.client_count and time.monotonic() < deadline:
            sink.write(result(i))
            i += 1
            time.sleep(0.005)
        assert sink.client_count == 0 and sink.frames == i


def test_bvh_stream_binds_only_the_configured_address(skeleton):
    layout = BvhLayout.from_skeleton(skeleton, "m")
    with BvhStreamSink(layout, "127.0.0.1", 0) as sink:
        assert sink.address[0] == "127.0.0.1"


# ------------------------------------------------------------------------------ BVH file


def _bvhio_positions(path, frame):
    import bvhio

    root = bvhio.readAsHierarchy(str(path))
    root.loadPose(frame)
    return {joint.Name: np.array(joint.PositionWorld) for joint, _, _ in root.layout()}


def test_bvh_file_round_trip_with_bvhio(skeleton, tmp_path):
    layout = BvhLayout.from_skeleton(skeleton, "cm")
    rng = np.random.default_rng(3)
    poses = []
    path = tmp_path / "out.bvh"
    world = np.eye(4)
    world[:3, 3] = [0.0, 1.0, 0.0]
    with BvhFileSink(path, layout, fps=30.0) as sink:
        for i in range(5):
            pose = np.zeros(36)
            pose[:3] = [0.1 * i, 0.0, 2.0]
            pose[6:] = rng.uniform(-0.3, 0.3, 30)
            poses.append(pose)
            sink.write(result(i, pose=pose, world=world))
            assert read_bvh(path).motion.shape[0] == i + 1  # valid after every frame
        sink.write(result(5, ok=False))
    text = path.read_text()
    assert f"Frames: {6:0{COUNT_WIDTH}d}" in text
    parsed = read_bvh(path)
    assert parsed.motion.shape == (6, layout.channel_count)
    np.testing.assert_array_equal(parsed.motion[5], parsed.motion[4])
    assert parsed.frame_time == pytest.approx(1 / 30.0)
    for frame in (0, 4):
        fk = forward_kinematics(skeleton, poses[frame])
        got = _bvhio_positions(path, frame)
        for b, name in enumerate(skeleton.names):
            # the pose is already in the world frame: world_from_camera must not move it again
            expected = fk.bone_start[b] * 100.0
            np.testing.assert_allclose(got[name], expected, atol=0.1, err_msg=name)  # 1 mm


KILL_SCRIPT = r"""
import sys, time
import numpy as np
from edgemocap.bvh import BvhLayout
from edgemocap.frames import PoseResult
from edgemocap.skeleton.skeleton import Skeleton
from edgemocap.sinks.bvh_file import BvhFileSink
layout = BvhLayout.from_skeleton(Skeleton.from_asf(sys.argv[1]), "cm")
sink = BvhFileSink(sys.argv[2], layout, fps=60.0, fsync_on_close=False)
sink.open()
i = 0
while True:
    pose = np.zeros(36); pose[:3] = [0.01 * i, 1.0, 2.0]; pose[10] = 0.001 * i
    sink.write(PoseResult(frame=i, t=i / 60.0, ok=True, pose=pose))
    if i == 20:
        print("ready", flush=True)
    i += 1
"""


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_bvh_file_valid_after_the_process_is_killed(skeleton, tmp_path, how):
    path = tmp_path / "killed.bvh"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(ASF), str(path)],
                            stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "NUMBA_DISABLE_JIT": "0"})
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.05)
        proc.send_signal(how)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    parsed = read_bvh(path)
    n = parsed.motion.shape[0]
    assert n > 20
    import bvhio

    container = bvhio.readAsBvh(str(path))
    assert container.FrameCount == n
    # frames are the ones written, in order
    np.testing.assert_allclose(parsed.motion[:, 0], np.arange(n) * 1.0, atol=1e-4)
