"""Sources: spec parsing, replay pacing/looping, the DepthAI frame path on a host-only
pipeline, OpenNI2 through its DummyDevice, and USB device listing."""

import itertools
import logging
import math
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from edgemocap import devices
from edgemocap.errors import ConfigError, MissingExtraError, SourceError
from edgemocap.frames import CameraIntrinsics
from edgemocap.recording import RecordingWriter
from edgemocap.sources import open_source, parse_source_spec
from edgemocap.sources.replay import ReplaySource

INTR = CameraIntrinsics(8, 6, 10.0, 10.0, 3.5, 2.5)


def make_recording(path, n=5, fps=50.0):
    with RecordingWriter(path, INTR, fps=fps) as writer:
        for i in range(n):
            writer.write(np.full((6, 8), 1.0 + 0.1 * i, np.float32), timestamp_s=i / fps)
    return path


# ------------------------------------------------------------------------------ specs


def test_parse_source_spec():
    assert parse_source_spec("replay:/a/b") == ("replay", "/a/b")
    assert parse_source_spec("depthai") == ("depthai", "")
    assert parse_source_spec("depthai:14442C10D13EABCE00") == ("depthai", "14442C10D13EABCE00")
    assert parse_source_spec("openni:rec.oni") == ("openni", "rec.oni")


def test_unknown_scheme_lists_the_valid_ones():
    with pytest.raises(SourceError) as info:
        open_source("kinect:0")
    message = str(info.value)
    assert "kinect:0" in message
    for scheme in ("replay:DIR", "depthai[:DEVICE_ID]", "openni[:URI"):
        assert scheme in message
    with pytest.raises(SourceError, match="replay needs a folder"):
        open_source("replay:")


def test_unknown_option_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="colour"):
        open_source(f"replay:{tmp_path}", colour=True)


# ------------------------------------------------------------------------------ replay


def test_replay_as_fast_as_possible(tmp_path):
    rec = make_recording(tmp_path / "rec", n=5)
    with open_source(f"replay:{rec}", realtime=False) as source:
        assert source.live is False and source.intrinsics == INTR and source.fps == 50.0
        t0 = time.monotonic()
        frames = list(source.frames())
        elapsed = time.monotonic() - t0
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert frames[3].depth[0, 0] == pytest.approx(1.3)
    assert elapsed < 0.5


def test_replay_realtime_paces_by_timestamps(tmp_path):
    rec = make_recording(tmp_path / "rec", n=6, fps=50.0)  # 0.1 s of recording
    with ReplaySource(rec, realtime=True) as source:
        assert source.live is True
        t0 = time.monotonic()
        stamps = []
        for frame in source.frames():
            stamps.append((time.monotonic() - t0, frame.timestamp_s))
    assert stamps[-1][0] >= 0.09  # frame 5 is due at 0.1 s
    for wall, ts in stamps:
        assert wall >= ts - 0.005


def test_replay_speed_and_fps_override(tmp_path):
    rec = make_recording(tmp_path / "rec", n=5, fps=50.0)
    with ReplaySource(rec, realtime=True, fps=10.0, speed=4.0) as source:
        t0 = time.monotonic()
        frames = list(source.frames())
        elapsed = time.monotonic() - t0
    assert [f.timestamp_s for f in frames] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert 0.09 <= elapsed < 0.5  # 0.4 s of stream at 4x


def test_replay_loop_keeps_indices_and_time_growing(tmp_path):
    rec = make_recording(tmp_path / "rec", n=3, fps=50.0)
    source = ReplaySource(rec, realtime=False, loop=True)
    with source:
        frames = []
        for frame in source.frames():
            frames.append(frame)
            if len(frames) == 8:
                source.request_stop()
    assert [f.index for f in frames] == list(range(8))
    stamps = [f.timestamp_s for f in frames]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert stamps[3] == pytest.approx(0.06)
    np.testing.assert_array_equal(frames[4].depth, frames[1].depth)


def test_replay_reports_skipped_frames(tmp_path):
    rec = make_recording(tmp_path / "rec", n=4)
    (rec / "depth" / "000002.png").write_bytes(b"garbage")
    with ReplaySource(rec, realtime=False) as source:
        indices = [f.index for f in source.frames()]
    assert indices == [0, 1, 3]
    assert [i for i, _ in source.skipped] == [2]


def test_replay_missing_folder_is_a_bad_file(tmp_path):
    from edgemocap.errors import BadFileError

    with pytest.raises(BadFileError, match="nope"):
        ReplaySource(tmp_path / "nope").open()


# ------------------------------------------------------------------------------ DepthAI


def _depthai():
    os.environ.setdefault("DEPTHAI_LEVEL", "error")
    return pytest.importorskip("depthai", reason="depthai (extra 'depthai') not installed")


K_TEST = [[400.0, 0.0, 4.0], [0.0, 410.0, 3.0], [0.0, 0.0, 1.0]]


def _host_pipeline_frames(dai, arrays, with_transformation=True, transformation_size=None):
    """Send uint16 arrays through a host-only pipeline; returns what frames_from_queue made."""
    from edgemocap.sources.depthai_source import frames_from_queue

    class DepthReplayNode(dai.node.ThreadedHostNode):
        def __init__(self):
            super().__init__()
            self.out = self.createOutput()

        def run(self):
            for seq, array in enumerate(arrays):
                frame = dai.ImgFrame()
                frame.setType(dai.ImgFrame.Type.RAW16)
                frame.setWidth(array.shape[1])
                frame.setHeight(array.shape[0])
                frame.setData(np.ascontiguousarray(array, dtype=np.uint16).view(np.uint8).ravel())
                if with_transformation:
                    w, h = transformation_size or (array.shape[1], array.shape[0])
                    frame.setTransformation(dai.ImgTransformation(w, h, K_TEST))
                frame.setSequenceNum(seq)
                frame.setTimestamp(dai.Clock.now())
                self.out.send(frame)
                time.sleep(0.005)

    out = []
    fallback = CameraIntrinsics(8, 6, 99.0, 98.0, 3.0, 2.0)
    with dai.Pipeline(False) as pipeline:
        node = pipeline.create(DepthReplayNode)
        queue = node.out.createOutputQueue(maxSize=8, blocking=True)
        pipeline.start()
        for frame in frames_from_queue(queue, lambda: len(out) >= len(arrays), fallback,
                                       timeout_s=0.5, max_silence_s=3.0):
            out.append(frame)  # noqa: PERF402 - the stop test reads out
        pipeline.stop()
        pipeline.wait()
    return out


def test_depthai_imgframe_conversion_on_a_host_pipeline():
    dai = _depthai()
    arrays = [np.arange(48, dtype=np.uint16).reshape(6, 8) * 1000 + i for i in range(3)]
    arrays[0][0, 0] = 0
    arrays[1][5, 7] = 65535
    frames = _host_pipeline_frames(dai, arrays)
    assert [f.index for f in frames] == [0, 1, 2]
    for frame, array in zip(frames, arrays):
        assert frame.depth.dtype == np.float32 and frame.depth.shape == (6, 8)
        np.testing.assert_allclose(frame.depth, array.astype(np.float64) * 0.001, rtol=1e-6)
    assert frames[0].depth[0, 0] == 0.0
    assert frames[1].depth[5, 7] == pytest.approx(65.535)
    assert frames[0].intrinsics == CameraIntrinsics(8, 6, 400.0, 410.0, 4.0, 3.0)
    assert frames[0].timestamp_s == 0.0
    assert 0.003 < frames[2].timestamp_s < 1.0
    assert frames[1].timestamp_s < frames[2].timestamp_s


def test_depthai_intrinsics_scaled_and_fallback():
    dai = _depthai()
    arrays = [np.full((6, 8), 1500, np.uint16)]
    # the transformation describes a 16x12 image: K is scaled to the 8x6 frame
    scaled = _host_pipeline_frames(dai, arrays, transformation_size=(16, 12))
    assert scaled[0].intrinsics == CameraIntrinsics(8, 6, 200.0, 205.0, 2.0, 1.5)
    # no transformation at all: the calibration fallback is used
    fallback = _host_pipeline_frames(dai, arrays, with_transformation=False)
    assert fallback[0].intrinsics.fx == 99.0
    np.testing.assert_allclose(fallback[0].depth, 1.5)


def test_depthai_no_device_is_a_fast_source_error(monkeypatch):
    _depthai()
    from edgemocap.config import DepthAIProfile
    from edgemocap.sources.depthai_source import DepthAISource

    monkeypatch.setenv("DEPTHAI_SEARCH_TIMEOUT", "300")
    source = DepthAISource(profile=DepthAIProfile(search_timeout_ms=300))
    t0 = time.monotonic()
    with pytest.raises(SourceError, match="cannot open an OAK device"):
        source.open()
    assert time.monotonic() - t0 < 8.0
    source.close()


def test_depthai_profile_by_name_and_missing_package(monkeypatch):
    from edgemocap.sources.depthai_source import DepthAISource

    source = open_source("depthai:1234", profile="oak-d-lite")
    assert isinstance(source, DepthAISource) and source.device_id == "1234"
    assert (source.profile.width, source.profile.height) == (640, 480)
    with pytest.raises(ConfigError, match="not found"):
        open_source("depthai", profile="no-such-profile")
    monkeypatch.setitem(sys.modules, "depthai", None)
    with pytest.raises(MissingExtraError, match=r"edgemocap\[depthai\]"):
        source.open()


# ------------------------------------------------------------------------------ OpenNI2


def _openni_or_skip():
    pytest.importorskip("openni", reason="the openni package (extra 'openni') is not installed")
    from edgemocap.sources.openni_source import initialize_openni2

    try:
        return initialize_openni2()
    except SourceError as exc:
        pytest.skip(f"libOpenNI2 not available ({exc}); run .ci/install-system-deps")


def _first_frames(source, n):
    """The first n frames of an opened-and-closed source."""
    frames = []
    with source:
        for frame in source.frames():
            frames.append(frame)
            if len(frames) == n:
                break
    return frames


def test_openni_dummy_device_frames(caplog):
    openni2 = _openni_or_skip()
    caplog.set_level(logging.WARNING)
    source = open_source("openni:Dummy")
    frames = _first_frames(source, 3)
    assert openni2.is_initialized()
    # the DummyDevice offers only 320x240@30 DEPTH_1_MM: the best mode is taken
    assert [f.depth.shape for f in frames] == [(240, 320)] * 3
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[0].timestamp_s == 0.0 and frames[1].timestamp_s > 0
    assert source.depth_unit_m == 0.001 and source.fps == 30.0
    expected_fx = 160.0 / math.tan(math.radians(58.5) / 2)
    assert frames[0].intrinsics.fx == pytest.approx(expected_fx)
    assert "field of view not available" in caplog.text
    assert all(f.depth.dtype == np.float32 and f.depth.max() > 0 for f in frames)


def test_openni_reopens_after_a_lost_device(monkeypatch):
    _openni_or_skip()
    from edgemocap.sources.openni_source import OpenNISource

    source = OpenNISource("Dummy")
    real_read = OpenNISource._read_one
    calls = {"n": 0}

    def flaky(self):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("USB transfer failed")
        return real_read(self)

    monkeypatch.setattr(OpenNISource, "_read_one", flaky)
    frames = _first_frames(source, 3)
    assert source.reopens == 1
    assert [f.index for f in frames] == [0, 1, 2]
    stamps = [f.timestamp_s for f in frames]
    assert stamps[0] < stamps[1] < stamps[2]


def test_openni_unknown_uri_is_a_source_error():
    _openni_or_skip()
    with pytest.raises(SourceError, match="cannot open no-such-device"):
        open_source("openni:no-such-device").open()
    with pytest.raises(SourceError, match="not found"):
        open_source("openni:/nonexistent/rec.oni").open()


def test_openni_missing_library_says_what_to_install(monkeypatch):
    pytest.importorskip("openni")
    from openni import openni2

    from edgemocap.sources import openni_source

    monkeypatch.setattr(openni2, "is_initialized", lambda: False)
    monkeypatch.setattr(openni_source, "REDIST_DIRS", ("/nonexistent",))
    monkeypatch.delenv("OPENNI2_REDIST64", raising=False)
    monkeypatch.delenv("OPENNI2_REDIST", raising=False)
    with pytest.raises(SourceError, match="apt-get install libopenni2-0 libopenni2-dev"):
        openni_source.initialize_openni2()


def test_openni_missing_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "openni", None)
    with pytest.raises(MissingExtraError, match=r"edgemocap\[openni\]"):
        open_source("openni").open()


def test_openni_mode_choice_and_fov_intrinsics():
    from edgemocap.config import OpenNIProfile
    from edgemocap.sources.openni_source import choose_mode, intrinsics_from_fov

    def mode(w, h, fps, fmt):
        return SimpleNamespace(resolutionX=w, resolutionY=h, fps=fps,
                               pixelFormat=SimpleNamespace(name="ONI_PIXEL_FORMAT_" + fmt))

    modes = [mode(320, 240, 30, "DEPTH_1_MM"), mode(640, 480, 30, "DEPTH_100_UM"),
             mode(640, 480, 30, "DEPTH_1_MM"), mode(1280, 1024, 30, "RGB888")]
    assert choose_mode(modes, OpenNIProfile()) is modes[2]
    best = choose_mode(modes[:2] + [mode(640, 480, 60, "DEPTH_1_MM")], OpenNIProfile())
    assert (best.resolutionX, best.fps) == (640, 30)
    assert choose_mode([modes[3]], OpenNIProfile()) is None
    intr = intrinsics_from_fov(640, 480, math.radians(90), math.radians(60))
    assert intr.fx == pytest.approx(320.0)
    assert intr.fy == pytest.approx(240.0 / math.tan(math.radians(30)))
    assert (intr.cx, intr.cy) == (319.5, 239.5)


# ------------------------------------------------------------------------------ devices


class FakeUsbDevice(SimpleNamespace):
    pass


def test_usb_listing_identifies_cameras(monkeypatch):
    import usb.core

    attached = [FakeUsbDevice(idVendor=0x03E7, idProduct=0x2485, bus=1, address=4),
                FakeUsbDevice(idVendor=0x1D27, idProduct=0x0601, bus=1, address=5),
                FakeUsbDevice(idVendor=0x045E, idProduct=0x02AE, bus=2, address=2),
                FakeUsbDevice(idVendor=0x046D, idProduct=0xC52B, bus=2, address=3)]  # a mouse
    monkeypatch.setattr(usb.core, "find", lambda **kw: iter(attached))
    found = devices.list_usb_devices(backend=object())
    assert [d.usb_id for d in found] == ["03e7:2485", "1d27:0601", "045e:02ae"]
    assert [d.source for d in found][:2] == ["depthai", "openni"]
    assert found[2].source.startswith("not supported")
    table = devices.format_table(found)
    assert "03e7:2485" in table and "Kinect v1" in table and "c52b" not in table


def test_usb_id_table_covers_the_known_families():
    assert devices.identify(0x03E7, 0xF63B)[1] == "depthai"
    assert devices.identify(0x03E7, 0x1234)[1] == "depthai"  # PID changes while booting
    assert devices.identify(0x8086, 0x0B07)[0] == "Intel RealSense D435"
    assert devices.identify(0x2BC5, 0x0401)[1].startswith("openni")
    assert devices.identify(0x045E, 0x02D8)[1].startswith("not supported")
    assert devices.identify(0x8086, 0x1234) is None


def test_no_usb_backend_is_a_source_error(monkeypatch):
    import usb.backend.libusb1

    monkeypatch.setitem(sys.modules, "libusb_package", None)
    monkeypatch.setattr(usb.backend.libusb1, "get_backend", lambda *a, **k: None)
    with pytest.raises(SourceError, match=r"no USB backend \(pip install 'edgemocap\[usb\]' or "
                                          r"apt-get install libusb-1.0-0\)"):
        devices.usb_backend()


def test_devices_cli_prints_a_table(monkeypatch, capsys):
    from edgemocap.cli import main

    fake = [devices.FoundDevice(0x1D27, 0x0609, "PrimeSense PS1080 (Carmine / Xtion)",
                                "openni", "bus 1 addr 2", "usb")]
    monkeypatch.setattr(devices, "list_usb_devices", lambda: fake)
    monkeypatch.setattr(devices, "list_depthai", lambda: [
        devices.FoundDevice(None, None, "Luxonis OAK (X_LINK_UNBOOTED)", "depthai:1944301",
                            "1944301", "depthai")])
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "1d27:0609" in out and "openni" in out and "depthai:1944301" in out

    def no_backend():
        raise SourceError(devices.NO_BACKEND_MESSAGE)

    monkeypatch.setattr(devices, "list_usb_devices", no_backend)
    monkeypatch.setattr(devices, "list_depthai", list)
    assert main(["devices"]) == 1
    assert "no USB backend" in capsys.readouterr().err


def test_record_cli_from_a_replay(tmp_path, capsys):
    from edgemocap.cli import main
    from edgemocap.recording import RecordingReader

    rec = make_recording(tmp_path / "rec", n=6)
    out = tmp_path / "copy"
    assert main(["record", "--source", f"replay:{rec}", "-o", str(out), "--frames", "4",
                 "--fast"]) == 0
    copy = RecordingReader(out)
    assert len(copy) == 4 and copy.intrinsics == INTR
    assert copy.device == f"replay:{rec}"
    np.testing.assert_allclose(copy.read(3).depth, 1.3, atol=1e-6)
    assert main(["record", "--source", f"replay:{rec}", "-o", str(out)]) == 1
    assert "not empty" in capsys.readouterr().err
    assert Path(out, "camera.json").is_file()
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    assert main(["record", "--source", f"replay:{rec}", "-o", str(a_file)]) == 1
    assert "exists and is not a folder" in capsys.readouterr().err  # was a traceback
