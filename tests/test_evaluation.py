"""The error split of `edgemocap eval --feed`: the tracker fed a perfect forest or perfect markers.

On the bundled demo walk (left out of the pose database). Measured on 20 frames: forest 36 mm,
true labels 29 mm, true markers 10 mm MPJPE; the bounds leave room for noise but fail if the
truth is not what reaches the solver (it would then track like the forest).
"""

from importlib import resources

import pytest

from edgemocap.evaluation import run_motion

DATA = resources.files("edgemocap") / "data"


def _run(feed):
    return run_motion(DATA / "demo_walk.amc", DATA / "demo_subject.asf", max_frames=20,
                      motion_name="02/02_01.amc", feed=feed).summary()


def test_feeding_the_truth_splits_the_error_between_the_stages():
    forest, labels, anchors = (_run(feed) for feed in ("forest", "labels", "anchors"))
    assert forest["condition"] == "all three terms"
    assert labels["condition"] == "all three terms, true labels"
    assert anchors["condition"] == "all three terms, true markers"
    for s in (forest, labels, anchors):
        assert s["tracked_pct"] == 100
    print({s["condition"]: round(s["mpjpe_mm"], 1) for s in (forest, labels, anchors)})
    assert anchors["mpjpe_mm"] < 25
    assert anchors["mpjpe_mm"] < 0.6 * labels["mpjpe_mm"]
    assert labels["mpjpe_mm"] < forest["mpjpe_mm"]


def test_an_unknown_feed_is_refused():
    with pytest.raises(ValueError, match="feed must be one of"):
        _run("oracle")
