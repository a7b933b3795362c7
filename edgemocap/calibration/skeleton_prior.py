"""The skeleton prior: PCA over the symmetric bone-length vectors of CMU subjects.

s = s_mean + H tau (method.md), over SYMMETRIC_BONES (a left/right pair shares one length).
An overall-scale direction (s_mean itself) is always in H, so a performer much taller or
shorter than the CMU subjects costs nothing for being large, only for odd proportions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from edgemocap.errors import BadFileError
from edgemocap.skeleton.skeleton import Skeleton

# One length per entry; "l"/"r" pairs are tied. Centre bones stand alone.
SYMMETRIC_BONES = (
    "hipjoint", "femur", "tibia", "foot", "toes", "lowerback", "upperback", "thorax",
    "lowerneck", "upperneck", "head", "clavicle", "humerus", "radius", "wrist", "hand",
    "fingers", "thumb",
)
CENTRE = {"lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head"}
FORMAT = "edgemocap-skeleton-prior"
VERSION = 1


def bones_of(entry: str) -> tuple[str, ...]:
    return (entry,) if entry in CENTRE else ("l" + entry, "r" + entry)


def symmetric_lengths(skeleton: Skeleton) -> np.ndarray:
    """(18,) lengths in metres, each left/right pair averaged."""
    return np.array([np.mean([skeleton.lengths[skeleton.index(b)] for b in bones_of(e)])
                     for e in SYMMETRIC_BONES])


def expand_lengths(values: np.ndarray) -> dict[str, float]:
    """{CMU bone: metres} from the symmetric vector."""
    out = {}
    for entry, value in zip(SYMMETRIC_BONES, values):
        for bone in bones_of(entry):
            out[bone] = float(value)
    return out


def expansion_matrix(skeleton: Skeleton) -> np.ndarray:
    """(B, 18) T with skeleton lengths = T @ symmetric lengths (0 rows for the root)."""
    t = np.zeros((skeleton.n_bones, len(SYMMETRIC_BONES)))
    for j, entry in enumerate(SYMMETRIC_BONES):
        for bone in bones_of(entry):
            t[skeleton.index(bone), j] = 1.0
    return t


@dataclass(frozen=True)
class SkeletonPrior:
    """mean (18,) metres; basis (18, h) orthonormal columns (overall scale first)."""

    mean: np.ndarray
    basis: np.ndarray
    explained: np.ndarray  # variance fraction of the PCA components kept

    def residual_projector(self) -> np.ndarray:
        """(H H^T - I): maps s - s_mean to its part outside the prior's subspace."""
        return self.basis @ self.basis.T - np.eye(self.mean.shape[0])

    def to_json(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "bones": list(SYMMETRIC_BONES),
                "mean": self.mean.tolist(), "basis": self.basis.tolist(),
                "explained": self.explained.tolist()}

    @staticmethod
    def from_json(data: dict, source="prior") -> SkeletonPrior:
        if data.get("format") != FORMAT or data.get("version") != VERSION:
            raise BadFileError(f"{source}: not an {FORMAT} v{VERSION} file")
        if tuple(data["bones"]) != SYMMETRIC_BONES:
            raise BadFileError(f"{source}: bone list differs from this edgemocap's")
        return SkeletonPrior(np.array(data["mean"]), np.array(data["basis"]),
                             np.array(data["explained"]))


def fit_skeleton_prior(skeletons: list[Skeleton], n_components: int = 4) -> SkeletonPrior:
    """PCA of the subjects' symmetric lengths; the scale direction plus n_components - 1 more."""
    data = np.stack([symmetric_lengths(s) for s in skeletons])
    mean = data.mean(axis=0)
    scale_dir = mean / np.linalg.norm(mean)
    centred = data - mean
    # remove the scale direction, then PCA on what is left (proportions)
    centred_prop = centred - np.outer(centred @ scale_dir, scale_dir)
    _, sv, vt = np.linalg.svd(centred_prop, full_matrices=False)
    k = max(0, min(n_components - 1, vt.shape[0]))
    basis = np.column_stack([scale_dir, *vt[:k]])
    basis, _ = np.linalg.qr(basis)
    if basis[:, 0] @ scale_dir < 0:
        basis[:, 0] *= -1
    total = (centred ** 2).sum()
    explained = np.array([((centred @ basis[:, j]) ** 2).sum() / total for j in range(basis.shape[1])])
    return SkeletonPrior(mean, basis, explained)


@lru_cache(maxsize=1)
def bundled_skeleton_prior() -> SkeletonPrior:
    path = resources.files("edgemocap") / "data" / "skeleton_prior.json"
    return SkeletonPrior.from_json(json.loads(path.read_text()), str(path))
