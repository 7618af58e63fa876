"""Naive numpy references for the ops tests (loops, float64, written for clarity not speed)."""

import numpy as np


def sq_dists(a, b):
    """(M, 3), (N, 3) -> (M, N) squared distances in float64."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


def fps(points, m, mask=None, start=0, skip_small_norm=False):
    """One cloud: (N, 3) -> (M,) indices with the documented semantics of the op."""
    n = len(points)
    mask = np.ones(n, bool) if mask is None else np.asarray(mask)
    cand = mask & (
        (np.asarray(points, np.float64) ** 2).sum(-1) > 1e-3 if skip_small_norm else True
    )
    first = start if mask[start] else (int(np.argmax(mask)) if mask.any() else start)
    chosen, out = [first], [first]
    min_d = np.full(n, np.inf)
    while len(out) < m:
        min_d = np.minimum(min_d, sq_dists(points[chosen[-1]][None], points)[0])
        best, best_i = -1.0, None
        for i in range(n):  # first strict maximum among unchosen candidates
            if cand[i] and i not in chosen and min_d[i] > best:
                best, best_i = min_d[i], i
        if best_i is None:
            out.append(first)
        else:
            chosen.append(best_i)
            out.append(best_i)
    return np.array(out)


def ball_query(points, centers, radius, k, mask=None):
    """One cloud: -> idx (M, K), valid (M, K)."""
    mask = np.ones(len(points), bool) if mask is None else np.asarray(mask)
    d2 = sq_dists(centers, points)
    idx = np.zeros((len(centers), k), int)
    valid = np.zeros((len(centers), k), bool)
    for c in range(len(centers)):
        hits = [i for i in range(len(points)) if mask[i] and d2[c, i] < radius**2][:k]
        if hits:
            idx[c] = hits[0]
            idx[c, : len(hits)] = hits
            valid[c, : len(hits)] = True
    return idx, valid


def knn(queries, points, k, mask=None):
    """One cloud: -> idx (M, K), dists (M, K), valid (M, K); ties by lower index."""
    mask = np.ones(len(points), bool) if mask is None else np.asarray(mask)
    d2 = sq_dists(queries, points)
    valid_idx = np.flatnonzero(mask)
    idx = np.zeros((len(queries), k), int)
    for q in range(len(queries)):
        order = valid_idx[np.argsort(d2[q, valid_idx], kind="stable")][:k]
        idx[q] = order[0] if len(order) else 0
        idx[q, : len(order)] = order
    valid = np.arange(k)[None, :] < min(k, len(valid_idx))
    return idx, np.take_along_axis(d2, idx, 1), np.broadcast_to(valid, idx.shape)


def chamfer(x, y, squared=True, x_mask=None, y_mask=None):
    """One pair of clouds: -> (x_to_y, y_to_x)."""
    x = x if x_mask is None else x[np.asarray(x_mask)]
    y = y if y_mask is None else y[np.asarray(y_mask)]
    if len(x) == 0 or len(y) == 0:
        return 0.0, 0.0
    d = sq_dists(x, y)
    if not squared:
        d = np.sqrt(d)
    return d.min(1).mean(), d.min(0).mean()


def three_nn_interpolate(unknown, known, feats, known_mask=None):
    """One cloud: (N, 3), (M, 3), (M, C) -> (N, C)."""
    mask = np.ones(len(known), bool) if known_mask is None else np.asarray(known_mask)
    out = np.zeros((len(unknown), feats.shape[1]))
    kk = np.flatnonzero(mask)
    for i, u in enumerate(unknown):
        d = np.sqrt(((known[kk] - u) ** 2).sum(-1))
        near = np.argsort(d, kind="stable")[:3]
        w = 1.0 / (d[near] + 1e-8)
        out[i] = (w[:, None] * feats[kk[near]]).sum(0) / w.sum() if len(near) else 0.0
    return out


def umeyama(src, dst, weights=None):
    """NOCS ``aligning.py``-style weighted Umeyama: -> (R, t, s) with dst ~ s R src + t."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, yd = src - mu_s, dst - mu_d
    cov = (w[:, None] * yd).T @ xs
    u, s, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1
    rot = u @ np.diag(d) @ vt
    scale = (d * s).sum() / (w @ (xs**2).sum(-1))
    return rot, mu_d - scale * rot @ mu_s, scale


def box_corners(rotation, translation, size):
    """One box: NOCS ``get_3d_bbox`` corners, posed -> (8, 3)."""
    x, y, z = np.asarray(size) / 2
    local = np.array(
        [
            [x, y, z],
            [x, y, -z],
            [-x, y, z],
            [-x, y, -z],
            [x, -y, z],
            [x, -y, -z],
            [-x, -y, z],
            [-x, -y, -z],
        ]
    )
    return local @ np.asarray(rotation).T + translation
