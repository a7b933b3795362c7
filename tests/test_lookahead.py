"""One frame of look-ahead (`edgemocap.lookahead`): which poses are averaged, and how."""

from dataclasses import replace

import numpy as np
import pytest

from edgemocap.frames import PoseResult
from edgemocap.lookahead import Lookahead, lookahead_results, smoothed_pose


class _PoseOnly:
    """Stands in for `Tracker.with_pose` where only the pose is looked at."""

    def with_pose(self, result, pose):
        return replace(result, pose=pose)


def _result(frame, value, ok=True, state="ok"):
    return PoseResult(frame, frame / 30.0, ok, pose=np.full(36, float(value)) if ok else None,
                      state=state)


def _run(results):
    smoother = Lookahead(_PoseOnly())
    out = []
    for r in results:
        out += smoother.push(r, r.frame)
    return out + smoother.flush(), smoother


def test_smoothed_pose_weights_neighbours_and_wraps_angles():
    before, pose, after = np.zeros(36), np.zeros(36), np.zeros(36)
    before[:3], after[:3] = 0.1, 0.3  # root translation, metres: not wrapped
    before[10], pose[10], after[10] = np.pi - 0.02, -np.pi + 0.02, -np.pi + 0.06  # across +-pi
    q = smoothed_pose(before, pose, after)
    assert np.allclose(q[:3], 0.1)  # (0.1 + 0 + 0.3) / 4
    assert q[10] == pytest.approx(-np.pi + 0.02 + (-0.04 + 0.04) / 4)
    assert np.allclose(q[3:10], 0.0) and np.allclose(q[11:], 0.0)


def test_every_result_comes_out_once_in_order_a_frame_late():
    results = [_result(i, i * i) for i in range(6)]
    smoother = Lookahead(_PoseOnly())
    assert smoother.push(results[0], "a") == []  # held until the next frame is in
    (tag, first), = smoother.push(results[1], "b")
    assert tag == "a" and first is results[0]  # no frame before it: as tracked
    out, smoother = _run(results)
    assert [tag for tag, _ in out] == list(range(6))
    poses = [r.pose[0] for _, r in out]
    assert poses[0] == 0 and poses[-1] == 25  # the ends as tracked
    assert poses[1:5] == [(a + 2 * b + c) / 4 for a, b, c in
                          zip([0, 1, 4, 9], [1, 4, 9, 16], [4, 9, 16, 25])]
    assert smoother.smoothed == 4


def test_losses_reinitialisations_and_gaps_are_written_as_tracked():
    results = [_result(0, 0), _result(1, 1), _result(2, 0, ok=False, state="lost"),
               _result(3, 5, state="init"), _result(4, 6), _result(5, 7), _result(7, 9),
               _result(8, 10)]
    out, smoother = _run(results)
    got = {tag: r for tag, r in out}
    assert list(got) == [0, 1, 2, 3, 4, 5, 7, 8]
    assert got[1].pose[0] == 1  # its next frame lost
    assert got[2] is results[2]  # not tracked: passed on as it is
    assert got[3].pose[0] == 5  # a (re)initialisation: not blurred with the frame before
    assert got[4].pose[0] == (5 + 12 + 7) / 4  # after one: averaged (the init pose is a pose)
    assert got[5].pose[0] == 7  # the next frame two later (a dropped frame): uneven spacing
    assert smoother.smoothed == 1


def test_flush_releases_the_held_pose_and_the_next_one_still_averages():
    smoother = Lookahead(_PoseOnly())
    smoother.push(_result(0, 0), 0)
    smoother.push(_result(1, 4), 1)
    (_, held), = smoother.flush()  # no frame came for a while
    assert held.pose[0] == 4 and smoother.flush() == []
    smoother.push(_result(2, 8), 2)
    (_, r), = smoother.push(_result(3, 8), 3)
    assert r.pose[0] == (4 + 16 + 8) / 4


def test_lookahead_results_frames():
    results = [_result(i, i) for i in range(3)]
    assert list(lookahead_results(_PoseOnly(), results, 0)) == results
    assert [r.frame for r in lookahead_results(_PoseOnly(), results, 1)] == [0, 1, 2]
    with pytest.raises(ValueError, match="0 or 1"):
        list(lookahead_results(_PoseOnly(), results, 2))
