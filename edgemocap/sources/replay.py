"""Replay a recording folder (see `edgemocap.recording`) as a depth source.

realtime=True paces frames by frames.csv timestamps (or 1/fps), divided by `speed`;
realtime=False delivers them as fast as the consumer takes them (`live` is then False, so a
daemon applies back-pressure instead of dropping frames). loop=True starts over at the end,
with frame indices and timestamps continuing to grow.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from edgemocap.errors import SourceError
from edgemocap.frames import DepthFrame
from edgemocap.recording import RecordingReader
from edgemocap.sources.base import DepthSource


class ReplaySource(DepthSource):
    OPTIONS = ("realtime", "loop", "speed", "fps", "profile")

    def __init__(self, directory, realtime: bool = True, loop: bool = False,
                 speed: float = 1.0, fps: float | None = None, profile=None):
        super().__init__()
        if profile is not None:
            raise SourceError("a replay source takes no device profile")
        if not speed > 0:
            raise SourceError(f"replay speed must be positive, got {speed}")
        self.directory = Path(directory)
        self.realtime = bool(realtime)
        self.loop = bool(loop)
        self.speed = float(speed)
        self._fps_override = fps
        self.live = self.realtime
        self.name = f"replay:{self.directory}"
        self.reader: RecordingReader | None = None
        self.skipped: list[tuple[int, str]] = []

    def open(self) -> None:
        # BadFileError (missing camera.json, wrong first frame) goes to the caller as it is.
        self.reader = RecordingReader(self.directory)
        self._intrinsics = self.reader.intrinsics
        self.fps = float(self._fps_override or self.reader.fps)
        self._stop.clear()

    def _timestamp(self, index: int) -> float:
        if self._fps_override:
            return index / self.fps
        return self.reader.timestamp(index)

    def frames(self) -> Iterator[DepthFrame]:
        if self.reader is None:
            raise SourceError(f"{self.name}: frames() before open()")
        if len(self.reader) == 0:
            return
        period = 1.0 / self.fps
        first_ts = self._timestamp(0)
        span = self._timestamp(len(self.reader) - 1) - first_ts + period
        wall_start = time.monotonic()
        lap = 0
        while not self._stop.is_set():
            self.reader.skipped = []
            for frame in self.reader.frames():
                ts = self._timestamp(frame.index) - first_ts + lap * span
                if self.realtime:
                    delay = wall_start + ts / self.speed - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        return
                if self._stop.is_set():
                    return
                # Keep the recording's numbering (a skipped frame leaves a gap) so outputs
                # can be matched with truth.jsonl by index.
                yield replace(frame, index=frame.index + lap * len(self.reader), timestamp_s=ts)
            self.skipped.extend((i + lap * len(self.reader), why)
                                for i, why in self.reader.skipped)
            if not self.loop:
                return
            lap += 1

    def close(self) -> None:
        self._stop.set()
        self.reader = None
