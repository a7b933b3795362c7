"""TOML config: every firmware_cfg/ file loads; errors name the file, key and line."""

from pathlib import Path

import pytest

from edgemocap.cli import main
from edgemocap.config import (
    DaemonConfig,
    DepthAIProfile,
    OpenNIProfile,
    load_config_file,
    load_daemon_config,
    load_profile,
    resolve_profile,
)
from edgemocap.errors import ConfigError

FIRMWARE_CFG = Path(__file__).resolve().parents[1] / "firmware_cfg"
CFG_FILES = sorted(FIRMWARE_CFG.glob("*.toml"))


def test_firmware_cfg_has_the_expected_profiles():
    names = {p.name for p in CFG_FILES}
    assert {"oak-d-640x400.toml", "oak-d-lite.toml", "openni-640x480.toml",
            "daemon-replay.toml", "daemon-oak.toml"} <= names


@pytest.mark.parametrize("path", CFG_FILES, ids=lambda p: p.name)
def test_every_firmware_cfg_file_loads(path):
    loaded = load_config_file(path)
    assert isinstance(loaded, (DaemonConfig, DepthAIProfile, OpenNIProfile))
    if isinstance(loaded, DaemonConfig):
        scheme = loaded.source.spec.partition(":")[0]
        kind = {"depthai": DepthAIProfile, "openni": OpenNIProfile}.get(scheme)
        if loaded.source.profile and kind:
            assert isinstance(resolve_profile(loaded.source.profile, kind, path.parent), kind)
    else:
        assert loaded.name == path.stem
    assert main(["validate-config", str(path)]) == 0


def test_profile_values():
    oak = load_profile(FIRMWARE_CFG / "oak-d-640x400.toml")
    assert (oak.width, oak.height, oak.fps, oak.median_filter) == (640, 400, 30.0, "KERNEL_7x7")
    assert oak.left_right_check and oak.subpixel  # whole-pixel disparity: 27 cm steps at 3 m
    openni = load_profile(FIRMWARE_CFG / "openni-640x480.toml")
    assert (openni.width, openni.height, openni.fps, openni.pixel_format) == (
        640, 480, 30, "DEPTH_1_MM")
    assert (openni.fallback_hfov_deg, openni.fallback_vfov_deg) == (58.5, 45.6)
    assert resolve_profile("oak-d-lite", DepthAIProfile).height == 480
    with pytest.raises(ConfigError, match="expected a DepthAIProfile"):
        resolve_profile("openni-640x480", DepthAIProfile)


def write(tmp_path, text, name="daemon.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD = """\
[source]
spec = "replay:rec"
realtime = false

[sinks.jsonl]
path = "out/poses.jsonl"

[sinks.vmc]
port = 39540

[daemon]
queue_size = 3
"""


def test_daemon_config_values_and_relative_paths(tmp_path):
    cfg = load_daemon_config(write(tmp_path, GOOD))
    assert cfg.source.spec == f"replay:{tmp_path / 'rec'}" and cfg.source.realtime is False
    assert cfg.sinks.jsonl.path == tmp_path / "out" / "poses.jsonl"
    assert (cfg.sinks.vmc.host, cfg.sinks.vmc.port) == ("127.0.0.1", 39540)
    assert cfg.sinks.bvh is None and cfg.sinks.bvh_stream is None
    assert cfg.daemon.queue_size == 3 and cfg.daemon.status_interval_s == 5.0
    assert cfg.tracker.actor is None
    assert cfg.tracker.estimate_build and cfg.tracker.new_performer_after_s == 2.0
    with pytest.raises(AttributeError):
        cfg.daemon.queue_size = 4  # frozen


@pytest.mark.parametrize("text, pattern", [
    (GOOD.replace("port = 39540", "prot = 39540"),
     r"daemon.toml:9: \[sinks.vmc\] prot: unknown key \(valid keys: host, port\)"),
    (GOOD.replace("port = 39540", "port = 70000"),
     r"daemon.toml:9: \[sinks.vmc\] port: 70000 is out of range 1..65535"),
    (GOOD.replace("queue_size = 3", "queue_size = 0"), r":12: \[daemon\] queue_size: 0 is out"),
    (GOOD.replace("queue_size = 3", "queue_size = 2.5"), r"queue_size: must be an integer"),
    (GOOD.replace("realtime = false", "realtime = 1"), r"realtime: must be true or false"),
    (GOOD.replace('spec = "replay:rec"', 'spec = "webcam:0"'), r"\[source\] spec: unknown source"),
    (GOOD + "\n[sinks.osc]\nport = 1\n", r"\[sinks\] osc: unknown sink"),
    (GOOD + "\n[tracking]\nx = 1\n", r"tracking: unknown section"),
    (GOOD.replace("[source]\nspec", "[source]\nspek"), r"\[source\] spek: unknown key"),
    ("[daemon]\nqueue_size = 2\n", r"\[source\]: missing"),
    (GOOD + "\n[sinks.bvh]\nunits = \"mm\"\n", r"units: 'mm' is not one of m, cm"),
    (GOOD.replace("queue_size = 3", "reconnect_initial_s = 5.0\nreconnect_max_s = 1.0"),
     r"reconnect_max_s: 1.0 is below reconnect_initial_s"),
    ("[source\nspec = 1", r"daemon.toml: invalid TOML"),
    (GOOD + "\n[tracker]\nnew_performer_after_s = -1.0\n",
     r"\[tracker\] new_performer_after_s: -1.0 is out of range"),
])
def test_config_errors_name_file_key_and_line(tmp_path, text, pattern):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_daemon_config(path)
    assert str(path) in str(info.value)


def test_the_tracker_section_reaches_the_tracker(tmp_path):
    from edgemocap.daemon import load_tracker

    cfg = load_daemon_config(write(tmp_path, GOOD + "\n[tracker]\nestimate_build = false\n"
                                   "new_performer_after_s = 5.0\n"))
    assert not cfg.tracker.estimate_build and cfg.tracker.new_performer_after_s == 5.0
    params = load_tracker(cfg.tracker).options.build_estimate
    assert (params.enabled, params.new_performer_after_s) == (False, 5.0)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_daemon_config(tmp_path / "nope.toml")


def test_profile_errors(tmp_path):
    bad = write(tmp_path, "[depthai]\nwidth = 640\nmedian = \"KERNEL_3x3\"\n", "p.toml")
    with pytest.raises(ConfigError, match=r"p.toml:3: \[depthai\] median: unknown key"):
        load_profile(bad)
    bad = write(tmp_path, "[depthai]\npreset = \"HIGH_ACCURACY\"\n", "p.toml")
    with pytest.raises(ConfigError, match="HIGH_ACCURACY' is not one of DEFAULT"):
        load_profile(bad)
    bad = write(tmp_path, "[depthai]\n[openni]\n", "p.toml")
    with pytest.raises(ConfigError, match="exactly one"):
        load_profile(bad)


def test_validate_config_cli_exit_codes(tmp_path, capsys):
    good = write(tmp_path, GOOD)
    assert main(["validate-config", str(good)]) == 0
    assert "ok: daemon config" in capsys.readouterr().out
    bad = write(tmp_path, GOOD.replace("port = 39540", "port = -1"), "bad.toml")
    assert main(["validate-config", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.toml:9" in err and "port" in err and "Traceback" not in err
    missing_profile = write(tmp_path, '[source]\nspec = "depthai"\nprofile = "nope"\n', "p.toml")
    assert main(["validate-config", str(missing_profile)]) == 1
    assert "profile 'nope' not found" in capsys.readouterr().err
    no_recording = write(tmp_path, '[source]\nspec = "replay:not-yet"\n', "r.toml")
    assert main(["validate-config", str(no_recording)]) == 0  # valid: the daemon retries
    out = capsys.readouterr().out
    assert "ok: daemon config" in out and "recording folder not found" in out
