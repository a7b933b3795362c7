"""Slow, obvious reference for the depth-aware connected components of segmentation."""

from collections import deque

import numpy as np


def components(zgrid: np.ndarray, dz0: float, dz1: float, eight: bool) -> np.ndarray:
    """Breadth-first flood fill; cells z > 0 join a neighbour when |dz| < dz0 + dz1 * z of
    either cell as the raster-later cell sees it (the kernel tests the later cell's depth)."""
    h, w = zgrid.shape
    comp = np.full((h, w), -1, np.int64)
    steps = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    if eight:
        steps += [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    n = 0
    for i in range(h):
        for j in range(w):
            if zgrid[i, j] <= 0 or comp[i, j] >= 0:
                continue
            comp[i, j] = n
            queue = deque([(i, j)])
            while queue:
                a, b = queue.popleft()
                for da, db in steps:
                    c, d = a + da, b + db
                    if not (0 <= c < h and 0 <= d < w) or zgrid[c, d] <= 0 or comp[c, d] >= 0:
                        continue
                    later = max((c, d), (a, b))  # the raster-later cell
                    z_later = zgrid[later]
                    if abs(float(zgrid[a, b]) - float(zgrid[c, d])) < dz0 + dz1 * z_later:
                        comp[c, d] = n
                        queue.append((c, d))
            n += 1
    return comp


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two label images describe the same partition (ids may differ)."""
    if not np.array_equal(a < 0, b < 0):
        return False
    fg = a >= 0
    pairs = set(zip(a[fg].tolist(), b[fg].tolist()))
    return len(pairs) == len(np.unique(a[fg])) == len(np.unique(b[fg]))
