"""Slow, obviously-correct NumPy reference of the KNN distance of `edgemocap.knn`."""

from __future__ import annotations

import numpy as np


def align_yaw_translation(observed, present, markers):
    """Least-squares yaw about +Y and translation mapping markers (15, 3) onto observed."""
    a = observed[present]
    b = markers[present]
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    a0, b0 = a - ca, b - cb
    s = np.sum(a0[:, 0] * b0[:, 2] - a0[:, 2] * b0[:, 0])
    c = np.sum(a0[:, 0] * b0[:, 0] + a0[:, 2] * b0[:, 2])
    theta = np.arctan2(s, c)
    ct, st = np.cos(theta), np.sin(theta)
    rot = np.array([[ct, 0.0, st], [0.0, 1.0, 0.0], [-st, 0.0, ct]])
    return theta, rot, ca - rot @ cb


def knn_distances(db_markers, db_angles, observed, present, prev1=None, prev2=None,
                  alpha=0.75, beta=0.25, sigma=0.05, heading=None):
    """(N,) distances d of every database pose (full loop, float64). heading: the predicted
    heading; the aligning yaw's squared chord distance to it, 2 (1 - cos), joins the
    smoothness term."""
    db_markers = np.asarray(db_markers, dtype=np.float64)
    db_angles = np.asarray(db_angles, dtype=np.float64)
    out = np.empty(db_markers.shape[0])
    for n in range(db_markers.shape[0]):
        theta, rot, t = align_yaw_translation(observed, present, db_markers[n])
        e = observed[present] - (db_markers[n][present] @ rot.T + t)
        d = alpha * np.sum(np.log1p(np.sum(e * e, axis=1) / (2 * sigma * sigma)))
        if prev1 is not None and prev2 is not None:
            d += beta * np.sum((db_angles[n] - 2 * prev1 + prev2) ** 2)
        if heading is not None:
            d += beta * np.sum((np.array([np.cos(theta), np.sin(theta)])
                                - [np.cos(heading), np.sin(heading)]) ** 2)
        out[n] = d
    return out


def knn_reference(db_markers, db_angles, observed, present, prev1=None, prev2=None, k=10,
                  heading=None):
    """Indices (k,) by a full sort (stable, ties by index), their distances, yaw, translation."""
    d = knn_distances(db_markers, db_angles, observed, present, prev1, prev2, heading=heading)
    idx = np.argsort(d, kind="stable")[:k]
    yaw, trans = [], []
    for n in idx:
        theta, _, t = align_yaw_translation(observed, present, np.asarray(db_markers[n], float))
        yaw.append(theta)
        trans.append(t)
    return idx, d[idx], np.array(yaw), np.array(trans)
