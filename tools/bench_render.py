"""Benchmark the synthetic-depth renderer: frames per second at 640x480 (warm kernels).

    /work/venv/bin/python tools/bench_render.py [--frames N] [--amc F --asf F] [--threads T]

Times, per frame, over a walk (CMU 02_01 when available, else a swinging-limb pose on the
standard skeleton) with the performer about 2.8 m away: `render` (z-buffer fill of the room +
body primitives, the renderer's own cost), `pose+render` (forward kinematics and primitive
posing too) and `sensor` (the Kinect-like sensor model on the rendered frame). Prints the
median and the best frame time and the fps of the median; on a shared machine the best is the
figure least disturbed by other processes.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

CMU = Path(__file__).resolve().parents[2] / "shared" / "mocap" / "cmu" / "02"


def _poses(args, n):
    from edgemocap.body.scene import prepare_motion
    from edgemocap.skeleton.pose import dof_index
    from edgemocap.skeleton.standard import standard_skeleton

    amc, asf = Path(args.amc), Path(args.asf)
    if amc.is_file() and asf.is_file():
        scene = prepare_motion(amc, asf, distance=2.8, max_frames=n)
        poses = scene.poses.copy()
        poses[:, [0, 2]] = 0.0  # walk on the spot: the performer stays 2.8 m away
        return scene.skeleton, poses, scene.camera
    from edgemocap.body.render import Camera

    skeleton = standard_skeleton()
    poses = np.zeros((n, 36))
    poses[:, 1] = 0.95
    phase = np.linspace(0, 4 * math.pi, n)
    for bone, sign in (("lfemur", 1), ("rfemur", -1), ("lhumerus", -1), ("rhumerus", 1)):
        poses[:, dof_index(bone, "rx")] = sign * 0.5 * np.sin(phase)
    return skeleton, poses, Camera.looking_at(2.8, 1.0)


def _time(fn, items):
    times = []
    for item in items:
        start = time.perf_counter()
        fn(item)
        times.append(time.perf_counter() - start)
    return np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--amc", default=str(CMU / "02_01.amc"))
    parser.add_argument("--asf", default=str(CMU / "02.asf"))
    parser.add_argument("--threads", type=int, default=0, help="numba threads (0 = default)")
    args = parser.parse_args()

    import numba

    from edgemocap.body import model, render, sensor
    from edgemocap.body.model import BodyModel
    from edgemocap.body.render import Renderer
    from edgemocap.body.sensor import SensorModel
    from edgemocap.skeleton import kinematics

    if args.threads:
        numba.set_num_threads(args.threads)
    render.warmup()
    sensor.warmup()
    kinematics.warmup()
    model.warmup()
    skeleton, poses, camera = _poses(args, args.frames)
    body = BodyModel(skeleton)
    renderer = Renderer(camera)
    prims = [body.primitives(q) for q in poses]
    renderer.render(prims[0])
    sensor_model = SensorModel.kinect()
    rng = np.random.default_rng(0)
    depth, labels = renderer.render(prims[len(prims) // 2])
    person = int((labels > 0).sum())
    results = {
        "render": _time(renderer.render, prims),
        "pose+render": _time(lambda q: renderer.render(body.primitives(q)), poses),
        "sensor": _time(lambda _: sensor_model.apply(depth, rng), range(len(poses))),
    }
    intr = camera.intrinsics
    print(f"{intr.width}x{intr.height}, {len(prims[0])} primitives, {len(poses)} frames, "
          f"person ~{person} px, numba threads {numba.get_num_threads()}")
    for name, t in results.items():
        med, best = np.median(t), t.min()
        print(f"{name:12s} median {1e3 * med:6.2f} ms ({1 / med:6.0f} fps)   "
              f"best {1e3 * best:6.2f} ms ({1 / best:6.0f} fps)")


if __name__ == "__main__":
    main()
