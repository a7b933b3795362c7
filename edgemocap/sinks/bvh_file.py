"""A BVH file written frame by frame that is valid at every moment, even after SIGKILL.

The header's frame count is a fixed-width field (`Frames: 0000000042`). Each frame appends its
MOTION line, then rewrites that field in place, both with positioned writes (`os.pwrite`) on an
unbuffered descriptor: once a call returns, the bytes are in the kernel and survive the
process being killed. The worst a kill between the two writes leaves is one line more than
the count, which readers ignore.

Frames whose result is not ok repeat the last good pose (the rest pose before the first), so
frame k of the file is input frame k and the frame time stays right.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from edgemocap.frames import PoseResult
from edgemocap.sinks.base import PoseSink

COUNT_WIDTH = 10


def _format_frame(values) -> str:
    from edgemocap.bvh import format_frame

    return format_frame(values)


class BvhFileSink(PoseSink):
    """layout: an `edgemocap.bvh.BvhLayout` (hierarchy_text, channel_count, frame_values)."""

    name = "bvh"

    def __init__(self, path, layout, fps: float = 30.0, fsync_on_close: bool = True):
        super().__init__()
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.layout = layout
        self.fps = float(fps)
        self.fsync_on_close = fsync_on_close
        self._fd: int | None = None
        self._end = 0
        self._count_offset = 0
        self._last = np.zeros(layout.channel_count)

    def open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        hierarchy = self.layout.hierarchy_text()
        if not hierarchy.endswith("\n"):
            hierarchy += "\n"
        head = (hierarchy + "MOTION\n").encode("ascii")
        count_label = b"Frames: "
        tail = f"\nFrame Time: {1.0 / self.fps:.8f}\n".encode("ascii")
        self._count_offset = len(head) + len(count_label)
        header = head + count_label + b"0" * COUNT_WIDTH + tail
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.pwrite(self._fd, header, 0)
        self._end = len(header)
        self.frames = 0

    def write(self, result: PoseResult) -> None:
        if self._fd is None:
            raise ValueError("BvhFileSink is not open")
        if result.ok and result.pose is not None:
            values = np.asarray(self.layout.frame_values(result.pose))
            if values.shape != (self.layout.channel_count,):
                raise ValueError(f"frame_values gave shape {values.shape}")
            self._last = values
        line = (_format_frame(self._last) + "\n").encode("ascii")
        os.pwrite(self._fd, line, self._end)
        self._end += len(line)
        self.frames += 1
        os.pwrite(self._fd, f"{self.frames:0{COUNT_WIDTH}d}".encode("ascii"), self._count_offset)

    def close(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if self.fsync_on_close:
                os.fsync(fd)
        finally:
            os.close(fd)
