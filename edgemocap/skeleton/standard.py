"""The standard skeleton: the symmetric mean of the CMU subjects' skeletons.

Joint angles do not depend on body size, so every database pose is expressed on this one
skeleton ("heterogeneous" database in the paper's sense). A performer's skeleton is this one
with its bone lengths replaced (calibration). The bundled copy is `data/standard_skeleton.json`,
made by `build_standard_skeleton` from ../shared/mocap/skeletons (tools/build_pose_database.py).
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from edgemocap.errors import BadFileError
from edgemocap.skeleton.skeleton import Skeleton

FORMAT = "edgemocap-skeleton"
VERSION = 1


def mirror_name(bone: str) -> str:
    if bone[:1] == "l" and bone not in ("lowerback", "lowerneck"):
        return "r" + bone[1:]
    if bone[:1] == "r" and bone != "root":
        return "l" + bone[1:]
    return bone


def build_standard_skeleton(skeletons: list[Skeleton]) -> Skeleton:
    """Mean bone lengths and directions over subjects, made left/right symmetric.

    The bone set, axes, dofs and limits are those of the first skeleton (CMU's are all alike).
    Directions of a left bone are mirrored (x -> -x) onto its right twin before averaging.
    """
    ref = skeletons[0]
    lengths = np.zeros(ref.n_bones)
    directions = np.zeros((ref.n_bones, 3))
    for skel in skeletons:
        for b, bone in enumerate(ref.names):
            # Average each bone with its mirrored twin (a centre bone is its own twin).
            for name, sign in ((bone, 1.0), (mirror_name(bone), -1.0)):
                i = skel.index(name)
                d = skel.directions[i].copy()
                if name != bone or mirror_name(bone) == bone:
                    d[0] *= sign if name != bone else 1.0
                lengths[b] += skel.lengths[i]
                directions[b] += d
    count = 2 * len(skeletons)
    lengths /= count
    directions /= count
    for b, bone in enumerate(ref.names):
        if mirror_name(bone) == bone:  # centre bones: no sideways lean
            directions[b, 0] = 0.0
    norms = np.linalg.norm(directions, axis=1)
    norms[norms == 0] = 1.0
    directions /= norms[:, None]
    directions[0] = 0.0
    return Skeleton(ref.names, ref.parents.copy(), directions, lengths, ref.axis_rotations.copy(),
                    ref.dofs, ref.limits_deg, name="edgemocap-standard")


def skeleton_to_json(skeleton: Skeleton) -> dict:
    return {
        "format": FORMAT,
        "version": VERSION,
        "name": skeleton.name,
        "bones": [
            {
                "name": n,
                "parent": None if p < 0 else skeleton.names[p],
                "direction": [float(v) for v in skeleton.directions[i]],
                "length_m": float(skeleton.lengths[i]),
                "axis_matrix": [[float(v) for v in row] for row in skeleton.axis_rotations[i]],
                "dof": list(skeleton.dofs[i]),
                "limits_deg": [[float(a), float(b)] for a, b in skeleton.limits_deg[i]],
            }
            for i, (n, p) in enumerate(zip(skeleton.names, skeleton.parents))
        ],
    }


def skeleton_from_json(data: dict, source: str = "skeleton") -> Skeleton:
    if data.get("format") != FORMAT or data.get("version") != VERSION:
        raise BadFileError(f"{source}: not an {FORMAT} v{VERSION} file")
    try:
        bones = data["bones"]
        names = tuple(b["name"] for b in bones)
        parents = np.array([-1 if b["parent"] is None else names.index(b["parent"])
                            for b in bones], dtype=np.int32)
        return Skeleton(
            names=names,
            parents=parents,
            directions=np.array([b["direction"] for b in bones], dtype=np.float64),
            lengths=np.array([b["length_m"] for b in bones], dtype=np.float64),
            axis_rotations=np.array([b["axis_matrix"] for b in bones], dtype=np.float64),
            dofs=tuple(tuple(b["dof"]) for b in bones),
            limits_deg=tuple(tuple((float(a), float(z)) for a, z in b["limits_deg"])
                             for b in bones),
            name=data.get("name", "skeleton"),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise BadFileError(f"{source}: malformed skeleton ({exc})") from None


@lru_cache(maxsize=1)
def standard_skeleton() -> Skeleton:
    """The bundled standard skeleton (cached; Skeleton is immutable)."""
    path = resources.files("edgemocap") / "data" / "standard_skeleton.json"
    return skeleton_from_json(json.loads(path.read_text()), str(path))


def write_skeleton(skeleton: Skeleton, path: Path) -> None:
    Path(path).write_text(json.dumps(skeleton_to_json(skeleton), indent=1) + "\n")
