"""Frenet frame along a polyline reference path, vectorised over any number of points.

The frame is continuous across segment joints: each vertex carries a unit normal (the bisector of
its two segments' normals) and the normal is interpolated linearly along every segment. On a
straight run the frame is the exact orthogonal offset; across a joint it bends smoothly instead of
leaving the wedge-shaped gaps and overlaps of a per-segment projection. ``to_frenet`` solves the
exact inverse of ``to_cartesian`` (a quadratic per candidate segment), so a round trip is exact to
floating-point precision.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]


def _cross(ax: FloatArray, ay: FloatArray, bx: FloatArray, by: FloatArray) -> FloatArray:
    return ax * by - ay * bx


class ReferencePath:
    """A reference path: a polyline with arc length ``s`` and signed lateral offset ``d``.

    Args:
        points: ``(M, 2)`` vertices [m], in driving order, ``M >= 2``.
        s_origin: arc length [m] from the first vertex at which ``s = 0``.

    ``s`` [m] grows along the path (negative before the origin), ``d`` [m] is positive to the left.
    """

    def __init__(self, points: ArrayLike, s_origin: float = 0.0) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError("a reference path needs an (M >= 2, 2) array of vertices")
        if not np.isfinite(pts).all():
            raise ValueError("reference path vertices must be finite")
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9])
        pts = pts[keep]
        if len(pts) < 2:
            raise ValueError("a reference path needs two distinct vertices")
        self.points: FloatArray = pts
        self._seg = np.diff(pts, axis=0)
        self._seg_len = np.hypot(self._seg[:, 0], self._seg[:, 1])
        self.s_vertices: FloatArray = np.concatenate([[0.0], np.cumsum(self._seg_len)]) - s_origin
        tangent = self._seg / self._seg_len[:, None]
        seg_normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        normals = np.empty_like(pts)
        normals[0] = seg_normal[0]
        normals[-1] = seg_normal[-1]
        bisector = seg_normal[:-1] + seg_normal[1:]
        normals[1:-1] = bisector / np.linalg.norm(bisector, axis=1, keepdims=True)
        self._normals = normals
        self._tree = cKDTree(pts)

    @property
    def length(self) -> float:
        """Total arc length [m]."""
        return float(self.s_vertices[-1] - self.s_vertices[0])

    @property
    def s_start(self) -> float:
        """``s`` [m] of the first vertex."""
        return float(self.s_vertices[0])

    @property
    def s_end(self) -> float:
        """``s`` [m] of the last vertex."""
        return float(self.s_vertices[-1])

    def _locate(self, s: FloatArray) -> tuple[NDArray[np.intp], FloatArray]:
        seg = np.clip(np.searchsorted(self.s_vertices, s, side="right") - 1, 0, len(self._seg) - 1)
        t = (s - self.s_vertices[seg]) / self._seg_len[seg]
        return seg, t

    def _normal(self, seg: NDArray[np.intp], t: FloatArray) -> FloatArray:
        tc = np.clip(t, 0.0, 1.0)[..., None]
        return (1.0 - tc) * self._normals[seg] + tc * self._normals[seg + 1]

    def to_cartesian(self, s: ArrayLike, d: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Frenet ``(s, d)`` [m] to Cartesian ``(x, y)`` [m]; any matching shapes."""
        s_arr, d_arr = np.broadcast_arrays(np.asarray(s, np.float64), np.asarray(d, np.float64))
        seg, t = self._locate(s_arr)
        normal = self._normal(seg, t)
        base = self.points[seg] + t[..., None] * self._seg[seg]
        xy = base + d_arr[..., None] * normal
        return xy[..., 0], xy[..., 1]

    def heading_at(self, s: ArrayLike) -> FloatArray:
        """Heading [rad] of the frame's tangent at ``s`` (continuous across joints)."""
        s_arr = np.asarray(s, np.float64)
        seg, t = self._locate(s_arr)
        normal = self._normal(seg, t)
        return np.arctan2(-normal[..., 0], normal[..., 1])

    def to_frenet(self, x: ArrayLike, y: ArrayLike, candidates: int = 3) -> tuple[FloatArray, FloatArray]:
        """Cartesian ``(x, y)`` [m] to Frenet ``(s, d)`` [m]; any matching shapes.

        The foot point is searched on the segments around the ``candidates`` nearest vertices, which
        is exact for points closer to the path than its radius of curvature.
        """
        xa, ya = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        shape = xa.shape
        q = np.stack([xa.ravel(), ya.ravel()], axis=1)
        if len(q) == 0:
            return np.zeros(shape), np.zeros(shape)
        k = min(candidates, len(self.points))
        _, nearest = self._tree.query(q, k=k)
        nearest = nearest.reshape(len(q), k)
        n_seg = len(self._seg)
        segs = np.concatenate([nearest - 1, nearest], axis=1).clip(0, n_seg - 1)  # (N, 2k)

        p0 = self.points[segs]
        e = self._seg[segs]
        n0 = self._normals[segs]
        dn = self._normals[segs + 1] - n0
        rx, ry = q[:, None, 0] - p0[..., 0], q[:, None, 1] - p0[..., 1]
        a = -_cross(e[..., 0], e[..., 1], dn[..., 0], dn[..., 1])
        b = _cross(rx, ry, dn[..., 0], dn[..., 1]) - _cross(e[..., 0], e[..., 1], n0[..., 0], n0[..., 1])
        c = _cross(rx, ry, n0[..., 0], n0[..., 1])
        t = _solve_unit_root(a, b, c)

        lo = np.where(segs == 0, -np.inf, -1e-9)
        hi = np.where(segs == n_seg - 1, np.inf, 1.0 + 1e-9)
        feasible = np.isfinite(t) & (t >= lo) & (t <= hi)
        tc = np.clip(t, 0.0, 1.0)
        nx = n0[..., 0] + tc * dn[..., 0]
        ny = n0[..., 1] + tc * dn[..., 1]
        fx = rx - t * e[..., 0]
        fy = ry - t * e[..., 1]
        d = (fx * nx + fy * ny) / (nx * nx + ny * ny)
        score = np.where(feasible, np.abs(d), np.inf)
        best = np.argmin(score, axis=1)
        rows = np.arange(len(q))
        seg_best = segs[rows, best]
        s = self.s_vertices[seg_best] + t[rows, best] * self._seg_len[seg_best]
        d_best = d[rows, best]
        lost = ~np.isfinite(score[rows, best])
        if lost.any():  # only beyond a sharp corner: fall back to the nearest vertex
            v = nearest[lost, 0]
            s[lost] = self.s_vertices[v]
            normal = self._normals[v]
            d_best[lost] = np.einsum("ij,ij->i", q[lost] - self.points[v], normal)
        return s.reshape(shape), d_best.reshape(shape)


def _solve_unit_root(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """The root of ``a t^2 + b t + c = 0`` nearest to the interval [0, 1] (NaN if none)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        linear = np.abs(a) <= 1e-12 * np.maximum(np.abs(b), 1e-300)
        t_lin = -c / b
        disc = b * b - 4.0 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        qq = -0.5 * (b + np.copysign(sq, b))
        t1 = qq / a
        t2 = c / qq
        dist1 = np.abs(t1 - np.clip(t1, 0.0, 1.0))
        dist2 = np.abs(t2 - np.clip(t2, 0.0, 1.0))
        dist1 = np.where(np.isfinite(t1), dist1, np.inf)
        dist2 = np.where(np.isfinite(t2), dist2, np.inf)
        t_quad = np.where(dist1 <= dist2, t1, t2)
        t_quad = np.where(disc < 0, np.nan, t_quad)
        return np.where(linear, t_lin, t_quad)
