"""Is the performer holding a T-pose? Decided on world-frame markers (Y up) of one frame."""

from __future__ import annotations

import numpy as np

from edgemocap.frames import PART_INDEX, Markers

REQUIRED = ("head", "torso", "l_upper_leg", "r_upper_leg", "l_lower_leg", "r_lower_leg")


def tpose_problem(markers: Markers) -> str | None:
    """None when the markers look like a T-pose, else what is wrong, in words for the user.

    Each arm needs its upper or its lower marker (a thin forearm far away may be missed).
    """
    p, ok = markers.positions, markers.present
    missing = [name for name in REQUIRED if not ok[PART_INDEX[name]]]
    for side, word in (("l", "left"), ("r", "right")):
        if not (ok[PART_INDEX[f"{side}_upper_arm"]] or ok[PART_INDEX[f"{side}_lower_arm"]]):
            missing.append(f"the {word} arm")
    if missing:
        return f"cannot see {', '.join(missing)}: stand fully in view, facing the camera"

    def at(name):
        return p[PART_INDEX[name]]

    torso = at("torso")
    height = at("head")[1]
    shoulder_y = torso[1] + 0.5 * (at("head")[1] - torso[1])
    ends = {}
    for side in ("l", "r"):
        arm = [at(f"{side}_{seg}") for seg in ("upper_arm", "lower_arm")
               if ok[PART_INDEX[f"{side}_{seg}"]]]
        if any(abs(a[1] - shoulder_y) > 0.22 for a in arm) or (
                len(arm) == 2 and abs(arm[1][1] - arm[0][1]) > 0.15):
            return "arms are not horizontal: hold both arms straight out to the sides"
        ends[side] = (arm[-1], len(arm) == 2 or ok[PART_INDEX[f"{side}_lower_arm"]])
    span = np.linalg.norm((ends["l"][0] - ends["r"][0])[[0, 2]])
    both_lower = ends["l"][1] and ends["r"][1]
    if span < (0.55 if both_lower else 0.35) * height:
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
