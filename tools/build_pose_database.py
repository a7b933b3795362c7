#!/usr/bin/env python3
"""Rebuild edgemocap/data/posedb.npz (and the standard skeleton) from ../shared/mocap.

Same inputs give the same bytes. Usage: python tools/build_pose_database.py [--mocap DIR] [-o F]
(also `edgemocap build-db`).
"""

import sys

from edgemocap.cli import main

if __name__ == "__main__":
    sys.exit(main(["build-db", *sys.argv[1:]]))
