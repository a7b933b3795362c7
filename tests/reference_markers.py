"""Plain NumPy weighted Gaussian mean-shift per part, written from the markers module doc."""

import numpy as np


def markers(points, probs, area, params, previous=None):
    """Returns (positions (15, 3) with NaN rows, present (15,), confidence (15,))."""
    n_parts = probs.shape[1]
    pos = np.full((n_parts, 3), np.nan)
    present = np.zeros(n_parts, bool)
    conf = np.zeros(n_parts)
    push_all = np.asarray(params.push_back_m) if params.push_back else np.zeros(n_parts)
    for k in range(n_parts):
        h = params.bandwidth_m[k]
        push = push_all[k]
        sel = probs[:, k] >= np.float32(params.prob_threshold)
        xs = points[sel]
        ws = probs[sel, k].astype(np.float64) * area[sel]
        if sel.sum() < params.min_points or ws.sum() < params.min_support_m2:
            continue
        seeds = []
        if previous is not None and previous.present[k]:
            p = previous.positions[k]
            seeds.append(p - push * p / np.linalg.norm(p))
        seeds.append((ws[:, None] * xs).sum(0) / ws.sum())
        for _ in range(params.n_seeds):
            d2 = np.min([((xs - s) ** 2).sum(1) for s in seeds], axis=0)
            cand = np.where(d2 >= h * h, ws, -np.inf)
            if not np.isfinite(cand.max()):
                break
            seeds.append(xs[np.argmax(cand)])

        def density(m, xs=xs, ws=ws, h=h):
            d2 = ((xs - m) ** 2).sum(1)
            kw = np.where(d2 < (3 * h) ** 2, ws * np.exp(-d2 * (0.5 / h**2)), 0.0)
            den = kw.sum()
            return den, ((kw[:, None] * xs).sum(0) / den if den > 0 else m)

        best = (-1.0, None, -1.0)  # (density, mode, score)
        modes = []  # converged modes of earlier seeds: a seed reaching one of them stops
        from_previous = previous is not None and previous.present[k]
        for s_index, m in enumerate(seeds):
            m = np.array(m, float)
            merged = converged = False
            for _ in range(params.max_iterations):
                _, new = density(m)
                step = np.linalg.norm(new - m)
                m = new
                if step < params.tolerance_m:
                    converged = True
                    break
                if any(np.sum((m - q) ** 2) < (params.merge_fraction * h) ** 2 for q in modes):
                    merged = True
                    break
            if merged:
                continue
            if converged:
                modes.append(m)
            den, _ = density(m)
            # the previous marker's mode (seed 0) is preferred unless another is much denser
            score = den * params.previous_stickiness if (from_previous and s_index == 0) else den
            if score > best[2]:
                best = (den, m, score)
        m = best[1]
        pos[k] = m + push * m / np.linalg.norm(m)
        present[k] = True
        conf[k] = best[0]
    return pos, present, conf
