"""TOML configuration into frozen dataclasses: the daemon config and the device profiles of
`firmware_cfg/`.

Each dataclass field declares its bounds in `metadata` (`min`, `max`, `choices`); `_build`
checks a TOML table against the dataclass, so unknown keys, wrong types and out-of-range values
are `ConfigError`s that name the file, the key and (when it can be found) the line.

Relative paths in a config file are resolved against the folder of that file, including the
DIR of a `replay:DIR` source spec.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from edgemocap.errors import ConfigError, SourceError

FIRMWARE_CFG_ENV = "EDGEMOCAP_FIRMWARE_CFG"


def _limits(*, lo=None, hi=None, choices=None) -> dict:
    """Field metadata read by `_build`: inclusive bounds and allowed values."""
    return {"min": lo, "max": hi, "choices": choices}


# ---------------------------------------------------------------------------------------------
# Device profiles (firmware_cfg/*.toml with a [depthai] or [openni] table)

DEPTHAI_PRESETS = ("DEFAULT", "FACE", "HIGH_DETAIL", "ROBOTICS", "ACCURACY", "DENSITY",
                   "FAST_ACCURACY", "FAST_DENSITY")
DEPTHAI_MEDIAN = ("MEDIAN_OFF", "KERNEL_3x3", "KERNEL_5x5", "KERNEL_7x7")
DEPTHAI_ALIGN = ("rectified_right", "CAM_A", "CAM_B", "CAM_C")


@dataclass(frozen=True)
class DepthAIProfile:
    """Stereo depth settings of an OAK camera (mono CAM_B/CAM_C -> StereoDepth)."""

    name: str = field(default="default", metadata=_limits())
    width: int = field(default=640, metadata=_limits(lo=160, hi=1920))
    height: int = field(default=400, metadata=_limits(lo=120, hi=1200))
    fps: float = field(default=30.0, metadata=_limits(lo=1.0, hi=120.0))
    preset: str = field(default="DEFAULT", metadata=_limits(choices=DEPTHAI_PRESETS))
    median_filter: str = field(default="KERNEL_7x7", metadata=_limits(choices=DEPTHAI_MEDIAN))
    # subpixel disparity (DepthAI's 3 fractional bits): without it an OAK-D at 640x400 resolves
    # depth at 3 m in 27 cm steps and tracking falls apart (the bundled walk rendered so:
    # 76 mm MPJPE against 28 mm with it; tests/test_evaluation.py, docs/results.md, "Other depth
    # cameras")
    subpixel: bool = field(default=True, metadata=_limits())
    left_right_check: bool = field(default=True, metadata=_limits())
    extended_disparity: bool = field(default=False, metadata=_limits())
    depth_align: str = field(default="rectified_right", metadata=_limits(choices=DEPTHAI_ALIGN))
    search_timeout_ms: int = field(default=3000, metadata=_limits(lo=100, hi=60000))
    queue_size: int = field(default=4, metadata=_limits(lo=1, hi=32))


OPENNI_PIXEL_FORMATS = ("DEPTH_1_MM", "DEPTH_100_UM")


@dataclass(frozen=True)
class OpenNIProfile:
    """OpenNI2 depth stream settings; the best mode offered is used when this one is not."""

    name: str = field(default="default", metadata=_limits())
    width: int = field(default=640, metadata=_limits(lo=80, hi=1920))
    height: int = field(default=480, metadata=_limits(lo=60, hi=1200))
    fps: int = field(default=30, metadata=_limits(lo=1, hi=120))
    pixel_format: str = field(default="DEPTH_1_MM", metadata=_limits(choices=OPENNI_PIXEL_FORMATS))
    mirroring: bool = field(default=False, metadata=_limits())
    fallback_hfov_deg: float = field(default=58.5, metadata=_limits(lo=10.0, hi=170.0))
    fallback_vfov_deg: float = field(default=45.6, metadata=_limits(lo=10.0, hi=170.0))
    frame_timeout_s: float = field(default=2.0, metadata=_limits(lo=0.05, hi=60.0))
    reopen_attempts: int = field(default=3, metadata=_limits(lo=0, hi=100))


# ---------------------------------------------------------------------------------------------
# Daemon config


@dataclass(frozen=True)
class SourceConfig:
    spec: str = field(default="", metadata=_limits())
    profile: str | None = field(default=None, metadata=_limits())
    realtime: bool = field(default=True, metadata=_limits())
    loop: bool = field(default=False, metadata=_limits())


@dataclass(frozen=True)
class TrackerConfig:
    actor: Path | None = field(default=None, metadata=_limits())
    forest: Path | None = field(default=None, metadata=_limits())
    database: Path | None = field(default=None, metadata=_limits())
    # without an actor's build: estimate the performer's girth while tracking
    # (`edgemocap.build_estimate`), and again for a person back after this long out of view
    estimate_build: bool = field(default=True, metadata=_limits())
    new_performer_after_s: float = field(default=2.0, metadata=_limits(lo=0.0, hi=3600.0))
    # each pose written a frame late, averaged with its neighbours (`edgemocap.lookahead`);
    # 0: written as soon as it is tracked, a frame sooner, a little less smooth
    lookahead_frames: int = field(default=1, metadata=_limits(lo=0, hi=1))


@dataclass(frozen=True)
class JsonlSinkConfig:
    path: Path = field(default=Path("poses.jsonl"), metadata=_limits())


@dataclass(frozen=True)
class BvhSinkConfig:
    path: Path = field(default=Path("poses.bvh"), metadata=_limits())
    units: str = field(default="cm", metadata=_limits(choices=("m", "cm")))


@dataclass(frozen=True)
class VmcSinkConfig:
    host: str = field(default="127.0.0.1", metadata=_limits())
    port: int = field(default=39539, metadata=_limits(lo=1, hi=65535))


@dataclass(frozen=True)
class BvhStreamSinkConfig:
    host: str = field(default="127.0.0.1", metadata=_limits())
    port: int = field(default=7001, metadata=_limits(lo=0, hi=65535))
    units: str = field(default="cm", metadata=_limits(choices=("m", "cm")))


@dataclass(frozen=True)
class SinksConfig:
    jsonl: JsonlSinkConfig | None = None
    bvh: BvhSinkConfig | None = None
    vmc: VmcSinkConfig | None = None
    bvh_stream: BvhStreamSinkConfig | None = None


@dataclass(frozen=True)
class DaemonSettings:
    status_interval_s: float = field(default=5.0, metadata=_limits(lo=0.05, hi=3600.0))
    queue_size: int = field(default=2, metadata=_limits(lo=1, hi=64))
    reconnect_initial_s: float = field(default=0.5, metadata=_limits(lo=0.0, hi=60.0))
    reconnect_max_s: float = field(default=30.0, metadata=_limits(lo=0.0, hi=3600.0))
    reconnect_factor: float = field(default=2.0, metadata=_limits(lo=1.0, hi=10.0))
    # 0 = keep trying for ever
    max_reconnects: int = field(default=0, metadata=_limits(lo=0, hi=1_000_000))
    log_level: str = field(default="INFO",
                           metadata=_limits(choices=("DEBUG", "INFO", "WARNING", "ERROR")))
    # label the next frame's pixels on a second thread while this frame is posed
    # (`edgemocap.pipeline`): more frames per second on two cores, the same poses
    pipeline: bool = field(default=True, metadata=_limits())


@dataclass(frozen=True)
class DaemonConfig:
    source: SourceConfig
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    sinks: SinksConfig = field(default_factory=SinksConfig)
    daemon: DaemonSettings = field(default_factory=DaemonSettings)
    path: Path | None = None


# ---------------------------------------------------------------------------------------------
# Generic table -> dataclass checking


class _Context:
    def __init__(self, path: Path | None, text: str):
        self.path = path
        self.lines = text.splitlines()

    def where(self, section: str, key: str | None = None) -> str:
        name = str(self.path) if self.path else "<config>"
        line = self._line_of(section, key)
        loc = f"{name}:{line}" if line else name
        what = f"[{section}]" if key is None else (f"[{section}] {key}" if section else key)
        return f"{loc}: {what}"

    def _line_of(self, section: str, key: str | None) -> int | None:
        current = ""
        header = re.compile(r"^\s*\[\s*([^\]]+?)\s*\]")
        for number, line in enumerate(self.lines, start=1):
            match = header.match(line)
            if match:
                current = match.group(1).replace(" ", "")
                if key is None and current == section:
                    return number
                continue
            if key is not None and current == section and re.match(
                    rf"^\s*\"?{re.escape(key)}\"?\s*=", line):
                return number
        return None

    def error(self, section: str, key: str | None, message: str) -> ConfigError:
        return ConfigError(f"{self.where(section, key)}: {message}")


def _type_name(tp) -> str:
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string",
            Path: "a path string"}.get(tp, str(tp))


def _check_value(ctx: _Context, section: str, key: str, value, tp, meta, base: Path | None):
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
            if not math.isfinite(value):
                raise ctx.error(section, key, f"must be finite, got {value}")
    elif tp in (str, Path):
        ok = isinstance(value, str)
    else:  # pragma: no cover - schema error
        raise TypeError(tp)
    if not ok:
        raise ctx.error(section, key, f"must be {_type_name(tp)}, got {value!r}")
    lo, hi, choices = meta.get("min"), meta.get("max"), meta.get("choices")
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ctx.error(section, key, f"{value!r} is out of range {lo}..{hi}")
    if choices is not None and value not in choices:
        raise ctx.error(section, key, f"{value!r} is not one of {', '.join(choices)}")
    if tp is Path:
        value = Path(value).expanduser()
        if base is not None and not value.is_absolute():
            value = base / value
    return value


def _build(cls, table, ctx: _Context, section: str, base: Path | None):
    if not isinstance(table, dict):
        raise ctx.error(section, None, "must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ctx.error(section, unknown[0],
                        f"unknown key (valid keys: {', '.join(fields)})")
    values = {}
    for name, value in table.items():
        tp = hints[name]
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        values[name] = _check_value(ctx, section, name, value, tp, fields[name].metadata, base)
    return cls(**values)


def _read_toml(path) -> tuple[dict, _Context]:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return data, _Context(path, text)


# ---------------------------------------------------------------------------------------------
# Public loaders


def parse_daemon_config(data: dict, ctx: _Context | None = None,
                        base: Path | None = None) -> DaemonConfig:
    ctx = ctx or _Context(None, "")
    top = {"source", "tracker", "sinks", "daemon"}
    unknown = sorted(set(data) - top)
    if unknown:
        raise ctx.error("", unknown[0], f"unknown section (valid: {', '.join(sorted(top))})")
    if "source" not in data:
        raise ctx.error("source", None, "missing (needs at least spec = \"replay:DIR\")")
    source = _build(SourceConfig, data["source"], ctx, "source", base)
    if not source.spec:
        raise ctx.error("source", "spec", "missing (e.g. \"replay:DIR\", \"depthai\")")
    from edgemocap.sources.base import parse_source_spec

    try:
        scheme, rest = parse_source_spec(source.spec)
    except SourceError as exc:
        raise ctx.error("source", "spec", str(exc)) from None
    if scheme == "replay" and base is not None and not Path(rest).expanduser().is_absolute():
        source = dataclasses.replace(source, spec=f"replay:{base / Path(rest).expanduser()}")
    tracker = _build(TrackerConfig, data.get("tracker", {}), ctx, "tracker", base)
    sinks_table = data.get("sinks", {})
    if not isinstance(sinks_table, dict):
        raise ctx.error("sinks", None, "must be a table")
    sink_classes = {"jsonl": JsonlSinkConfig, "bvh": BvhSinkConfig, "vmc": VmcSinkConfig,
                    "bvh_stream": BvhStreamSinkConfig}
    unknown = sorted(set(sinks_table) - set(sink_classes))
    if unknown:
        raise ctx.error("sinks", unknown[0],
                        f"unknown sink (valid: {', '.join(sink_classes)})")
    sinks = SinksConfig(**{name: _build(cls, sinks_table[name], ctx, f"sinks.{name}", base)
                           for name, cls in sink_classes.items() if name in sinks_table})
    settings = _build(DaemonSettings, data.get("daemon", {}), ctx, "daemon", base)
    if settings.reconnect_max_s < settings.reconnect_initial_s:
        raise ctx.error("daemon", "reconnect_max_s",
                        f"{settings.reconnect_max_s} is below reconnect_initial_s "
                        f"{settings.reconnect_initial_s}")
    return DaemonConfig(source=source, tracker=tracker, sinks=sinks, daemon=settings,
                        path=ctx.path)


def load_daemon_config(path) -> DaemonConfig:
    data, ctx = _read_toml(path)
    return parse_daemon_config(data, ctx, base=Path(path).resolve().parent)


def load_profile(path) -> DepthAIProfile | OpenNIProfile:
    """A device profile file: one [depthai] or [openni] table."""
    data, ctx = _read_toml(path)
    kinds = {"depthai": DepthAIProfile, "openni": OpenNIProfile}
    found = [k for k in data if k in kinds]
    unknown = sorted(set(data) - set(kinds))
    if unknown:
        raise ctx.error("", unknown[0], "unknown section in a device profile "
                        "(valid: [depthai] or [openni])")
    if len(found) != 1:
        raise ConfigError(f"{path}: a device profile needs exactly one [depthai] or [openni] "
                          f"table")
    kind = found[0]
    table = dict(data[kind])
    table.setdefault("name", Path(path).stem)
    return _build(kinds[kind], table, ctx, kind, None)


def load_config_file(path) -> DaemonConfig | DepthAIProfile | OpenNIProfile:
    """Any file of firmware_cfg/: a daemon config (has [source]) or a device profile."""
    data, _ = _read_toml(path)
    if "source" in data:
        return load_daemon_config(path)
    return load_profile(path)


def firmware_cfg_dirs(extra: Path | None = None) -> list[Path]:
    """Where profile names are looked up: `extra` (a config file's folder), then
    $EDGEMOCAP_FIRMWARE_CFG, then the repository's firmware_cfg/ next to the package."""
    dirs = []
    if extra is not None:
        dirs += [Path(extra), Path(extra) / "firmware_cfg"]
    if os.environ.get(FIRMWARE_CFG_ENV):
        dirs.append(Path(os.environ[FIRMWARE_CFG_ENV]))
    dirs.append(Path(__file__).resolve().parent.parent / "firmware_cfg")
    return dirs


def resolve_profile(profile, kind: type, search_from: Path | None = None):
    """A profile given as None (defaults), a dataclass, a path or a name in firmware_cfg/."""
    if profile is None:
        return kind()
    if isinstance(profile, kind):
        return profile
    if isinstance(profile, (DepthAIProfile, OpenNIProfile)):
        raise ConfigError(f"profile {profile.name!r} is a {type(profile).__name__}, "
                          f"expected a {kind.__name__}")
    text = str(profile)
    candidates = [Path(text).expanduser()]
    if not text.endswith(".toml"):
        candidates = [Path(text + ".toml")] + candidates
        candidates += [d / (text + ".toml") for d in firmware_cfg_dirs(search_from)]
    for candidate in candidates:
        if candidate.is_file():
            loaded = load_profile(candidate)
            if not isinstance(loaded, kind):
                table = "depthai" if kind is DepthAIProfile else "openni"
                raise ConfigError(f"{candidate}: is a {type(loaded).__name__}, expected a "
                                  f"{kind.__name__} (a [{table}] table)")
            return loaded
    places = ", ".join(str(d) for d in firmware_cfg_dirs(search_from))
    raise ConfigError(f"profile {text!r} not found (looked for a file, and in {places})")
