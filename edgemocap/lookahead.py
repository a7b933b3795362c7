"""One frame of look-ahead: each tracked pose averaged with its two neighbours before it is written.

The tracker is causal (`edgemocap.pose_estimator`: the smoothness term reads the two poses
before, never the one after), so what jitter is left in its poses can only be taken out once
the next frame is in. `Lookahead` holds each result back by one frame and writes

    q_t' = q_t + (wrap(q_{t-1} - q_t) + wrap(q_{t+1} - q_t)) / 4    ((1, 2, 1) / 4 weights)

for every pose DoF (root translation too; the angles' differences wrapped to +-pi), with the
joints and angles of `PoseResult` worked out again from q_t'. A pose is written as tracked when
it or a neighbour was not tracked, when it or the next one is a (re)initialisation (a jump the
average would only blur), or when the frames are not evenly spaced (a dropped frame).

Why: chosen on the tuning motions (`heldout.TUNING_MOTIONS` + `_2` on a treadmill, three noise
seeds, every tracked frame's signed per-DoF error kept and the filters applied afterwards; deg
over the 30 body DoFs, the mean of the 42 runs): as tracked 1.445, (1, 2, 1) / 4 1.322, a plain
3-frame mean 1.328, (1, 3, 1) / 5 1.329, (1, 4, 1) / 6 1.339, a 5-frame quadratic
(Savitzky-Golay, two frames late) 1.355, (1, 2, 3, 2, 1) / 9 1.357. Held out the same way: as
tracked 1.541, (1, 2, 1) / 4 1.422, the 3-frame mean 1.431, Savitzky-Golay 1.455. Causal filters
of the output (exponential at 0.5 / 0.7, Holt's) were all worse than none (held out, 1.83-2.11
against 1.79 pooled over frames, measured at an earlier stage). What is left is mostly a bias
per motion and DoF (the head's yaw, the feet), which no filter removes. Weights chosen per
DoF among these 3-frame kernels on the tuning runs (the spine, neck and twists then take the
plain mean, the knees (1, 4, 1) / 6): held out 1.422 -> 1.411, the head's yaw 4.81 -> 4.78:
not worth a table per DoF. Run through the
product (`edgemocap eval`, tuning, three seeds; deg / MPJPE mm / mAP@10cm %): on a treadmill
1.45 / 6.8 / 99.8 -> 1.32 / 6.8 / 99.8, crossing the room 2.68 / 15.6 / 90.5 -> 2.50 / 15.3 /
90.6 (the other scenes: the history table of docs/results.md).

The cost is latency: a pose leaves one frame later (33 ms at 30 fps). The work is small: a
`push` took 0.13 ms against 12.1 ms for the frame's `Tracker.process` (medians, the bundled walk,
60 frames, measured in the same loop on a busy box: x0.010). `lookahead_frames: 0`
(`TrackerConfig`; `edgemocap track --lookahead 0`) writes each pose as soon as it is tracked.
The tracker's own state is untouched: its next frame is tracked from the unsmoothed poses.
"""

from __future__ import annotations

import numpy as np

from edgemocap.frames import PoseResult
from edgemocap.skeleton.pose import ROOT_TRANSLATION

ANGLES_FROM = ROOT_TRANSLATION.stop  # pose DoFs from here on are angles (radians)


def _wrap(d: np.ndarray) -> np.ndarray:
    return (d + np.pi) % (2.0 * np.pi) - np.pi


def smoothed_pose(before: np.ndarray, pose: np.ndarray, after: np.ndarray) -> np.ndarray:
    """(1, 2, 1) / 4 of three poses, the angles' differences to `pose` wrapped to +-pi."""
    d_before, d_after = before - pose, after - pose
    d_before[ANGLES_FROM:] = _wrap(d_before[ANGLES_FROM:])
    d_after[ANGLES_FROM:] = _wrap(d_after[ANGLES_FROM:])
    return pose + 0.25 * (d_before + d_after)


def _continues(before: PoseResult, result: PoseResult, after: PoseResult) -> bool:
    """Whether `result` sits inside one tracked run: its neighbours tracked, neither it nor the
    next frame a (re)initialisation, the three evenly spaced."""
    if not (before.ok and result.ok and after.ok):
        return False
    if result.state != "ok" or after.state != "ok":
        return False
    return after.frame - result.frame == result.frame - before.frame > 0


class Lookahead:
    """Holds each tracker result one frame back and releases it smoothed (module doc).

    `push(result, tag)` returns the (tag, result) pairs ready to write (none for the first
    frame, then one per frame); `flush()` releases the one held (at the end of a stream, or
    when no frame came for a while). tag is carried along untouched (the daemon's capture
    time). `tracker` works out joints and angles of a smoothed pose (`Tracker.with_pose`)."""

    def __init__(self, tracker):
        self.tracker = tracker
        self._before: PoseResult | None = None  # the last result released, as tracked
        self._held: tuple | None = None  # (tag, result) waiting for its next frame
        self.smoothed = 0  # how many results were released averaged (tests, tools)

    def push(self, result: PoseResult, tag=None) -> list[tuple]:
        out = []
        if self._held is not None:
            out.append(self._release(result))
        self._held = (tag, result)
        return out

    def flush(self) -> list[tuple]:
        if self._held is None:
            return []
        return [self._release(None)]

    def _release(self, after: PoseResult | None) -> tuple:
        tag, result = self._held
        self._held = None
        before, self._before = self._before, result
        if before is None or after is None or not _continues(before, result, after):
            return tag, result
        self.smoothed += 1
        pose = smoothed_pose(np.asarray(before.pose, np.float64), np.asarray(result.pose,
                                                                                np.float64),
                             np.asarray(after.pose, np.float64))
        return tag, self.tracker.with_pose(result, pose)


def lookahead_results(tracker, results, frames: int = 1):
    """`results` (an iterable of `PoseResult`) released through a `Lookahead` when frames is 1,
    as they are when 0."""
    if frames not in (0, 1):
        raise ValueError(f"lookahead frames must be 0 or 1, got {frames}")
    if frames == 0:
        yield from results
        return
    smoother = Lookahead(tracker)
    for result in results:
        for _tag, out in smoother.push(result):
            yield out
    for _tag, out in smoother.flush():
        yield out
