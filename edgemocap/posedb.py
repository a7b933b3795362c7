"""The pose database: real CMU motion on the standard skeleton, for the KNN pose prior.

Each pose is stored canonical: root x/z translation 0 and the root heading (yaw about world Y)
removed, root height and tilt kept; the KNN aligns it to the observed markers by a rotation
about Y plus a translation. Built by `build_pose_database` (tools/build_pose_database.py,
`edgemocap build-db`); the bundled copy is `data/posedb.npz`.

Tried and not kept: the database doubled with its mirror images (left and right exchanged,
each rotation's y and z angles negated; exact on the standard skeleton, whose two sides'
axis frames are mirror images). Tuning motions, three seeds, treadmill 2.68 / 10.9 -> 2.78 /
11.3 deg / mm, turning 3.29 / 15.6 -> 3.30 / 15.1: the head's yaw 8.6 -> 9.6 deg worse (the
subjects' heads are turned a few degrees from their trunks in a way a mirror reverses), the
left foot's pitch 4.35 -> 4.02 better; and the KNN's cost doubles with the poses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from edgemocap.npzio import load_npz, save_npz
from edgemocap.skeleton.pose import N_DOF, pose_from_amc
from edgemocap.skeleton.skeleton import Skeleton, axis_rotation

FORMAT = "edgemocap-posedb"
VERSION = 1
DEFAULT_FPS = 30.0
CMU_FPS = 120.0
# Two poses closer than this (root-relative marker vector, L2 over 15 markers, metres) are
# near-duplicates; the later one is dropped.
DUPLICATE_RADIUS_M = 0.04


@dataclass(frozen=True)
class PoseDatabase:
    """poses (N, 36) float32 canonical; motion_id (N,) int32 into `motions`; frame (N,) int32
    frame number in the source motion (120 fps); heading (N,) float32 the removed yaw."""

    poses: np.ndarray
    motion_id: np.ndarray
    frame: np.ndarray
    heading: np.ndarray
    motions: tuple[str, ...]
    categories: tuple[str, ...]
    fps: float

    def __len__(self) -> int:
        return int(self.poses.shape[0])


def heading_of(root_rotation: np.ndarray) -> np.ndarray:
    """Yaw (N,) about world Y of root rotations (N, 3, 3): where the body's forward (+z) points."""
    forward = root_rotation[..., :, 2]
    return np.arctan2(forward[..., 0], forward[..., 2])


def canonicalise(poses: np.ndarray):
    """(canonical poses, heading (N,), root_xz (N, 2)): heading and x/z translation removed."""
    from scipy.spatial.transform import Rotation

    poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    rot = Rotation.from_euler("xyz", poses[:, 3:6]).as_matrix()
    heading = heading_of(rot)
    unyaw = np.stack([axis_rotation(1, -h) for h in heading])
    out = poses.copy()
    out[:, 3:6] = Rotation.from_matrix(unyaw @ rot).as_euler("xyz")
    root_xz = poses[:, [0, 2]].copy()
    out[:, 0] = 0.0
    out[:, 2] = 0.0
    return out, heading, root_xz


def apply_heading(poses: np.ndarray, heading: np.ndarray, root_xz: np.ndarray) -> np.ndarray:
    """Inverse of `canonicalise`: rotate canonical poses by heading about Y, place at root_xz."""
    from scipy.spatial.transform import Rotation

    poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    heading = np.broadcast_to(np.asarray(heading, dtype=np.float64), poses.shape[:1])
    rot = Rotation.from_euler("xyz", poses[:, 3:6]).as_matrix()
    yaw = np.stack([axis_rotation(1, h) for h in heading])
    out = poses.copy()
    out[:, 3:6] = Rotation.from_matrix(yaw @ rot).as_euler("xyz")
    out[:, [0, 2]] = root_xz
    return out


def save_pose_database(path, db: PoseDatabase) -> None:
    save_npz(path, FORMAT, VERSION, {
        "poses": db.poses.astype(np.float32),
        "motion_id": db.motion_id.astype(np.int32),
        "frame": db.frame.astype(np.int32),
        "heading": db.heading.astype(np.float32),
        "motions": np.array(db.motions, dtype="U64"),
        "categories": np.array(db.categories, dtype="U16"),
        "fps": np.array(db.fps),
    })


def default_database_path() -> Path:
    return Path(str(resources.files("edgemocap") / "data" / "posedb.npz"))


def load_pose_database(path=None) -> PoseDatabase:
    """Load a pose database (default: the bundled one). Raises BadFileError when unusable."""
    path = default_database_path() if path is None else Path(path)
    data = load_npz(path, FORMAT, (VERSION,),
                    ("poses", "motion_id", "frame", "heading", "motions", "categories", "fps"))
    poses = data["poses"]
    if poses.ndim != 2 or poses.shape[1] != N_DOF:
        from edgemocap.errors import BadFileError

        raise BadFileError(f"{path}: poses must be (N, {N_DOF}), got {poses.shape}")
    return PoseDatabase(
        poses=np.ascontiguousarray(poses, dtype=np.float32),
        motion_id=data["motion_id"],
        frame=data["frame"],
        heading=data["heading"],
        motions=tuple(str(m) for m in data["motions"]),
        categories=tuple(str(c) for c in data["categories"]),
        fps=float(data["fps"]),
    )


def read_manifest(mocap_dir: Path) -> list[dict]:
    """Rows of MANIFEST.tsv for AMC files: relpath, set, category, description."""
    rows = []
    lines = (Path(mocap_dir) / "MANIFEST.tsv").read_text().splitlines()
    header = lines[0].split("\t")
    for line in lines[1:]:
        row = dict(zip(header, line.split("\t")))
        if row.get("relpath", "").endswith(".amc"):
            rows.append(row)
    return rows


def motion_poses_on_standard(amc_path: Path, asf_path: Path | None, standard: Skeleton,
                             fps: float = DEFAULT_FPS) -> tuple[np.ndarray, np.ndarray]:
    """A motion's 36-DoF poses retargeted onto the standard skeleton, resampled to `fps`.

    Joint angles carry over unchanged (all CMU skeletons share the bone set and axis frames);
    the root translation is scaled by the ratio of leg lengths so the feet stay on the floor.
    Returns (poses (F', 36), source frame numbers (F',)).
    """
    from edgemocap.skeleton.asf import read_amc, read_asf

    if asf_path is not None:
        asf = read_asf(asf_path)
        subject = Skeleton.from_asf(asf)
        amc = read_amc(amc_path, asf)
    else:
        subject = standard
        amc = read_amc(amc_path, None, {n: len(d) for n, d in zip(standard.names,
                                                                   standard.dofs)})
    poses = pose_from_amc(amc, subject)
    leg = ("lfemur", "ltibia", "rfemur", "rtibia")
    ratio = (sum(standard.lengths[standard.index(b)] for b in leg)
             / sum(subject.lengths[subject.index(b)] for b in leg))
    poses[:, :3] *= ratio
    step = max(1, int(round(CMU_FPS / fps)))
    return poses[::step], amc.frame_numbers[::step]


def remove_near_duplicates(features: np.ndarray, radius: float) -> np.ndarray:
    """Indices kept by a greedy, order-preserving pass: a pose is dropped when an earlier kept
    pose lies within `radius` (L2) of it."""
    from scipy.spatial import cKDTree

    tree = cKDTree(features)
    removed = np.zeros(features.shape[0], dtype=bool)
    keep = []
    for i in range(features.shape[0]):
        if removed[i]:
            continue
        keep.append(i)
        removed[tree.query_ball_point(features[i], radius)] = True
    return np.asarray(keep, dtype=np.int64)


def build_pose_database(mocap_dir, standard: Skeleton, fps: float = DEFAULT_FPS,
                        duplicate_radius: float = DUPLICATE_RADIUS_M, progress=None):
    """Build the database from every AMC of a CMU folder laid out like ../shared/mocap.

    Returns (PoseDatabase, report dict with counts per motion and timings).
    """
    from edgemocap.markerset import anchor_points
    from edgemocap.skeleton.kinematics import PointKinematics

    t0 = time.perf_counter()
    mocap_dir = Path(mocap_dir)
    rows = sorted(read_manifest(mocap_dir), key=lambda r: r["relpath"])
    all_poses, motion_ids, frames, names, categories, skipped = [], [], [], [], [], []
    for row in rows:
        amc_path = mocap_dir / row["relpath"]
        folder = amc_path.parent
        asf_candidates = sorted(folder.glob("*.asf"))
        asf_path = asf_candidates[0] if asf_candidates else None
        try:
            poses, frame_numbers = motion_poses_on_standard(amc_path, asf_path, standard, fps)
        except Exception as exc:  # a broken source file must not stop the build
            skipped.append((row["relpath"], str(exc)))
            continue
        if not np.all(np.isfinite(poses)):
            skipped.append((row["relpath"], "non-finite values"))
            continue
        motion_ids.append(np.full(len(poses), len(names), dtype=np.int32))
        names.append(row["relpath"])
        categories.append(row.get("category", "other"))
        all_poses.append(poses)
        frames.append(frame_numbers.astype(np.int32))
        if progress:
            progress(len(names), len(rows), row["relpath"])
    poses = np.concatenate(all_poses)
    motion_id = np.concatenate(motion_ids)
    frame = np.concatenate(frames)
    canonical, heading, _ = canonicalise(poses)
    # near-duplicates by the single-bone anchors (as before the lower legs' blended anchors:
    # the same database, byte for byte)
    kin = PointKinematics(standard, anchor_points(standard, blended=False))
    markers = kin.positions(canonical)
    markers -= markers.mean(axis=1, keepdims=True)  # root-relative shape, height-invariant
    keep = remove_near_duplicates(markers.reshape(len(markers), -1), duplicate_radius)
    db = PoseDatabase(
        poses=canonical[keep].astype(np.float32),
        motion_id=motion_id[keep],
        frame=frame[keep],
        heading=heading[keep].astype(np.float32),
        motions=tuple(names),
        categories=tuple(categories),
        fps=fps,
    )
    counts = np.bincount(db.motion_id, minlength=len(names))
    report = {
        "motions": len(names),
        "poses_before_dedup": int(len(poses)),
        "poses": len(db),
        "skipped": skipped,
        "per_motion": {n: int(c) for n, c in zip(names, counts)},
        "seconds": time.perf_counter() - t0,
    }
    return db, report
