"""The recording folder of interfaces.md: camera.json, depth/NNNNNN.png (16-bit), frames.csv,
labels/ and truth.jsonl (synthetic only).

Writing is crash-safe: camera.json goes first, each PNG is written under a temporary name in
the same folder and renamed into place (`os.replace` is atomic on one file system), and
frames.csv / truth.jsonl are appended and flushed after the PNG is in place. So a recording cut
off by Ctrl-C, SIGKILL or a power loss is readable up to its last complete frame.

Reading validates camera.json and the first frame up front (a wrong size or bit depth there is
a `BadFileError` naming the file); iterating skips a single unreadable frame and records it in
`RecordingReader.skipped` as (index, reason).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Self

import numpy as np
from PIL import Image

from edgemocap.errors import BadFileError
from edgemocap.frames import CameraIntrinsics, DepthFrame

log = logging.getLogger(__name__)

RECORDING_FORMAT = "edgemocap-recording"
RECORDING_VERSION = 1
DEFAULT_DEPTH_UNIT_M = 0.001
DEFAULT_FPS = 30.0
_FRAME_NAME = re.compile(r"^(\d{6,})\.png$")
# Pillow modes a 16-bit greyscale PNG opens as (by Pillow version and byte order).
_MODES_16BIT = ("I;16", "I;16B", "I;16L", "I")
# Several bad frames in a row that are readable but of the wrong size or bit depth mean the
# recording itself is inconsistent, not that one frame got damaged.
MAX_CONSECUTIVE_MISMATCHES = 3


def frame_name(index: int) -> str:
    return f"{index:06d}.png"


def _atomic_write_bytes(path: Path, data: bytes, fsync: bool) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle:
        handle.write(data)
        if fsync:
            handle.flush()
            os.fsync(handle.fileno())
    os.replace(tmp, path)


def _atomic_write_png(path: Path, image: Image.Image, fsync: bool) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle:
        image.save(handle, format="PNG", compress_level=1)
        if fsync:
            handle.flush()
            os.fsync(handle.fileno())
    os.replace(tmp, path)


def depth_to_units(depth_m: np.ndarray, depth_unit_m: float) -> np.ndarray:
    """float metres -> uint16 in `depth_unit_m` units; NaN, inf, <= 0 and too far become 0."""
    depth = np.asarray(depth_m, dtype=np.float64)
    units = np.rint(depth / depth_unit_m)
    valid = np.isfinite(units) & (units > 0) & (units <= 65535)
    return np.where(valid, units, 0).astype(np.uint16)


def uint16_png_image(values: np.ndarray) -> Image.Image:
    """A 16-bit greyscale PIL image holding exactly `values` (uint16, (H, W))."""
    values = np.ascontiguousarray(values, dtype="<u2")
    height, width = values.shape
    # frombuffer with the explicit little-endian raw mode: no mode guessing, bit-exact.
    return Image.frombuffer("I;16", (width, height), values.tobytes(), "raw", "I;16", 0, 1)


def check_output_folder(path, overwrite: bool | None = False) -> Path:
    """`path` as a Path if a recording may be written there (absent, or an empty folder, or any
    folder with overwrite=True), else BadFileError. overwrite=None: the command has no
    --overwrite (the message then does not offer it)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise BadFileError(f"{path}: exists and is not a folder")
    if path.exists() and any(path.iterdir()) and not overwrite:
        hint = "" if overwrite is None else " (use --overwrite)"
        raise BadFileError(f"{path}: folder exists and is not empty{hint}")
    return path


class RecordingWriter:
    """Writes a recording folder frame by frame (see the module docstring for crash safety).

    depth_m passed to `write` is float metres (H, W) matching `intrinsics`; values are stored
    as uint16 multiples of `depth_unit_m`, rounded; NaN/inf/negative/out-of-range become 0.
    """

    def __init__(self, directory, intrinsics: CameraIntrinsics, fps: float = DEFAULT_FPS,
                 device: str = "", depth_unit_m: float = DEFAULT_DEPTH_UNIT_M,
                 fsync: bool = False):
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps}")
        if not depth_unit_m > 0:
            raise ValueError(f"depth_unit_m must be positive, got {depth_unit_m}")
        self.directory = Path(directory)
        self.intrinsics = intrinsics
        self.fps = float(fps)
        self.device = str(device)
        self.depth_unit_m = float(depth_unit_m)
        self.fsync = fsync
        self.count = 0
        self._frames_csv = None
        self._truth = None
        self._closed = False
        self._open()

    def _open(self) -> None:
        (self.directory / "depth").mkdir(parents=True, exist_ok=True)
        intr = self.intrinsics
        camera = {
            "format": RECORDING_FORMAT, "version": RECORDING_VERSION,
            "width": int(intr.width), "height": int(intr.height),
            "fx": float(intr.fx), "fy": float(intr.fy), "cx": float(intr.cx),
            "cy": float(intr.cy), "depth_unit_m": self.depth_unit_m, "fps": self.fps,
            "device": self.device,
        }
        text = json.dumps(camera, indent=2) + "\n"
        _atomic_write_bytes(self.directory / "camera.json", text.encode(), self.fsync)
        self._frames_csv = open(self.directory / "frames.csv", "w", newline="")  # noqa: SIM115 - kept open
        self._frames_csv.write("index,timestamp_s\n")
        self._frames_csv.flush()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, depth_m: np.ndarray, labels: np.ndarray | None = None,
              truth: dict | None = None, timestamp_s: float | None = None) -> int:
        """Append one frame; returns its index."""
        if self._closed:
            raise ValueError("RecordingWriter is closed")
        depth_m = np.asarray(depth_m)
        shape = (self.intrinsics.height, self.intrinsics.width)
        if depth_m.shape != shape:
            raise ValueError(f"depth shape {depth_m.shape} != camera {shape}")
        index = self.count
        if timestamp_s is None:
            timestamp_s = index / self.fps
        if labels is not None:
            labels = np.asarray(labels)
            if labels.shape != shape or labels.dtype != np.uint8:
                raise ValueError(f"labels must be uint8 {shape}, got {labels.dtype} {labels.shape}")
        units = depth_to_units(depth_m, self.depth_unit_m)
        _atomic_write_png(self.directory / "depth" / frame_name(index), uint16_png_image(units),
                          self.fsync)
        if labels is not None:
            label_dir = self.directory / "labels"
            label_dir.mkdir(exist_ok=True)
            image = Image.fromarray(np.ascontiguousarray(labels), mode="L")
            _atomic_write_png(label_dir / frame_name(index), image, self.fsync)
        if truth is not None:
            if self._truth is None:
                self._truth = open(self.directory / "truth.jsonl", "a")  # noqa: SIM115
            record = dict(truth)
            record.setdefault("frame", index)
            self._truth.write(json.dumps(record, separators=(",", ":")) + "\n")
            self._truth.flush()
        self._frames_csv.write(f"{index},{float(timestamp_s):.6f}\n")
        self._frames_csv.flush()
        self.count += 1
        return index

    def write_frame(self, frame: DepthFrame) -> int:
        return self.write(frame.depth, frame.labels, frame.truth, frame.timestamp_s)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for handle in (self._frames_csv, self._truth):
            if handle is not None:
                if self.fsync:
                    handle.flush()
                    os.fsync(handle.fileno())
                handle.close()


class FrameReadError(BadFileError):
    """One frame of a recording cannot be used. `mismatch` is True for a readable PNG of the
    wrong size or bit depth (a recording-level problem when it is the first or repeats)."""

    def __init__(self, message: str, mismatch: bool = False):
        super().__init__(message)
        self.mismatch = mismatch


def _positive_number(camera: dict, key: str, path: Path, required: bool = True,
                     default: float | None = None) -> float:
    if key not in camera:
        if required:
            raise BadFileError(f"{path}: missing field {key!r}")
        return default
    value = camera[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise BadFileError(f"{path}: field {key!r} must be a positive number, got {value!r}")
    return float(value)


def read_camera_json(path) -> tuple[CameraIntrinsics, float, float, str]:
    """Validate camera.json; returns (intrinsics, depth_unit_m, fps, device)."""
    path = Path(path)
    if not path.is_file():
        raise BadFileError(f"{path}: missing camera.json (not an edgemocap recording?)")
    try:
        camera = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadFileError(f"{path}: cannot read camera.json: {exc}") from None
    if not isinstance(camera, dict):
        raise BadFileError(f"{path}: expected a JSON object")
    if camera.get("format") != RECORDING_FORMAT:
        raise BadFileError(
            f"{path}: unknown format {camera.get('format')!r} (expected {RECORDING_FORMAT!r})")
    if camera.get("version") != RECORDING_VERSION:
        raise BadFileError(f"{path}: unsupported recording version {camera.get('version')!r} "
                           f"(this edgemocap reads version {RECORDING_VERSION})")
    dims = {}
    for key in ("width", "height"):
        value = camera.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= 65535:
            raise BadFileError(f"{path}: field {key!r} must be a positive integer, got {value!r}")
        dims[key] = value
    fx = _positive_number(camera, "fx", path)
    fy = _positive_number(camera, "fy", path)
    centre = {}
    for key in ("cx", "cy"):
        value = camera.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
                value):
            raise BadFileError(f"{path}: field {key!r} must be a number, got {value!r}")
        centre[key] = float(value)
    depth_unit = _positive_number(camera, "depth_unit_m", path)
    fps = _positive_number(camera, "fps", path, required=False, default=DEFAULT_FPS)
    device = camera.get("device", "")
    if not isinstance(device, str):
        raise BadFileError(f"{path}: field 'device' must be a string, got {device!r}")
    intr = CameraIntrinsics(dims["width"], dims["height"], fx, fy, centre["cx"], centre["cy"])
    return intr, depth_unit, fps, device


class RecordingReader:
    """Random access and iteration over a recording folder.

    `len(reader)` counts frame slots 0..last index found in depth/ (a missing or damaged file
    inside that range is skipped when iterating, never renumbered). `read(i)` raises
    `FrameReadError` (a `BadFileError`) for a bad frame; iteration skips it and appends
    (index, reason) to `skipped`.
    """

    def __init__(self, directory):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise BadFileError(f"{self.directory}: recording folder not found")
        self.camera_path = self.directory / "camera.json"
        self.intrinsics, self.depth_unit_m, self.fps, self.device = read_camera_json(
            self.camera_path)
        self.depth_dir = self.directory / "depth"
        self._files = self._scan(self.depth_dir)
        self._length = (max(self._files) + 1) if self._files else 0
        self._label_files = self._scan(self.directory / "labels")
        self._timestamps = self._read_timestamps()
        self._truth = self._read_truth()
        self.skipped: list[tuple[int, str]] = []
        if self._length == 0:
            log.warning("%s: recording has no frames", self.depth_dir)
        elif 0 in self._files:
            self._check_first_frame()

    @staticmethod
    def _scan(folder: Path) -> dict[int, Path]:
        if not folder.is_dir():
            return {}
        files = {}
        for entry in folder.iterdir():
            match = _FRAME_NAME.match(entry.name)
            if match:
                files[int(match.group(1))] = entry
        return files

    def _read_timestamps(self) -> dict[int, float]:
        path = self.directory / "frames.csv"
        if not path.is_file():
            return {}
        stamps = {}
        try:
            with open(path, newline="") as handle:
                for row_no, row in enumerate(csv.reader(handle)):
                    if row_no == 0 and row and row[0].strip() == "index":
                        continue
                    try:
                        stamps[int(row[0])] = float(row[1])
                    except (IndexError, ValueError):
                        # A partly written last line of an interrupted recording.
                        log.warning("%s: ignoring bad row %d: %r", path, row_no + 1, row)
        except (OSError, UnicodeDecodeError) as exc:
            log.warning("%s: cannot read (%s); timestamps from fps", path, exc)
        return stamps

    def _read_truth(self) -> dict[int, dict]:
        path = self.directory / "truth.jsonl"
        if not path.is_file():
            return {}
        truth = {}
        with open(path) as handle:
            for line_no, line in enumerate(handle):
                if not line.strip():
                    continue
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    log.warning("%s: line %d is not JSON, ignored", path, line_no + 1)
                    continue
                if isinstance(record, dict):
                    truth[int(record.get("frame", line_no))] = record
        return truth

    def _check_first_frame(self) -> None:
        try:
            self._load_depth(0)
        except FrameReadError as exc:
            if exc.mismatch:
                raise BadFileError(str(exc)) from None

    def __len__(self) -> int:
        return self._length

    def timestamp(self, index: int) -> float:
        return self._timestamps.get(index, index / self.fps)

    def _load_depth(self, index: int) -> np.ndarray:
        path = self._files.get(index)
        if path is None:
            raise FrameReadError(f"{self.depth_dir / frame_name(index)}: frame file missing")
        expected = (self.intrinsics.width, self.intrinsics.height)
        try:
            with Image.open(path) as image:
                if image.format != "PNG":
                    raise FrameReadError(f"{path}: not a PNG ({image.format})", mismatch=True)
                if image.mode not in _MODES_16BIT:
                    raise FrameReadError(
                        f"{path}: depth PNG must be 16-bit greyscale, got mode {image.mode}"
                        f" (8-bit or colour)", mismatch=True)
                if image.size != expected:
                    raise FrameReadError(
                        f"{path}: size {image.size[0]}x{image.size[1]} != camera.json "
                        f"{expected[0]}x{expected[1]}", mismatch=True)
                image.load()
                values = np.array(image)
        except FrameReadError:
            raise
        except Exception as exc:  # noqa: BLE001 - Pillow raises many types for damaged files
            raise FrameReadError(f"{path}: unreadable PNG ({type(exc).__name__}: {exc})") from None
        if values.dtype != np.uint16:
            if values.min(initial=0) < 0 or values.max(initial=0) > 65535:
                raise FrameReadError(f"{path}: values outside 16 bits", mismatch=True)
            values = values.astype(np.uint16)
        return values

    def _load_labels(self, index: int) -> np.ndarray | None:
        path = self._label_files.get(index)
        if path is None:
            return None
        expected = (self.intrinsics.width, self.intrinsics.height)
        try:
            with Image.open(path) as image:
                if image.mode != "L" or image.size != expected:
                    raise FrameReadError(f"{path}: labels must be 8-bit {expected[0]}x"
                                         f"{expected[1]}, got {image.mode} {image.size}")
                image.load()
                return np.array(image, dtype=np.uint8)
        except FrameReadError:
            raise
        except Exception as exc:  # noqa: BLE001 - as above
            raise FrameReadError(f"{path}: unreadable PNG ({type(exc).__name__}: {exc})") from None

    def read(self, index: int) -> DepthFrame:
        if not 0 <= index < self._length:
            raise IndexError(f"frame {index} outside 0..{self._length - 1}")
        units = self._load_depth(index)
        depth = units.astype(np.float32) * np.float32(self.depth_unit_m)
        return DepthFrame(depth=depth, intrinsics=self.intrinsics, index=index,
                          timestamp_s=self.timestamp(index), labels=self._load_labels(index),
                          truth=self._truth.get(index))

    def read_units(self, index: int) -> np.ndarray:
        """The raw uint16 depth of frame `index`, as stored."""
        return self._load_depth(index)

    def frames(self) -> Iterator[DepthFrame]:
        """All readable frames in order; bad ones are skipped and recorded in `skipped`.

        A wrong size / bit depth before any good frame, or MAX_CONSECUTIVE_MISMATCHES in a row,
        is a recording-level `BadFileError` rather than a skip.
        """
        good = 0
        mismatches_in_row = 0
        for index in range(self._length):
            try:
                frame = self.read(index)
            except FrameReadError as exc:
                if exc.mismatch:
                    mismatches_in_row += 1
                    if good == 0 or mismatches_in_row >= MAX_CONSECUTIVE_MISMATCHES:
                        raise BadFileError(str(exc)) from None
                self.skipped.append((index, str(exc)))
                log.warning("skipping frame %d: %s", index, exc)
                continue
            mismatches_in_row = 0
            good += 1
            yield frame

    __iter__ = frames
