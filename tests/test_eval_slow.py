"""The paper's cross-validation and ablation on one held-out CMU walk (slow: --runslow).

Bounds are loose against the measured figures (docs/eval/results.md: 16_16 MPJPE 4 mm), so a
regression in any stage (forest, markers, KNN, prior, solver) fails it, noise does not.
"""

import pytest
from shared_data import require_shared

from edgemocap.evaluation import run_motion

pytestmark = pytest.mark.slow


def test_crossval_and_ablation_on_a_held_out_walk(shared_mocap):
    amc = require_shared(shared_mocap / "cmu" / "16" / "16_16.amc")
    asf = require_shared(shared_mocap / "cmu" / "16" / "16.asf")
    full = run_motion(amc, asf, "all three terms", max_frames=60, motion_name="16/16_16.amc")
    ik = run_motion(amc, asf, "markers only (IK)", max_frames=60, motion_name="16/16_16.amc")
    s_full, s_ik = full.summary(), ik.summary()
    assert s_full["tracked_pct"] >= 95
    assert s_full["mpjpe_mm"] < 50
    assert s_full["map10_pct"] > 85
    assert s_full["angle_err_deg"] < s_ik["angle_err_deg"]  # the prior helps, as in the paper
