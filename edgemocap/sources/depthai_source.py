"""Luxonis OAK cameras through DepthAI v3: mono CAM_B/CAM_C -> StereoDepth -> depth in mm.

`import depthai` happens only in `import_depthai()`, called when the source opens (or by
tests), so edgemocap imports without the SDK. The frame conversion is the public function
`depth_frame_from_imgframe`, and the read loop `frames_from_queue` works on any
`MessageQueue`, so both run in tests on a host-only pipeline (`dai.Pipeline(False)` with a
`ThreadedHostNode` that sends RAW16 ImgFrames), with no device.

Intrinsics come from each frame's `ImgTransformation` (it already folds in the on-device
resize / alignment); when a frame has none, from the device calibration of the socket the
depth is aligned to, scaled to the output size.
"""

from __future__ import annotations

import datetime
import logging
import os
from collections.abc import Iterator

import numpy as np

from edgemocap.config import DepthAIProfile, resolve_profile
from edgemocap.errors import MissingExtraError, SourceError
from edgemocap.frames import CameraIntrinsics, DepthFrame
from edgemocap.sources.base import DepthSource

log = logging.getLogger(__name__)

DEPTH_UNIT_M = 0.001  # StereoDepth's default depth unit is the millimetre


def import_depthai():
    """The depthai module, or MissingExtraError naming the extra."""
    # Quiet the "USB protocol not available" banner of containers without /dev/bus/usb.
    os.environ.setdefault("DEPTHAI_LEVEL", "error")
    try:
        import depthai
    except ImportError:
        raise MissingExtraError("depthai", "depthai", "the depthai source") from None
    return depthai


def intrinsics_from_matrix(matrix, width: int, height: int) -> CameraIntrinsics | None:
    """CameraIntrinsics from a 3x3 K, or None when K is empty / degenerate."""
    k = np.asarray(matrix, dtype=np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        return None
    return CameraIntrinsics(int(width), int(height), float(k[0, 0]), float(k[1, 1]),
                            float(k[0, 2]), float(k[1, 2]))


def _frame_intrinsics(msg, width: int, height: int) -> CameraIntrinsics | None:
    try:
        transformation = msg.getTransformation()
        if hasattr(transformation, "isValid") and not transformation.isValid():
            return None  # a frame made without setTransformation: identity K, size (0, 0)
        matrix = transformation.getIntrinsicMatrix()
        size = transformation.getSize()
    except (AttributeError, RuntimeError):
        return None
    intr = intrinsics_from_matrix(matrix, width, height)
    if intr is None:
        return None
    if not size or size[0] <= 0 or size[1] <= 0:
        return None
    if tuple(size) != (width, height):
        sx, sy = width / size[0], height / size[1]
        intr = CameraIntrinsics(width, height, intr.fx * sx, intr.fy * sy,
                                intr.cx * sx, intr.cy * sy)
    return intr


def _seconds(stamp) -> float | None:
    if isinstance(stamp, datetime.timedelta):
        return stamp.total_seconds()
    return None


def depth_frame_from_imgframe(msg, index: int,
                              fallback_intrinsics: CameraIntrinsics | None = None,
                              depth_unit_m: float = DEPTH_UNIT_M) -> DepthFrame:
    """A depth `dai.ImgFrame` (RAW16, `depth_unit_m` units, 0 = invalid) -> DepthFrame.

    Raises SourceError for a frame that is not 16-bit depth or has no usable intrinsics.
    """
    depth_units = msg.getFrame()
    if not isinstance(depth_units, np.ndarray) or depth_units.ndim != 2 or \
            depth_units.dtype != np.uint16:
        shape = getattr(depth_units, "shape", None)
        dtype = getattr(depth_units, "dtype", None)
        raise SourceError(f"DepthAI frame is not 16-bit depth (type {msg.getType()}, "
                          f"{dtype} {shape})")
    height, width = depth_units.shape
    intr = _frame_intrinsics(msg, width, height)
    if intr is None:
        if fallback_intrinsics is None:
            raise SourceError("DepthAI frame carries no intrinsics and no calibration fallback")
        intr = fallback_intrinsics
        if (intr.width, intr.height) != (width, height):
            sx, sy = width / intr.width, height / intr.height
            intr = CameraIntrinsics(width, height, intr.fx * sx, intr.fy * sy,
                                    intr.cx * sx, intr.cy * sy)
    depth = depth_units.astype(np.float32) * np.float32(depth_unit_m)
    timestamp = _seconds(msg.getTimestamp())
    if timestamp is None:
        timestamp = index / 30.0
    return DepthFrame(depth=depth, intrinsics=intr, index=index, timestamp_s=timestamp)


def frames_from_queue(queue, stop_requested, fallback_intrinsics=None,
                      timeout_s: float = 1.0, max_silence_s: float = 5.0,
                      is_running=None) -> Iterator[DepthFrame]:
    """Read depth ImgFrames from a DepthAI `MessageQueue` until `stop_requested()`.

    Timestamps are made relative to the first frame. No frame for `max_silence_s` (or the
    pipeline stopping, when `is_running` is given) is a SourceError: the device went away.
    """
    index = 0
    first_ts = None
    silent = 0.0
    timeout = datetime.timedelta(seconds=timeout_s)
    while not stop_requested():
        if is_running is not None and not is_running():
            raise SourceError("DepthAI pipeline stopped (device disconnected?)")
        try:
            msg = queue.get(timeout)
        except RuntimeError as exc:  # the queue is closed when the device goes away
            raise SourceError(f"DepthAI queue failed: {exc}") from None
        if isinstance(msg, tuple):  # some bindings return (message, timed_out)
            msg = msg[0]
        if msg is None:
            silent += timeout_s
            if silent >= max_silence_s:
                raise SourceError(f"no DepthAI frame for {silent:.1f} s")
            continue
        silent = 0.0
        frame = depth_frame_from_imgframe(msg, index, fallback_intrinsics)
        if first_ts is None:
            first_ts = frame.timestamp_s
        yield DepthFrame(frame.depth, frame.intrinsics, index, frame.timestamp_s - first_ts)
        index += 1


def list_depthai_devices(search_timeout_ms: int = 500) -> list:
    """DeviceInfo of every OAK DepthAI sees; [] when none (discovery errors become [])."""
    dai = import_depthai()
    os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", str(int(search_timeout_ms)))
    try:
        return list(dai.Device.getAllAvailableDevices())
    except RuntimeError as exc:  # e.g. DEPTHAI_PROTOCOL=usb without a USB bus
        log.warning("DepthAI device discovery failed: %s", exc)
        return []


class DepthAISource(DepthSource):
    """An OAK stereo camera. `device_id`: MxId / device id or IP; None = the first found."""

    OPTIONS = ("profile", "realtime", "loop")

    def __init__(self, device_id: str | None = None, profile=None, realtime: bool = True,
                 loop: bool = False):
        super().__init__()
        self.device_id = device_id or None
        self.profile: DepthAIProfile = resolve_profile(profile, DepthAIProfile)
        self.fps = float(self.profile.fps)
        self.name = f"depthai:{self.device_id}" if self.device_id else "depthai"
        self._pipeline = None
        self._device = None
        self._queue = None
        self._fallback: CameraIntrinsics | None = None

    def open(self) -> None:
        # Fail fast without a device (the library's default search waits ~11 s).
        os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", str(self.profile.search_timeout_ms))
        dai = import_depthai()
        self._stop.clear()
        try:
            if self.device_id:
                self._device = dai.Device(dai.DeviceInfo(self.device_id))
            else:
                self._device = dai.Device()
        except RuntimeError as exc:
            which = f"OAK device {self.device_id!r}" if self.device_id else "an OAK device"
            raise SourceError(f"cannot open {which}: {exc} (is it plugged in, with the "
                              f"udev rule for vendor 03e7? see `edgemocap devices`)") from None
        try:
            self._build_pipeline(dai)
        except Exception:
            self.close()
            raise

    def _build_pipeline(self, dai) -> None:
        prof = self.profile
        pipeline = dai.Pipeline(self._device)
        size = (prof.width, prof.height)
        left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
        right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
        stereo = pipeline.create(dai.node.StereoDepth)
        left.requestOutput(size, fps=prof.fps).link(stereo.left)
        right.requestOutput(size, fps=prof.fps).link(stereo.right)
        stereo.setDefaultProfilePreset(getattr(dai.node.StereoDepth.PresetMode, prof.preset))
        stereo.setLeftRightCheck(prof.left_right_check)
        stereo.setSubpixel(prof.subpixel)
        stereo.setExtendedDisparity(prof.extended_disparity)
        stereo.initialConfig.setMedianFilter(getattr(dai.filters.params.MedianFilter,
                                                     prof.median_filter))
        align_socket = dai.CameraBoardSocket.CAM_C
        if prof.depth_align != "rectified_right":
            align_socket = getattr(dai.CameraBoardSocket, prof.depth_align)
            stereo.setDepthAlign(align_socket)
            stereo.setOutputSize(prof.width, prof.height)
        self._queue = stereo.depth.createOutputQueue(maxSize=prof.queue_size, blocking=False)
        self._fallback = self._calibration_intrinsics(align_socket)
        pipeline.start()
        self._pipeline = pipeline
        try:
            info = self._device.getDeviceInfo()
            self.name = f"depthai:{info.getDeviceId()}"
        except (AttributeError, RuntimeError):
            pass

    def _calibration_intrinsics(self, socket) -> CameraIntrinsics | None:
        prof = self.profile
        try:
            calib = self._device.readCalibration()
            matrix = calib.getCameraIntrinsics(socket, prof.width, prof.height)
        except (AttributeError, RuntimeError) as exc:
            log.warning("no DepthAI calibration intrinsics (%s); relying on frame data", exc)
            return None
        return intrinsics_from_matrix(matrix, prof.width, prof.height)

    def frames(self) -> Iterator[DepthFrame]:
        if self._queue is None:
            raise SourceError(f"{self.name}: frames() before open()")
        for frame in frames_from_queue(self._queue, self._stop.is_set, self._fallback,
                                       is_running=self._pipeline.isRunning):
            self._intrinsics = frame.intrinsics
            yield frame

    def close(self) -> None:
        self._stop.set()
        pipeline, device = self._pipeline, self._device
        self._pipeline = self._device = self._queue = None
        if pipeline is not None:
            try:
                pipeline.stop()
                pipeline.wait()
            except RuntimeError as exc:
                log.warning("DepthAI pipeline stop: %s", exc)
        if device is not None:
            try:
                device.close()
            except RuntimeError as exc:
                log.warning("DepthAI device close: %s", exc)
