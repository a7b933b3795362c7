"""Is the performer holding a T-pose? Decided on world-frame markers (Y up) of one frame."""

from __future__ import annotations

import numpy as np

from edgemocap.frames import PART_INDEX, Markers

REQUIRED = ("head", "torso", "l_upper_arm", "r_upper_arm", "l_lower_arm", "r_lower_arm",
            "l_upper_leg", "r_upper_leg", "l_lower_leg", "r_lower_leg")


def tpose_problem(markers: Markers) -> str | None:
    """None when the markers look like a T-pose, else what is wrong, in words for the user."""
    p, ok = markers.positions, markers.present
    missing = [name for name in REQUIRED if not ok[PART_INDEX[name]]]
    if missing:
        return f"cannot see {', '.join(missing)}: stand fully in view, facing the camera"

    def at(name):
        return p[PART_INDEX[name]]

    torso = at("torso")
    for side in ("l", "r"):
        upper, lower = at(f"{side}_upper_arm"), at(f"{side}_lower_arm")
        shoulder_y = torso[1] + 0.5 * (at("head")[1] - torso[1])
        if abs(lower[1] - upper[1]) > 0.15 or abs(upper[1] - shoulder_y) > 0.22:
            return "arms are not horizontal: hold both arms straight out to the sides"
    span = np.linalg.norm((at("l_lower_arm") - at("r_lower_arm"))[[0, 2]])
    height = at("head")[1]
    if span < 0.55 * height:
        return "arms are not spread: hold both arms straight out to the sides"
    for side in ("l", "r"):
        upper, lower = at(f"{side}_upper_leg"), at(f"{side}_lower_leg")
        if not lower[1] < upper[1] - 0.2 or np.linalg.norm((lower - upper)[[0, 2]]) > 0.25:
            return "legs are not straight: stand upright with the feet under the hips"
    return None


def is_still(history: list[np.ndarray], tolerance_m: float = 0.05) -> bool:
    """True when every marker of the frames stays within tolerance of its median."""
    stack = np.stack(history)
    spread = np.nanmax(np.linalg.norm(stack - np.nanmedian(stack, axis=0), axis=2))
    return bool(spread < tolerance_m)
