"""Calibration from a depth stream: wait for a still T-pose, take 10 frames, fit the actor.

Uses the tracker's image stages (segmentation, forest, markers) with the standard skeleton to
find the T-pose; the frames are then labelled with the T-pose forest when it is installed
(data/forest_tpose.npz), else with the tracking forest (trained with T-poses among its views).

Besides the markers, the fit gets joints measured where neighbouring part labels meet
(`joint_boundaries`): knee, hip, neck base and head base heights, elbow and shoulder positions
along the arm line. Each is the median over the window's frames, minus the bias measured on
synthetic T-poses (data/marker_bias_tpose.json "boundary_bias_m"; e.g. the knee boundary sits
~2 cm below the joint, where the thigh's rounded end covers the shin).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import replace

import numpy as np

from edgemocap.calibration.cylinders import fit_cylinder, fit_elliptic_cylinder
from edgemocap.calibration.fit import FitResult, fit_actor
from edgemocap.calibration.skeleton_prior import bundled_skeleton_prior
from edgemocap.calibration.tpose import is_still, tpose_problem
from edgemocap.errors import EdgemocapError
from edgemocap.frames import BODY_PARTS, DepthFrame

N_FRAMES = 10
LABEL_STRIDE = 2  # pixel grid the T-pose frames are labelled on (tracking uses a coarser one)
# part -> the bone whose length the part's cylinder measures (clean single-bone parts only)
CYLINDER_BONES = {"l_upper_arm": "lhumerus", "r_upper_arm": "rhumerus",
                  "l_upper_leg": "lfemur", "r_upper_leg": "rfemur"}


class CalibrationError(EdgemocapError):
    """The stream did not give a usable T-pose; the message says what the performer should do."""


def _cut_off(obs) -> str | None:
    top, left, bottom, right = obs.segmentation.bbox
    h, w = obs.depth.shape
    if top <= 2:
        return "the head is cut off at the top of the image: step back or tilt the camera up"
    if bottom >= h - 2:
        return "the feet are cut off at the bottom of the image: step back or tilt it down"
    if left <= 2 or right >= w - 2:
        return "an arm is cut off at the side of the image: move to the centre or step back"
    return None


def part_points(obs, frame: DepthFrame, world_from_camera: np.ndarray) -> dict:
    """World points of each part (argmax label with probability > 0.5)."""
    parts = obs.parts
    intr = frame.intrinsics
    cam = intr.back_project(parts.rows, parts.cols, obs.depth[parts.rows, parts.cols])
    world = cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    label = np.argmax(parts.probs, axis=1)
    sure = parts.probs.max(axis=1) > 0.5
    return {name: world[(label == k) & sure & (cam[:, 2] > 0)] for k, name in enumerate(BODY_PARTS)}


def label_boundary(near: np.ndarray, far: np.ndarray) -> float | None:
    """The cut c along a line that best separates two labels' coordinates (`near` below c,
    `far` above): fewest points on the wrong side, the middle of the best run of cuts. A
    decision stump, not percentiles: a few mislabelled pixels at the far end of a limb move
    a 3rd percentile by centimetres but the stump's cut by nothing."""
    if len(near) == 0 or len(far) == 0:
        return None
    values = np.concatenate([near, far])
    order = np.argsort(values, kind="stable")
    is_far = np.concatenate([np.zeros(len(near)), np.ones(len(far))])[order]
    v = values[order]
    # wrong(c after k points) = far points among the first k + near points after them
    wrong = np.concatenate([[0.0], np.cumsum(is_far)]) + (len(near) - np.concatenate(
        [[0.0], np.cumsum(1.0 - is_far)]))
    best = np.flatnonzero(wrong == wrong.min())
    k = int(best[len(best) // 2])
    if k == 0:
        return float(v[0])
    if k == len(v):
        return float(v[-1])
    return float(0.5 * (v[k - 1] + v[k]))


# joint measured -> (bone whose END is the joint, part on the near side, part on the far side,
# direction): "height" = along world up (near below far), "span" = along the T-pose arm line
# outwards (near inside far). "l"/"r" are filled in per side; centre rows have no side.
BOUNDARIES = (
    ("{s}femur", "{s}_lower_leg", "{s}_upper_leg", "height"),  # knee
    ("{s}hipjoint", "{s}_upper_leg", "{s}_waist", "height"),  # hip
    ("thorax", "torso", "neck", "height"),  # neck base
    ("lowerneck", "neck", "head", "height"),  # head base (upperneck starts the head part)
    ("{s}humerus", "{s}_upper_arm", "{s}_lower_arm", "span"),  # elbow
    ("{s}clavicle", "{s}_shoulder", "{s}_upper_arm", "span"),  # shoulder
)
_MIN_POINTS = 30
# bone (with its side) -> "height" | "span"
BOUNDARY_KINDS = {bone.format(s=side): kind for bone, _, _, kind in BOUNDARIES
                  for side in (("l", "r") if "{s}" in bone else ("",))}


def side_free(bone: str) -> str:
    """"lfemur" -> "femur"; centre bones unchanged (the bias table's keys)."""
    return bone[1:] if bone[0] in "lr" and bone not in ("lowerneck", "lowerback") else bone


def _arm_axis(points: dict):
    """Unit horizontal world vector towards the performer's left, from the shoulder labels."""
    ls, rs = points["l_shoulder"], points["r_shoulder"]
    if len(ls) < 20 or len(rs) < 20:
        return None
    axis = ls.mean(axis=0) - rs.mean(axis=0)
    axis[1] = 0.0
    norm = np.linalg.norm(axis)
    return axis / norm if norm >= 0.1 else None


def joint_boundaries(points: dict) -> dict:
    """{bone: value} for one frame's part points (`part_points`): heights (m above the floor)
    for "height" rows; for "span" rows the position along the arm line (`_arm_axis`, world
    origin) counted outwards: + towards the left for l bones, towards the right for r bones."""
    out = {}
    axis = _arm_axis(points)
    for bone, near, far, kind in BOUNDARIES:
        for side, sign in ((("l", 1.0), ("r", -1.0)) if "{s}" in bone else (("", 1.0),)):
            a, b = points[near.format(s=side)], points[far.format(s=side)]
            if len(a) < _MIN_POINTS or len(b) < _MIN_POINTS:
                continue
            if kind == "height":
                cut = label_boundary(a[:, 1], b[:, 1])
            elif axis is not None:
                cut = label_boundary(sign * (a @ axis), sign * (b @ axis))
            else:
                continue
            out[bone.format(s=side)] = cut
    return out


def head_top(obs, frame: DepthFrame) -> float | None:
    """Height above the floor (m) of the person's highest points (99.8th percentile of the
    mask's heights), or None without a floor."""
    if obs.segmentation.floor_plane is None:
        return None
    world = obs.segmentation.world_from_camera
    intr = frame.intrinsics
    rows, cols = np.nonzero(obs.segmentation.mask & (obs.depth > 0))
    if rows.size == 0:
        return None
    cam = intr.back_project(rows, cols, obs.depth[rows, cols])
    return float(np.percentile(cam @ world[1, :3] + world[1, 3], 99.8))


def boundary_bias() -> dict:
    """{bone (side-free): metres} the label boundaries sit off the true joints on synthetic
    T-poses (tools/measure_marker_bias.py --tpose); {} when the table has none."""
    import json
    from importlib import resources

    path = resources.files("edgemocap") / "data" / "marker_bias_tpose.json"
    return dict(json.loads(path.read_text()).get("boundary_bias_m", {}))


def _median_boundaries(per_frame: list[dict], bias: dict) -> tuple[dict, dict]:
    """Median over frames minus the bias (keys side-free: "femur", "thorax", ...); returns
    heights and spans, the spans as positions along the axis towards the performer's left."""
    heights, spans = {}, {}
    for bone in sorted({b for frame in per_frame for b in frame}):
        values = [f[bone] for f in per_frame if bone in f]
        if len(values) < max(1, len(per_frame) // 2):
            continue
        value = float(np.median(values)) - float(bias.get(side_free(bone), 0.0))
        if BOUNDARY_KINDS[bone] == "height":
            heights[bone] = value
        else:  # outwards -> along the axis towards the performer's left
            spans[bone] = -value if bone[0] == "r" else value
    return heights, spans


def calibrate(frames: Iterable[DepthFrame], tracker, timeout_s: float = 60.0,
              log: Callable[[str], None] = print, seed: int = 0) -> FitResult:
    """Run on frames until N_FRAMES still T-pose frames are seen; returns the fit.

    Raises CalibrationError with the last problem seen when the stream ends or times out.
    """
    t0 = time.monotonic()
    window: list = []
    last_problem = "no frames"
    said = None
    for frame in frames:
        if time.monotonic() - t0 > timeout_s:
            break
        obs = tracker.observe(frame)
        problem = None
        if obs.markers_world is None:
            problem = "no person in view: stand 2-3.5 m in front of the camera"
        else:
            problem = _cut_off(obs) or tpose_problem(obs.markers_world)
        if problem is None:
            window.append((frame, obs))
            if len(window) > N_FRAMES:
                window.pop(0)
            if len(window) == N_FRAMES and is_still(
                    [o.markers_world.positions for _, o in window]):
                break
            continue
        window.clear()
        last_problem = problem
        if problem != said:
            log(f"waiting for a T-pose: {problem}")
            said = problem
    else:
        if len(window) < N_FRAMES:
            raise CalibrationError(f"no usable T-pose in the stream ({last_problem})")
    if len(window) < N_FRAMES:
        raise CalibrationError(f"no still T-pose within {timeout_s:.0f} s ({last_problem})")
    # the still T-pose was found with the tracking forest; label it again with the T-pose
    # forest (trained on T-poses only) on a finer pixel grid: the joints come from label
    # boundaries, and time is not short here
    forest = getattr(tracker, "tpose_forest", None) or tracker.forest
    window = [(f, tracker.relabel(f, o, forest, LABEL_STRIDE)) for f, o in window]
    markers = np.stack([o.markers_world.positions for _, o in window])
    present = np.stack([o.markers_world.present for _, o in window])
    first_frame, first = window[0]
    world_from_camera = first.segmentation.world_from_camera
    frame_points = [part_points(o, f, o.segmentation.world_from_camera) for f, o in window]
    points = frame_points[0]  # the cylinders and the arm line come from the first frame
    per_frame = [joint_boundaries(p) for p in frame_points]
    axis = _arm_axis(points)
    rng = np.random.default_rng(seed)
    radii, initial = {}, {}
    for part, pts in points.items():
        if part == "torso":  # an elliptic cross-section: wide across, shallower front to back
            cam_centre = world_from_camera[:3, 3]
            torso = fit_elliptic_cylinder(pts, pts.mean(axis=0) - cam_centre) if len(pts) else None
            if torso is not None:
                radii["torso"] = round(torso.half_width, 4)
                radii["torso_depth"] = round(torso.half_depth, 4)
            continue
        cyl = fit_cylinder(pts, rng)
        if cyl is None:
            continue
        radii[part] = round(cyl.radius, 4)
        if part in CYLINDER_BONES:
            initial[CYLINDER_BONES[part]] = cyl.length
    bias = boundary_bias()
    tops = [head_top(o, f) for f, o in window]
    tops = [t for t in tops if t is not None]
    # a camera below the head sees its front, not its top: the bias table corrects that
    measured = float(np.median(tops)) - float(bias.get("head_top", 0.0)) if tops else None
    from edgemocap.calibration.fit import standing_height
    from edgemocap.markerset import default_marker_offsets
    from edgemocap.skeleton.standard import standard_skeleton

    # the typical offsets were measured on performers around the standard height: scale them
    standard = standard_skeleton()
    scale = 1.0 if measured is None else measured / standing_height(standard)
    heights, spans = _median_boundaries(per_frame, bias)
    span_points = {} if axis is None else {bone: value * axis for bone, value in spans.items()}
    fit = fit_actor(standard, bundled_skeleton_prior(), markers, present,
                    measured_height=measured, initial_lengths=initial, limb_radii=radii,
                    default_offsets=scale * default_marker_offsets(tpose=True),
                    joint_heights=heights, joint_spans=span_points)
    # The fitted offsets v describe markers on a T-pose; in motion the markers sit elsewhere
    # on the limbs (other views, other bends), and tracking with v was 3-9% worse in MPJPE
    # than with the typical motion offsets (tools/eval_calibration.py --tuning
    # --default-offsets: 84/108/113/107 mm vs 77/105/108/107, true skeleton 75/106/115/106).
    # The actor file therefore stores the motion table (for the build the radii give: the
    # modes sit elsewhere on a heavy body); v only serves the fit.
    build = fit.actor.body_shape(fit.skeleton)
    girth = None if build is None else build.girth
    fit = replace(fit, actor=replace(
        fit.actor, marker_offsets=default_marker_offsets(girth=girth),
        info={**fit.actor.info, "marker_offsets": "motion table" + (
            "" if girth is None else f" for girth {girth:.2f}")}))
    return fit
