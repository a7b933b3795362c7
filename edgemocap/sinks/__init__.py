"""Pose outputs: JSON Lines, BVH file, VMC (OSC/UDP) and an Axis-Neuron-style BVH TCP stream.

Each sink is a small context manager with `open()`, `write(result: PoseResult)`, `close()`.
A sink may raise from `write` (e.g. a receiver that is not listening); the daemon counts and
logs that and goes on. Sinks that serve several clients (the BVH stream) drop a failing
client themselves and count it in `faults`.
"""

from edgemocap.sinks.base import PoseSink

__all__ = ["PoseSink"]
