"""The pose stream of interfaces.md: one JSON object per input frame, flushed per line.

Extension of the contract (allowed: extending only): a `state` key with the tracker state
(ok | lost | init | no_person | bad_frame | error).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from edgemocap.frames import BODY_PARTS, PoseResult
from edgemocap.sinks.base import PoseSink

TIMING_KEYS = ("segment", "forest", "markers", "knn", "prior", "solve", "total")


def _number(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _vector(values) -> list:
    return [_number(v) for v in np.asarray(values, dtype=np.float64).ravel()]


def pose_record(result: PoseResult) -> dict:
    """The JSON object of one frame (plain Python types; NaN/inf become null)."""
    record: dict = {"frame": int(result.frame), "t": _number(result.t), "ok": bool(result.ok)}
    if result.ok:
        record["joints"] = {name: _vector(p) for name, p in (result.joints or {}).items()}
        record["angles"] = {name: _vector(a) for name, a in (result.angles_deg or {}).items()}
    markers = {part: None for part in BODY_PARTS}
    if result.markers is not None:
        m = result.markers
        for k, part in enumerate(BODY_PARTS):
            if bool(m.present[k]) and np.all(np.isfinite(m.positions[k])):
                markers[part] = _vector(m.positions[k])
    record["markers"] = markers
    record["world_from_camera"] = [_vector(row) for row in np.asarray(result.world_from_camera)]
    ms = {key: 0.0 for key in TIMING_KEYS}
    ms.update({key: _number(v) for key, v in result.timings_ms.items()})
    record["ms"] = ms
    record["state"] = str(result.state)
    return record


class JsonlSink(PoseSink):
    """Writes `pose_record` lines to `path` ("-" = standard output), flushed per frame."""

    name = "jsonl"

    def __init__(self, path):
        super().__init__()
        self.path = path if path == "-" else Path(path)
        self._file = None

    def open(self) -> None:
        if self.path == "-":
            self._file = sys.stdout
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 - long-lived
        self.frames = 0

    def write(self, result: PoseResult) -> None:
        line = json.dumps(pose_record(result), separators=(",", ":"), allow_nan=False)
        self._file.write(line + "\n")
        self._file.flush()
        self.frames += 1

    def close(self) -> None:
        if self._file is not None and self._file is not sys.stdout:
            self._file.close()
        self._file = None
