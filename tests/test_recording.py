"""The recording folder format: writer, reader, validation, damaged frames."""

import json

import numpy as np
import pytest
from PIL import Image

from edgemocap.errors import BadFileError
from edgemocap.frames import CameraIntrinsics
from edgemocap.recording import (
    RecordingReader,
    RecordingWriter,
    depth_to_units,
    read_camera_json,
    uint16_png_image,
)

INTR = CameraIntrinsics(16, 12, 20.0, 21.0, 7.5, 5.5)


def make_recording(path, n=5, fps=30.0, labels=False, truth=False):
    rng = np.random.default_rng(1)
    frames = []
    with RecordingWriter(path, INTR, fps=fps, device="test") as writer:
        for i in range(n):
            depth = rng.uniform(0.5, 4.0, (12, 16)).astype(np.float32)
            depth[0, 0] = 0.0
            lab = (np.arange(16 * 12).reshape(12, 16) % 16).astype(np.uint8) if labels else None
            tr = {"joints": {"root": [0.0, 1.0, 2.0 + i]}} if truth else None
            writer.write(depth, lab, tr, timestamp_s=0.1 * i)
            frames.append(depth)
    return frames


def test_uint16_png_round_trip_is_bit_exact_up_to_65535(tmp_path):
    units = np.arange(16 * 12, dtype=np.uint32).reshape(12, 16) * 343 % 65536
    units = units.astype(np.uint16)
    units[0, :4] = [0, 1, 65534, 65535]
    with RecordingWriter(tmp_path / "rec", INTR) as writer:
        writer.write(units.astype(np.float64) * 0.001)
    reader = RecordingReader(tmp_path / "rec")
    np.testing.assert_array_equal(reader.read_units(0), units)
    frame = reader.read(0)
    assert frame.depth.dtype == np.float32
    np.testing.assert_allclose(frame.depth, units * 0.001, rtol=1e-6)
    assert frame.depth[0, 0] == 0.0 and frame.depth[0, 3] == pytest.approx(65.535)
    with Image.open(tmp_path / "rec" / "depth" / "000000.png") as image:
        assert image.mode == "I;16"


def test_depth_to_units_maps_invalid_to_zero():
    depth = np.array([[np.nan, np.inf, -1.0, 0.0, 0.0014, 70.0, 1.2345]])
    np.testing.assert_array_equal(depth_to_units(depth, 0.001), [[0, 0, 0, 0, 1, 0, 1234]])


def test_write_read_with_labels_truth_and_timestamps(tmp_path):
    frames = make_recording(tmp_path / "rec", n=4, labels=True, truth=True)
    reader = RecordingReader(tmp_path / "rec")
    assert len(reader) == 4
    assert reader.intrinsics == INTR and reader.device == "test" and reader.fps == 30.0
    got = list(reader)
    assert [f.index for f in got] == [0, 1, 2, 3]
    assert [f.timestamp_s for f in got] == pytest.approx([0.0, 0.1, 0.2, 0.3])
    for f, depth in zip(got, frames):
        np.testing.assert_allclose(f.depth, depth, atol=0.0005 + 1e-6)
        assert f.labels is not None and f.labels.dtype == np.uint8 and f.labels[0, 5] == 5
        assert f.truth["frame"] == f.index
    assert got[2].truth["joints"]["root"] == [0.0, 1.0, 4.0]
    assert reader.skipped == []
    # no temporary files left behind
    assert not list((tmp_path / "rec").rglob("*.tmp"))


def test_camera_json_matches_the_contract(tmp_path):
    make_recording(tmp_path / "rec", n=1)
    camera = json.loads((tmp_path / "rec" / "camera.json").read_text())
    assert camera == {"format": "edgemocap-recording", "version": 1, "width": 16, "height": 12,
                      "fx": 20.0, "fy": 21.0, "cx": 7.5, "cy": 5.5, "depth_unit_m": 0.001,
                      "fps": 30.0, "device": "test"}


def test_missing_camera_json_names_the_file(tmp_path):
    (tmp_path / "rec" / "depth").mkdir(parents=True)
    with pytest.raises(BadFileError, match="camera.json"):
        RecordingReader(tmp_path / "rec")
    with pytest.raises(BadFileError, match="not found"):
        RecordingReader(tmp_path / "nothing")


@pytest.mark.parametrize("change, message", [
    ({"format": "other"}, "unknown format"),
    ({"version": 2}, "version"),
    ({"fx": -1.0}, "'fx'"),
    ({"width": "640"}, "'width'"),
    ({"depth_unit_m": 0}, "depth_unit_m"),
    ({"cx": None}, "'cx'"),
])
def test_bad_camera_json_fields(tmp_path, change, message):
    make_recording(tmp_path / "rec", n=1)
    path = tmp_path / "rec" / "camera.json"
    camera = json.loads(path.read_text())
    camera.update(change)
    path.write_text(json.dumps(camera))
    with pytest.raises(BadFileError, match=message) as info:
        read_camera_json(path)
    assert str(path) in str(info.value)


def test_camera_json_not_json(tmp_path):
    make_recording(tmp_path / "rec", n=1)
    (tmp_path / "rec" / "camera.json").write_text("{not json")
    with pytest.raises(BadFileError, match="camera.json"):
        RecordingReader(tmp_path / "rec")


def test_8bit_png_in_depth_is_rejected_naming_the_file(tmp_path):
    make_recording(tmp_path / "rec", n=3)
    bad = tmp_path / "rec" / "depth" / "000000.png"
    Image.fromarray(np.zeros((12, 16), np.uint8), mode="L").save(bad)
    with pytest.raises(BadFileError, match="16-bit") as info:
        RecordingReader(tmp_path / "rec")
    assert "000000.png" in str(info.value)


def test_wrong_size_first_frame_is_rejected(tmp_path):
    make_recording(tmp_path / "rec", n=3)
    bad = tmp_path / "rec" / "depth" / "000000.png"
    uint16_png_image(np.zeros((10, 16), np.uint16)).save(bad)
    with pytest.raises(BadFileError, match="000000.png.*size 16x10"):
        RecordingReader(tmp_path / "rec")


def test_damaged_frames_are_skipped_and_reported(tmp_path):
    make_recording(tmp_path / "rec", n=6)
    depth_dir = tmp_path / "rec" / "depth"
    (depth_dir / "000001.png").write_bytes(b"this is not a png at all")
    data = (depth_dir / "000003.png").read_bytes()
    (depth_dir / "000003.png").write_bytes(data[: len(data) // 2])  # truncated
    uint16_png_image(np.zeros((12, 8), np.uint16)).save(depth_dir / "000004.png")  # wrong size
    reader = RecordingReader(tmp_path / "rec")
    assert [f.index for f in reader] == [0, 2, 5]
    assert [i for i, _ in reader.skipped] == [1, 3, 4]
    assert "000001.png" in reader.skipped[0][1] and "unreadable" in reader.skipped[0][1]
    assert "size 8x12" in reader.skipped[2][1]
    with pytest.raises(BadFileError, match="000003.png"):
        reader.read(3)


def test_consistent_mismatch_is_a_recording_error(tmp_path):
    make_recording(tmp_path / "rec", n=6)
    depth_dir = tmp_path / "rec" / "depth"
    for i in (2, 3, 4):
        Image.fromarray(np.zeros((12, 16), np.uint8), mode="L").save(depth_dir / f"{i:06d}.png")
    reader = RecordingReader(tmp_path / "rec")
    with pytest.raises(BadFileError, match="000004.png"):
        list(reader)


def test_interrupted_recording_stays_readable(tmp_path):
    make_recording(tmp_path / "rec", n=4)
    rec = tmp_path / "rec"
    # what a kill during frame 4 and during the csv append leaves behind
    (rec / "depth" / ".000004.png.tmp").write_bytes(b"\x89PNG partial")
    with open(rec / "frames.csv", "a") as f:
        f.write("3,0.3")  # no newline: never mind, row 3 already exists
        f.write("\n4,")
    reader = RecordingReader(rec)
    assert len(reader) == 4
    assert [f.index for f in reader] == [0, 1, 2, 3]
    assert reader.timestamp(3) == pytest.approx(0.3)


def test_missing_frame_file_inside_the_range_is_skipped(tmp_path):
    make_recording(tmp_path / "rec", n=4)
    (tmp_path / "rec" / "depth" / "000002.png").unlink()
    (tmp_path / "rec" / "frames.csv").unlink()  # timestamps fall back to index / fps
    reader = RecordingReader(tmp_path / "rec")
    frames = list(reader)
    assert [f.index for f in frames] == [0, 1, 3]
    assert frames[2].timestamp_s == pytest.approx(3 / 30.0)
    assert reader.skipped[0][0] == 2 and "missing" in reader.skipped[0][1]


def test_writer_rejects_wrong_shapes(tmp_path):
    with RecordingWriter(tmp_path / "rec", INTR) as writer:
        with pytest.raises(ValueError, match="shape"):
            writer.write(np.zeros((4, 4)))
        with pytest.raises(ValueError, match="labels"):
            writer.write(np.zeros((12, 16)), labels=np.zeros((12, 16), np.int32))
