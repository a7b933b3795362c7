"""The typical marker offsets (data/marker_bias.json) and how a performer's build moves them."""

import json
from importlib import resources

import numpy as np
import pytest

from edgemocap.body.model import BodyShape
from edgemocap.frames import PART_INDEX
from edgemocap.markerset import default_marker_offsets


def _table():
    return json.loads((resources.files("edgemocap") / "data" / "marker_bias.json").read_text())


def test_the_table_is_kept_for_an_unknown_or_slighter_build():
    table = default_marker_offsets()
    reference = _table()["girth_reference"]
    np.testing.assert_array_equal(default_marker_offsets(girth=None), table)
    np.testing.assert_array_equal(default_marker_offsets(girth=0.85), table)
    np.testing.assert_array_equal(default_marker_offsets(girth=reference), table)
    # the T-pose table (calibration's fit) has no build term
    np.testing.assert_array_equal(default_marker_offsets(tpose=True, girth=1.4),
                                  default_marker_offsets(tpose=True))


def test_a_heavier_build_moves_the_torso_forward_and_the_leg_markers_down():
    data = _table()
    table = default_marker_offsets()
    heavy = default_marker_offsets(girth=1.35)
    moved = heavy - table
    step = 1.35 - data["girth_reference"]
    slope = np.array([data["girth_slope_m"][p] for p in data["offsets_m"]])
    np.testing.assert_allclose(moved, slope * step, atol=1e-12)
    # measured, not assumed: what the slopes say about the body (anchor bone's rest frame:
    # +z forward, +y up along the spine, legs pointing down -y)
    assert moved[PART_INDEX["torso"], 2] > 0.01
    for part in ("l_upper_leg", "r_upper_leg", "l_lower_leg", "r_lower_leg"):
        assert moved[PART_INDEX[part], 1] < -0.01


@pytest.mark.parametrize("girth", [0.0, -1.0, float("nan"), float("inf")])
def test_a_bad_girth_is_an_error(girth):
    with pytest.raises(ValueError, match="girth"):
        default_marker_offsets(girth=girth)


def test_tracker_load_takes_the_offsets_of_the_build_it_is_given():
    from edgemocap.tracker import Tracker

    heavy = BodyShape(girth=1.3)
    tracker = Tracker.load(body_shape=heavy)
    np.testing.assert_array_equal(tracker.marker_offsets, default_marker_offsets(girth=1.3))
    np.testing.assert_array_equal(Tracker.load().marker_offsets, default_marker_offsets())


def _tool(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_girth_slope_is_fitted_through_each_sequence_median():
    """tools/measure_marker_bias.py's line per part: sequences of different lengths weigh
    alike, frame outliers do not move a sequence's median."""
    girth_slopes = _tool("measure_marker_bias").girth_slopes
    rng = np.random.default_rng(3)
    true_slope = np.array([0.0, -0.12, 0.11])
    offsets, girths = [[] for _ in range(15)], [[] for _ in range(15)]
    sequence_girths = rng.uniform(0.8, 1.4, 12)
    for n, g in enumerate(sequence_girths):
        for _ in range(5 + 20 * (n % 3)):  # 5, 25 or 45 frames
            frame = np.array([0.01, 0.02, -0.01]) + true_slope * (g - 1.1)
            frame = frame + rng.normal(0.0, 0.003, 3)
            if rng.random() < 0.1:
                frame = frame + 0.5  # a mode on the wrong limb
            offsets[8].append(frame)
            girths[8].append((n, g))
    slope, reference, stderr = girth_slopes(offsets, girths)
    assert reference == pytest.approx(sequence_girths.mean())
    np.testing.assert_allclose(slope[8], true_slope, atol=0.01)
    assert np.all(stderr[8] < 0.01)
    assert np.all(slope[0] == 0.0)  # a part with no samples keeps no slope
