"""Small pose databases built at test time from CMU motions (skipped when ../shared is absent).

Canonical poses follow the pose database convention: root x/z translation 0 and the root
heading (yaw about +Y, `edgemocap.prior.heading`) removed, root height and tilt kept.
"""

from __future__ import annotations

from functools import cache

import numpy as np
from shared_data import CMU, require_shared

from edgemocap.markerset import anchor_points
from edgemocap.prior import heading, transform_root
from edgemocap.skeleton.asf import read_amc, read_asf
from edgemocap.skeleton.kinematics import PointKinematics
from edgemocap.skeleton.pose import pose_from_amc
from edgemocap.skeleton.skeleton import Skeleton

SUBJECT = "16"
DB_MOTIONS = ("16_16", "16_17", "16_18", "16_11", "16_08", "16_43", "16_57", "16_32")
HELD_OUT = "16_20"  # walk, 90-degree right turn


def require_cmu():
    require_shared(CMU / SUBJECT / f"{SUBJECT}.asf")


@cache
def subject():
    require_cmu()  # every reader below starts here, so a missing ../shared skips, never fails
    asf = read_asf(CMU / SUBJECT / f"{SUBJECT}.asf")
    return asf, Skeleton.from_asf(asf)


@cache
def motion(name: str, step: int = 4) -> np.ndarray:
    """World poses (F, 36) of one motion, every `step`-th frame of 120 fps."""
    asf, sk = subject()
    amc = read_amc(require_shared(CMU / SUBJECT / f"{name}.amc"), asf)
    return pose_from_amc(amc, sk)[::step].copy()


def canonicalise(poses: np.ndarray) -> np.ndarray:
    h = heading(poses)
    out = np.empty_like(poses)
    for n, q in enumerate(poses):
        out[n] = transform_root(q, -h[n], np.zeros(3))
        out[n, 0] = 0.0
        out[n, 2] = 0.0
    return out


@cache
def database(step: int = 4):
    """(canonical poses (N, 36), their markers (N, 15, 3) float32) from DB_MOTIONS."""
    _, sk = subject()
    poses = canonicalise(np.concatenate([motion(m, step) for m in DB_MOTIONS]))
    kin = PointKinematics(sk, anchor_points(sk))
    return poses.astype(np.float32), kin.positions(poses).astype(np.float32)
