"""Nearest model points, compiled: a k-d tree over a model's surface points that answers
scipy's `cKDTree.query(points, distance_upper_bound=r)` (k = 1) with the same neighbours and
distances, in a quarter to a half of its time, and that compiled loops (settle, ICP) can query without
the GIL. The registration asks it about every candidate pose's correspondences."""

from __future__ import annotations

import numpy as np
from numba import njit

LEAF = 16  # points per leaf (8: a quarter more time a query)


class KDTree:
    """A static k-d tree (median splits on the widest side) over N x 3 points."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.ascontiguousarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts):
            raise ValueError(f"KDTree: points of shape {pts.shape}, not N x 3 with N > 0")
        n = len(pts)
        cap = 4 * (n // LEAF + 1) + 8
        self.order = np.arange(n, dtype=np.int64)  # leaf order -> the points' own indices
        self.dim, self.split = np.zeros(cap, np.int64), np.zeros(cap)
        self.left, self.right = np.full(cap, -1, np.int64), np.full(cap, -1, np.int64)
        self.start, self.end = np.zeros(cap, np.int64), np.zeros(cap, np.int64)
        _build(pts, self.order, self.dim, self.split, self.left, self.right, self.start, self.end)
        self.points = pts  # in their own order (what the indices answered name)
        self.sorted = np.ascontiguousarray(pts[self.order])  # in leaf order
        self.n = n

    def arrays(self) -> tuple[np.ndarray, ...]:
        """What the compiled `nearest` takes before the query points."""
        return self.sorted, self.order, self.dim, self.split, self.left, self.right, self.start, self.end

    def query(self, points: np.ndarray, distance_upper_bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """Each point's nearest tree point closer than the bound: (distances, indices); inf and
        N where there is none (cKDTree's marks)."""
        q = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        return nearest(*self.arrays(), q, float(distance_upper_bound))


@njit(cache=True)
def _build(pts: np.ndarray, order: np.ndarray, dim: np.ndarray, split: np.ndarray, left: np.ndarray, right: np.ndarray,
           start: np.ndarray, end: np.ndarray) -> None:
    """Nodes depth first from an explicit stack: a node over more than LEAF points is split at
    the median of its widest coordinate, its points reordered (stably) in `order`."""
    stack = np.empty((128, 3), np.int64)  # (first, past the last, node); the pending nodes are fewer than the tree's depth
    stack[0, 0], stack[0, 1], stack[0, 2] = 0, pts.shape[0], 0
    top, nodes = 1, 1
    while top > 0:
        top -= 1
        s, e, nd = stack[top, 0], stack[top, 1], stack[top, 2]
        start[nd], end[nd] = s, e
        if e - s <= LEAF:
            continue
        widest, d = -1.0, 0
        for k in range(3):
            lo, hi = np.inf, -np.inf
            for t in range(s, e):
                x = pts[order[t], k]
                lo, hi = min(lo, x), max(hi, x)
            if hi - lo > widest:
                widest, d = hi - lo, k
        sub = order[s:e].copy()
        keys = np.empty(e - s)
        for t in range(e - s):
            keys[t] = pts[sub[t], d]
        o = np.argsort(keys, kind="mergesort")
        for t in range(e - s):
            order[s + t] = sub[o[t]]
        m = s + (e - s) // 2
        dim[nd], split[nd] = d, pts[order[m], d]
        left[nd], right[nd] = nodes, nodes + 1
        stack[top, 0], stack[top, 1], stack[top, 2] = s, m, nodes
        stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2] = m, e, nodes + 1
        top += 2
        nodes += 2


@njit(cache=True, nogil=True, error_model="numpy")
def nearest(sorted_pts: np.ndarray, order: np.ndarray, dim: np.ndarray, split: np.ndarray, left: np.ndarray, right: np.ndarray,
            start: np.ndarray, end: np.ndarray, Q: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """KDTree.query, compiled: down to the query's leaf, the far sides left on a stack with a
    lower bound of their squared distance (Arya and Mount's incremental distance: the offsets
    from the query to each far cell along the axes split on the way), each visited only while it
    could hold a point nearer than the best so far (the bound to start with)."""
    n = Q.shape[0]
    m = order.shape[0]
    out_d, out_i = np.full(n, np.inf), np.full(n, m)
    stack, lower = np.empty(64, np.int64), np.empty(64)
    offs = np.empty((64, 3))
    off = np.empty(3)
    b2 = bound * bound
    for q in range(n):
        x0, x1, x2 = Q[q, 0], Q[q, 1], Q[q, 2]
        best, found = b2, -1
        stack[0], lower[0], top = 0, 0.0, 1
        offs[0, 0] = offs[0, 1] = offs[0, 2] = 0.0
        while top > 0:
            top -= 1
            nd = stack[top]
            rd = lower[top]
            if rd >= best:
                continue
            off[0], off[1], off[2] = offs[top, 0], offs[top, 1], offs[top, 2]
            while left[nd] >= 0:
                k = dim[nd]
                diff = (x0 if k == 0 else (x1 if k == 1 else x2)) - split[nd]
                near, far = (left[nd], right[nd]) if diff < 0 else (right[nd], left[nd])
                far_rd = rd - off[k] * off[k] + diff * diff
                if far_rd < best:
                    stack[top], lower[top] = far, far_rd
                    offs[top, 0], offs[top, 1], offs[top, 2] = off[0], off[1], off[2]
                    offs[top, k] = diff
                    top += 1
                nd = near
            for p in range(start[nd], end[nd]):
                a, b, c = sorted_pts[p, 0] - x0, sorted_pts[p, 1] - x1, sorted_pts[p, 2] - x2
                d2 = a * a + b * b + c * c
                if d2 < best:
                    best, found = d2, p
        if found >= 0:
            out_d[q], out_i[q] = np.sqrt(best), order[found]
    return out_d, out_i
