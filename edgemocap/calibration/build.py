"""The performer's build (`BodyShape`: girth, torso depth, limb girth) from the T-pose radii.

Calibration fits an elliptic cylinder to the torso's points and a cylinder to each limb's
(`cylinders`, the actor's `limb_radii`). The tracker's depth term and depth check compare the
depth image with a body model; with the model's default build a heavy performer's surface
lies outside the model and pulls the bones towards the camera, a thin one's inside. The
radii give the model's build parameters back: each measured radius over what calibration
measures on the body model itself at girth 1 on a skeleton of the same size.

Those per-size constants were measured on renders of the body model (8 builds: heights
1.60 / 1.80 m x girth 0.8 / 1.0 / 1.2 / 1.4, the tuning kick 135_07's T-pose, Kinect noise;
least squares of radius against size x girth). The torso's half-width gives the girth to
within 0.02 on all eight (0.79 0.99 1.20 1.41 0.80 0.98 1.20 1.42); single limbs scatter by
up to 0.13, so the limb girth is the median over the four limb pairs, relative to the girth.
"""

from __future__ import annotations

import numpy as np

from edgemocap.body.model import REFERENCE_HEIGHT_M, BodyShape

TORSO_HALF_WIDTH_PER_SIZE = 0.1515  # m, the elliptic cylinder's half-width at girth 1
TORSO_HALF_DEPTH_PER_SIZE = 0.1095  # m, its half-depth at girth 1, torso depth 1
LIMB_RADIUS_PER_SIZE = {"upper_arm": 0.0306, "lower_arm": 0.0225, "upper_leg": 0.0444,
                        "lower_leg": 0.0356}  # m, a cylinder through each limb at girth 1
# the builds the estimate may give: `BodyShape.random`'s training range, and a little beyond
GIRTH_RANGE = (0.7, 1.6)
TORSO_DEPTH_RANGE = (0.75, 1.35)
LIMB_GIRTH_RANGE = (0.8, 1.25)


def build_from_radii(radii: dict, skeleton) -> BodyShape | None:
    """The build whose body model, on `skeleton`, calibration would measure as `radii` (the
    actor's `limb_radii`, metres); None without the torso's fit (nothing to go on)."""
    width = radii.get("torso")
    if not width or width <= 0:
        return None
    size = skeleton.height_estimate() / REFERENCE_HEIGHT_M
    girth = float(np.clip(width / (TORSO_HALF_WIDTH_PER_SIZE * size), *GIRTH_RANGE))
    depth = radii.get("torso_depth")
    torso_depth = 1.0
    if depth and depth > 0:
        torso_depth = float(np.clip(depth / (TORSO_HALF_DEPTH_PER_SIZE * size * girth),
                                    *TORSO_DEPTH_RANGE))
    limbs = []
    for limb, per_size in LIMB_RADIUS_PER_SIZE.items():
        sides = [radii[f"{s}_{limb}"] for s in ("l", "r") if radii.get(f"{s}_{limb}", 0) > 0]
        if sides:
            limbs.append(float(np.mean(sides)) / (per_size * size * girth))
    limb_girth = float(np.clip(np.median(limbs), *LIMB_GIRTH_RANGE)) if limbs else 1.0
    return BodyShape(girth=girth, torso_depth=torso_depth, limb_girth=limb_girth)
