"""OpenNI2 depth cameras (PrimeSense Carmine, Asus Xtion; Orbbec Astra with Orbbec's build)
and .oni recordings, through the `openni` Python package (`from openni import openni2`).

The package is pure ctypes: `libOpenNI2.so` comes from the system (Debian: libopenni2-0 and,
for the unversioned name the bindings load, libopenni2-dev). Both are imported / loaded only
when the source opens.

Mode: 640x480@30 in DEPTH_1_MM (the profile's mode) when the device offers it, else the best
depth mode it has. Intrinsics from the stream's field of view (OpenNI2 has no calibration
API); drivers without the FOV property (e.g. the DummyDevice) get the profile's fallback FOV,
with a warning. Losing the device (read errors, no frame for `frame_timeout_s`) reopens it up
to `reopen_attempts` times before the stream fails with SourceError.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from edgemocap.config import OpenNIProfile, resolve_profile
from edgemocap.errors import MissingExtraError, SourceError
from edgemocap.frames import CameraIntrinsics, DepthFrame
from edgemocap.sources.base import DepthSource

log = logging.getLogger(__name__)

APT_HINT = "apt-get install libopenni2-0 libopenni2-dev"
# Debian keeps libOpenNI2.so in the multiarch folder, which the bindings do not search.
REDIST_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu",
               "/usr/lib/arm-linux-gnueabihf", "/usr/lib", "/usr/local/lib", "/lib", "/lib64")
_DEPTH_FORMATS = {"DEPTH_1_MM": 0.001, "DEPTH_100_UM": 0.0001}


def import_openni2():
    try:
        from openni import openni2
    except ImportError:
        raise MissingExtraError("openni", "openni", "the openni source") from None
    return openni2


def initialize_openni2(extra_dirs=()) -> object:
    """Load libOpenNI2 once per process; SourceError with the apt-get hint when it is absent."""
    openni2 = import_openni2()
    if openni2.is_initialized():
        return openni2
    dirs = [str(d) for d in extra_dirs]
    for env in ("OPENNI2_REDIST64", "OPENNI2_REDIST"):
        if os.environ.get(env):
            dirs.append(os.environ[env])
    dirs += [d for d in REDIST_DIRS if Path(d, "libOpenNI2.so").exists()]
    if not dirs:
        raise SourceError(f"libOpenNI2.so not found (looked in {', '.join(REDIST_DIRS)}): "
                          f"{APT_HINT}")
    try:
        openni2.initialize(dirs)
    except Exception as exc:  # noqa: BLE001 - InitializationError, OSError, OpenNIError
        raise SourceError(f"cannot load OpenNI2 ({exc}): {APT_HINT}") from None
    return openni2


def _format_name(pixel_format) -> str:
    # The bindings' enums print as "OniPixelFormat.ONI_PIXEL_FORMAT_DEPTH_1_MM".
    text = str(getattr(pixel_format, "name", None) or pixel_format).rpartition(".")[2]
    return text.replace("ONI_PIXEL_FORMAT_", "")


def choose_mode(modes, profile: OpenNIProfile):
    """The profile's mode if offered, else the best depth mode (most pixels, then fps closest
    to the profile's, then millimetre units). None when there is no depth mode at all."""
    depth_modes = [m for m in modes if _format_name(m.pixelFormat) in _DEPTH_FORMATS]
    for mode in depth_modes:
        if (mode.resolutionX, mode.resolutionY, mode.fps) == (
                profile.width, profile.height, profile.fps) and \
                _format_name(mode.pixelFormat) == profile.pixel_format:
            return mode
    if not depth_modes:
        return None
    return max(depth_modes, key=lambda m: (m.resolutionX * m.resolutionY,
                                           -abs(m.fps - profile.fps),
                                           _format_name(m.pixelFormat) == "DEPTH_1_MM"))


def intrinsics_from_fov(width: int, height: int, hfov_rad: float,
                        vfov_rad: float) -> CameraIntrinsics:
    """Pinhole intrinsics from field of view: f = (size / 2) / tan(fov / 2), centre mid-image."""
    fx = (width / 2.0) / math.tan(hfov_rad / 2.0)
    fy = (height / 2.0) / math.tan(vfov_rad / 2.0)
    return CameraIntrinsics(width, height, fx, fy, (width - 1) / 2.0, (height - 1) / 2.0)


class OpenNISource(DepthSource):
    """`uri`: an OpenNI2 device URI (e.g. "Dummy", "1d27/0601@1/5"), a .oni file, or None for
    the first device."""

    OPTIONS = ("profile", "realtime", "loop", "redist_dirs")

    def __init__(self, uri: str | None = None, profile=None, realtime: bool = True,
                 loop: bool = False, redist_dirs=()):
        super().__init__()
        self.uri = uri or None
        self.profile: OpenNIProfile = resolve_profile(profile, OpenNIProfile)
        self.realtime = bool(realtime)
        self.loop = bool(loop)
        self.redist_dirs = tuple(redist_dirs)
        self.is_file = bool(self.uri) and self.uri.lower().endswith(".oni")
        self.live = not self.is_file or self.realtime
        self.name = f"openni:{self.uri}" if self.uri else "openni"
        self.depth_unit_m = 0.001
        self.reopens = 0
        self._openni2 = None
        self._device = None
        self._stream = None
        self._index = 0
        self._first_ts = None
        self._ts_offset = 0.0
        self._last_ts = 0.0

    # ---------------------------------------------------------------- open / close
    def open(self) -> None:
        self._openni2 = initialize_openni2(self.redist_dirs)
        self._stop.clear()
        self._open_device()

    def _open_device(self) -> None:
        openni2 = self._openni2
        try:
            if self.is_file:
                path = Path(self.uri)
                if not path.is_file():
                    raise SourceError(f"{path}: .oni file not found")
                self._device = openni2.Device.open_file(str(path).encode())
                playback = self._device.playback
                playback.set_speed(1.0 if self.realtime else 0.0)
                playback.set_repeat_enabled(self.loop)
            elif self.uri:
                self._device = openni2.Device(self.uri.encode())
            else:
                self._device = openni2.Device.open_any()
        except SourceError:
            raise
        except Exception as exc:  # noqa: BLE001 - OpenNIError and ctypes errors
            which = self.uri or "any OpenNI2 device"
            raise SourceError(f"cannot open {which}: {exc} (see `edgemocap devices`)") from None
        try:
            self._start_depth_stream()
        except Exception:
            self._close_device()
            raise

    def _start_depth_stream(self) -> None:
        openni2 = self._openni2
        device = self._device
        if not device.has_sensor(openni2.SENSOR_DEPTH):
            raise SourceError(f"{self.name}: the device has no depth sensor")
        stream = device.create_depth_stream()
        self._stream = stream
        if not self.is_file:
            modes = device.get_sensor_info(openni2.SENSOR_DEPTH).videoModes
            mode = choose_mode(modes, self.profile)
            if mode is None:
                raise SourceError(f"{self.name}: no depth video mode (offered: {list(modes)})")
            current = stream.get_video_mode()
            if (current.resolutionX, current.resolutionY, current.fps,
                    _format_name(current.pixelFormat)) != (
                    mode.resolutionX, mode.resolutionY, mode.fps, _format_name(mode.pixelFormat)):
                try:
                    stream.set_video_mode(mode)
                except Exception as exc:  # noqa: BLE001 - OpenNIError
                    log.warning("%s: cannot set mode %s (%s); keeping %s", self.name, mode, exc,
                                current)
            try:
                stream.set_mirroring_enabled(self.profile.mirroring)
            except Exception as exc:  # noqa: BLE001 - not every driver has the property
                log.debug("%s: mirroring property: %s", self.name, exc)
        mode = stream.get_video_mode()
        fmt = _format_name(mode.pixelFormat)
        if fmt not in _DEPTH_FORMATS:
            raise SourceError(f"{self.name}: stream pixel format {fmt} is not depth")
        self.depth_unit_m = _DEPTH_FORMATS[fmt]
        self.fps = float(mode.fps) if mode.fps else None
        self._intrinsics = self._fov_intrinsics(stream, mode.resolutionX, mode.resolutionY)
        stream.start()
        log.info("%s: depth %dx%d@%s %s, fx=%.1f fy=%.1f", self.name, mode.resolutionX,
                 mode.resolutionY, mode.fps, fmt, self._intrinsics.fx, self._intrinsics.fy)

    def _fov_intrinsics(self, stream, width: int, height: int) -> CameraIntrinsics:
        try:
            hfov = float(stream.get_horizontal_fov())
            vfov = float(stream.get_vertical_fov())
            if not (0 < hfov < math.pi and 0 < vfov < math.pi):
                raise ValueError(f"implausible FOV {hfov}, {vfov} rad")
        except Exception as exc:  # noqa: BLE001 - OpenNIError NOT_IMPLEMENTED, ValueError
            prof = self.profile
            log.warning("%s: field of view not available (%s); using the default %.1f x %.1f "
                        "degrees for the intrinsics", self.name, exc, prof.fallback_hfov_deg,
                        prof.fallback_vfov_deg)
            hfov = math.radians(self.profile.fallback_hfov_deg)
            vfov = math.radians(self.profile.fallback_vfov_deg)
        return intrinsics_from_fov(width, height, hfov, vfov)

    def _close_device(self) -> None:
        stream, device = self._stream, self._device
        self._stream = self._device = None
        for action in ((stream.stop if stream else None), (stream.close if stream else None),
                       (device.close if device else None)):
            if action is None:
                continue
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - closing a lost device may fail any way
                log.debug("%s: close: %s", self.name, exc)

    def close(self) -> None:
        self._stop.set()
        self._close_device()

    # ---------------------------------------------------------------- frames
    def _read_one(self):
        """One frame, None on timeout; raises on a read error."""
        openni2 = self._openni2
        ready = openni2.wait_for_any_stream([self._stream], timeout=self.profile.frame_timeout_s)
        if ready is None:
            return None
        frame = self._stream.read_frame()
        units = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16)
        width, height = frame.width, frame.height
        stride_px = frame.stride // 2 if frame.stride else width
        units = units[: stride_px * height].reshape(height, stride_px)[:, :width].copy()
        return units, frame.timestamp / 1e6

    def frames(self) -> Iterator[DepthFrame]:
        if self._stream is None:
            raise SourceError(f"{self.name}: frames() before open()")
        attempts = 0
        while not self._stop.is_set():
            try:
                got = self._read_one()
                if got is None:
                    if self.is_file and not self.loop:
                        return  # end of a .oni recording
                    raise SourceError(f"no frame for {self.profile.frame_timeout_s} s")
            except Exception as exc:  # noqa: BLE001 - OpenNIError, SourceError: device lost
                if self._stop.is_set():
                    return
                attempts += 1
                if attempts > self.profile.reopen_attempts:
                    raise SourceError(f"{self.name}: device lost ({exc}); gave up after "
                                      f"{self.profile.reopen_attempts} reopen attempts") from None
                log.warning("%s: device lost (%s); reopening (%d/%d)", self.name, exc, attempts,
                            self.profile.reopen_attempts)
                self._close_device()
                if self._stop.wait(min(0.25 * 2 ** (attempts - 1), 5.0)):
                    return
                try:
                    self._open_device()
                    self.reopens += 1
                    # The device clock restarts: continue our timestamps after the last one.
                    self._first_ts = None
                    self._ts_offset = self._last_ts + 1.0 / (self.fps or 30.0)
                except SourceError as reopen_exc:
                    log.warning("%s: reopen failed: %s", self.name, reopen_exc)
                continue
            units, device_ts = got
            attempts = 0
            if self._first_ts is None:
                self._first_ts = device_ts
            intr = self._intrinsics
            if (units.shape[1], units.shape[0]) != (intr.width, intr.height):
                intr = self._fov_intrinsics(self._stream, units.shape[1], units.shape[0])
                self._intrinsics = intr
            depth = units.astype(np.float32) * np.float32(self.depth_unit_m)
            self._last_ts = self._ts_offset + max(device_ts - self._first_ts, 0.0)
            yield DepthFrame(depth=depth, intrinsics=intr, index=self._index,
                             timestamp_s=self._last_ts)
            self._index += 1
            if not self.realtime and self.is_file:
                time.sleep(0)  # let other threads run between as-fast-as-possible frames
