"""Benchmark of the pose stage (KNN + local prior + LM) on the pose database, with accuracy.

    /work/venv/bin/python tools/bench_pose_stage.py [--poses 0] [--frames 120] [--threads 1]
        [--motion cmu/16/16_16.amc] [--noise 0.015] [--missing 2] [--per-dof]

Database: `edgemocap.posedb.load_pose_database()` without the motion under test
(leave-one-motion-out, as the paper's Fig. 8); --poses N > its size tiles it with 0.01 rad
perturbations up to N poses (speed only: tiled copies are near-duplicates). The motion is one
of `edgemocap.heldout.HELD_OUT_MOTIONS` by default, retargeted to the standard skeleton at the
database's 30 fps; the markers are its true anchors + Gaussian noise (metres per axis), with
--missing random markers dropped per frame. Prints the machine load, the median milliseconds
per stage after warm-up (frame 0, the initialisation, excluded), the mean LM iterations and
the mean body-angle error (wrapped to +-180 deg), per DoF with --per-dof; the accuracy is
computed after the timed loop.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

MOCAP = Path(__file__).resolve().parents[2] / "shared" / "mocap"
DEFAULT_MOTION = "cmu/16/16_16.amc"  # walk, in edgemocap.heldout.HELD_OUT_MOTIONS


def _tile(poses, max_poses):
    """Repeat the database with 0.01 rad perturbations up to max_poses (speed measurements)."""
    rng = np.random.default_rng(0)
    while poses.shape[0] < max_poses:
        extra = poses[: max_poses - poses.shape[0]].copy()
        extra[:, 6:] += rng.normal(scale=0.01, size=extra[:, 6:].shape)
        poses = np.concatenate([poses, extra])
    return poses


def build_database(max_poses: int = 0, exclude: str | None = None) -> np.ndarray:
    """The packaged database's poses (N, 36) without motion `exclude`, tiled up to max_poses."""
    from edgemocap.posedb import load_pose_database

    db = load_pose_database()
    keep = np.ones(len(db), dtype=bool)
    if exclude is not None and exclude in db.motions:
        keep = db.motion_id != db.motions.index(exclude)
    poses = np.asarray(db.poses, dtype=np.float64)[keep]
    return _tile(poses, max_poses) if max_poses > poses.shape[0] else poses


def motion_truth(motion: str, standard) -> np.ndarray:
    """(F, 36) poses of a CMU motion on the standard skeleton at the database's 30 fps."""
    from edgemocap.posedb import DEFAULT_FPS, motion_poses_on_standard

    amc = MOCAP / motion
    asf = sorted(amc.parent.glob("*.asf"))
    return motion_poses_on_standard(amc, asf[0] if asf else None, standard, DEFAULT_FPS)[0]


def wrapped_deg(diff) -> np.ndarray:
    d = np.degrees(diff)
    return np.abs((d + 180.0) % 360.0 - 180.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=0, help="tile the database up to this many")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--threads", type=int, default=0, help="numba threads (0 = default)")
    ap.add_argument("--motion", default=DEFAULT_MOTION)
    ap.add_argument("--noise", type=float, default=0.015, help="marker noise, metres per axis")
    ap.add_argument("--missing", type=int, default=2, help="markers dropped per frame")
    ap.add_argument("--per-dof", action="store_true")
    args = ap.parse_args()
    import numba

    if args.threads:
        numba.set_num_threads(args.threads)
    from edgemocap.frames import Markers
    from edgemocap.markerset import anchor_points
    from edgemocap.pose_estimator import PoseEstimator
    from edgemocap.skeleton.kinematics import PointKinematics
    from edgemocap.skeleton.pose import POSE_DOFS
    from edgemocap.skeleton.standard import standard_skeleton

    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    t = time.perf_counter()
    db = build_database(args.poses, exclude=args.motion)
    print(f"database: {db.shape[0]} poses without {args.motion} ({time.perf_counter() - t:.1f} s)")
    sk = standard_skeleton()
    t = time.perf_counter()
    est = PoseEstimator(sk, db)
    t_build = time.perf_counter() - t
    t = time.perf_counter()
    est.warmup()
    print(f"estimator built in {t_build:.1f} s, warmed up in {time.perf_counter() - t:.2f} s, "
          f"numba threads {numba.get_num_threads()}")
    truth = motion_truth(args.motion, sk)[: args.frames]
    kin = PointKinematics(sk, anchor_points(sk))
    anchors = kin.positions(truth)
    rng = np.random.default_rng(1)
    times, iters, ang, mark, states, solved = [], [], [], [], [], []
    for f in range(truth.shape[0]):
        pos = anchors[f] + rng.normal(scale=args.noise, size=(15, 3))
        present = np.ones(15, dtype=bool)
        if args.missing:
            present[rng.choice(15, args.missing, replace=False)] = False
        pos[~present] = np.nan
        r = est.estimate(Markers(pos, present, present.astype(float)))
        states.append(r.state)
        if f > 0:
            times.append([r.timings_ms["knn"], r.timings_ms["prior"], r.timings_ms["solve"]])
            iters.append(r.n_iterations)
        if r.ok:
            solved.append((f, r.pose))
    # accuracy after the loop: kin.positions is a parallel kernel, and the OpenMP threads it
    # wakes keep spinning for a while, which would slow the next frame's (serial) stages
    for f, pose in solved:
        ang.append(wrapped_deg(pose[6:] - truth[f, 6:]))
        mark.append(np.linalg.norm(kin.positions(pose) - anchors[f], axis=1).mean())
    times = np.array(times)
    med = np.median(times, axis=0)
    total = times.sum(axis=1)
    print(f"median ms: knn {med[0]:.2f}  prior {med[1]:.2f}  solve {med[2]:.2f}  "
          f"total {np.median(total):.2f}  (p90 total {np.percentile(total, 90):.2f})")
    counts = dict(zip(*np.unique(states, return_counts=True)))
    print(f"mean LM iterations {np.mean(iters):.2f}; states "
          f"{ {str(k): int(v) for k, v in counts.items()} }")
    ang = np.array(ang)
    print(f"{args.motion}, noise {args.noise} m, {args.missing} missing: mean body-angle error "
          f"{ang.mean():.2f} deg, mean anchor error {np.mean(mark) * 100:.2f} cm")
    if args.per_dof:
        for i, err in enumerate(ang.mean(axis=0)):
            bone, dof = POSE_DOFS[6 + i]
            print(f"  {bone:10s} {dof}  {err:6.2f} deg")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
