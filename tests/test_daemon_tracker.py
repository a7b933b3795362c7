"""The daemon with the real tracker (not a test double) on a rendered recording."""

import json
import logging
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np

from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.bvh import read_bvh
from edgemocap.config import load_daemon_config
from edgemocap.daemon import Daemon
from edgemocap.evaluation import frame_camera
from edgemocap.recording import RecordingWriter

DATA = Path(str(resources.files("edgemocap") / "data"))


def test_daemon_runs_real_tracker_on_replay(tmp_path, caplog):
    """Pipelined (the default: frames labelled on a thread of their own) and not: the same
    records but for the timings."""
    scene = prepare_motion(DATA / "demo_walk.amc", DATA / "demo_subject.asf", fps=30.0,
                           max_frames=15)
    scene = replace(scene, camera=frame_camera(scene))
    rec = tmp_path / "rec"
    with RecordingWriter(rec, scene.camera.intrinsics, fps=30.0, device="synthetic") as w:
        for depth, labels, truth, t in render_scene(scene, "kinect", seed=9):
            w.write(depth, labels, truth, t)
    poses = {}
    for pipeline in ("true", "false"):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="edgemocap.daemon"):
            lines = _run_daemon(tmp_path, rec, pipeline)
        assert ("pipeline: frames labelled" in caplog.text) == (pipeline == "true")
        poses[pipeline] = [{k: v for k, v in r.items() if k != "ms"} for r in lines]
    assert poses["true"] == poses["false"]
    # with `lookahead_frames = 0` each pose is written as tracked; the default writes each
    # (1, 2, 1) / 4 of its neighbours' and its own (`edgemocap.lookahead`), the ends as tracked
    raw = [{k: v for k, v in r.items() if k != "ms"} for r in _run_daemon(tmp_path, rec, "true",
                                                                        lookahead=0)]
    smooth = poses["true"]
    assert [r["frame"] for r in raw] == [r["frame"] for r in smooth]
    assert smooth[0] == raw[0] and smooth[-1] == raw[-1]
    inside = [t for t in range(1, 14) if raw[t - 1]["ok"] and raw[t]["ok"] and raw[t + 1]["ok"]
              and raw[t]["state"] == raw[t + 1]["state"] == "ok"]
    assert len(inside) >= 8
    for t in inside:
        a, b, c = (np.array(raw[i]["angles"]["lfemur"]) for i in (t - 1, t, t + 1))
        assert np.allclose(smooth[t]["angles"]["lfemur"], (a + 2 * b + c) / 4, atol=1e-3)
        assert smooth[t]["joints"] != raw[t]["joints"]


def _run_daemon(tmp_path, rec, pipeline, lookahead=1):
    config = tmp_path / "daemon.toml"
    config.write_text(f"""
[source]
spec = "replay:{rec}"
realtime = false

[tracker]
lookahead_frames = {lookahead}

[sinks.jsonl]
path = "{tmp_path / 'poses.jsonl'}"

[sinks.bvh]
path = "{tmp_path / 'poses.bvh'}"

[daemon]
status_interval_s = 0.5
max_reconnects = 1
pipeline = {pipeline}
""")
    stats = Daemon(load_daemon_config(config)).run()
    assert stats.frames_processed == 15 and stats.frames_dropped == 0
    assert stats.frames_ok >= 10
    lines = [json.loads(x) for x in (tmp_path / "poses.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in lines] == list(range(15))
    assert sum(r["ok"] for r in lines) == stats.frames_ok
    assert read_bvh(tmp_path / "poses.bvh").motion.shape[0] == 15
    return lines
