"""Frenet frame along a polyline reference path, vectorised over any number of points.

The frame is continuous across segment joints: each vertex carries a unit normal (the bisector of
its two segments' normals) and the normal is interpolated linearly along every segment. On a
straight run the frame is the exact orthogonal offset; across a joint it bends smoothly instead of
leaving the wedge-shaped gaps and overlaps of a per-segment projection. ``to_frenet`` solves the
exact inverse of ``to_cartesian`` (a quadratic per candidate segment), so a round trip is exact to
floating-point precision.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]
GRID_MIN_POINTS = 20_000
CHUNK_POINTS = 32_768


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
        self._grid: _VertexGrid | None = None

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

    def curvature_at(self, s: ArrayLike, half_window: float = 2.0) -> FloatArray:
        """Curvature [1/m] of the frame's tangent at ``s`` (left bends positive): the heading's central
        difference over ``±half_window`` [m], clipped to the path."""
        s_arr = np.asarray(s, np.float64)
        lo = np.clip(s_arr - half_window, self.s_start, self.s_end)
        hi = np.clip(s_arr + half_window, self.s_start, self.s_end)
        turn = np.angle(np.exp(1j * (self.heading_at(hi) - self.heading_at(lo))))
        return turn / np.maximum(hi - lo, 1e-9)

    def _refine_nearest(
        self, qx: FloatArray, qy: FloatArray, guess: NDArray[np.intp], window: int
    ) -> NDArray[np.intp]:
        """The nearest vertex among those within ``window`` vertices of ``guess``."""
        best = guess.copy()
        best_dist = (qx - self.points[guess, 0]) ** 2 + (qy - self.points[guess, 1]) ** 2
        last = len(self.points) - 1
        for offset in range(-window, window + 1):
            if offset == 0:
                continue
            v = np.clip(guess + offset, 0, last)
            dist = (qx - self.points[v, 0]) ** 2 + (qy - self.points[v, 1]) ** 2
            closer = dist < best_dist
            best[closer], best_dist[closer] = v[closer], dist[closer]
        return best

    def _solve_on_segment(
        self, qx: FloatArray, qy: FloatArray, seg: NDArray[np.intp]
    ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Frenet coordinates of the points relative to segment ``seg`` (one per point), and feasibility.

        Solves ``q = P + t e + d n(t)`` with ``n(t) = N0 + t dN``: the cross product of
        ``q - P - t e`` with ``n(t)`` vanishes, a quadratic in ``t``.
        """
        px, py = self.points[seg, 0], self.points[seg, 1]
        ex, ey = self._seg[seg, 0], self._seg[seg, 1]
        n0x, n0y = self._normals[seg, 0], self._normals[seg, 1]
        dnx, dny = self._normals[seg + 1, 0] - n0x, self._normals[seg + 1, 1] - n0y
        rx, ry = qx - px, qy - py
        a = -_cross(ex, ey, dnx, dny)
        b = _cross(rx, ry, dnx, dny) - _cross(ex, ey, n0x, n0y)
        c = _cross(rx, ry, n0x, n0y)
        t = _solve_unit_root(a, b, c)
        n_seg = len(self._seg)
        lo = np.where(seg == 0, -np.inf, -1e-9)
        hi = np.where(seg == n_seg - 1, np.inf, 1.0 + 1e-9)
        feasible = (t >= lo) & (t <= hi)  # False for NaN
        tc = np.clip(t, 0.0, 1.0)
        nx = n0x + tc * dnx
        ny = n0y + tc * dny
        d = ((rx - t * ex) * nx + (ry - t * ey) * ny) / (nx * nx + ny * ny)
        s = self.s_vertices[seg] + t * self._seg_len[seg]
        return s, d, feasible

    def to_frenet(self, x: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Cartesian ``(x, y)`` [m] to Frenet ``(s, d)`` [m]; any matching shapes.

        The foot point is searched on the segments around the path vertex nearest to the point
        (looked up in a precomputed grid, or a k-d tree far from the path), which is exact for
        points closer to the path than its radius of curvature.
        """
        xa, ya = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        shape = xa.shape
        qx_all, qy_all = np.ascontiguousarray(xa.ravel()), np.ascontiguousarray(ya.ravel())
        n = len(qx_all)
        if n == 0:
            return np.zeros(shape), np.zeros(shape)
        if n >= GRID_MIN_POINTS and self._grid is None:
            self._grid = _VertexGrid(self.points, self._seg_len, self._tree)
        s_out, d_out = np.empty(n), np.empty(n)
        # cache-sized chunks on a few threads: numpy releases the GIL inside its loops
        bounds = [(i, min(i + CHUNK_POINTS, n)) for i in range(0, n, CHUNK_POINTS)]

        def work(span: tuple[int, int]) -> None:
            i0, i1 = span
            s_out[i0:i1], d_out[i0:i1] = self._to_frenet_flat(qx_all[i0:i1], qy_all[i0:i1])

        if len(bounds) == 1:
            work(bounds[0])
        else:
            with ThreadPoolExecutor(max_workers=min(len(bounds), os.cpu_count() or 1)) as pool:
                list(pool.map(work, bounds))
        return s_out.reshape(shape), d_out.reshape(shape)

    def _to_frenet_flat(self, qx: FloatArray, qy: FloatArray) -> tuple[FloatArray, FloatArray]:
        q = np.stack([qx, qy], axis=1)
        if self._grid is None:  # a k-d tree query beats building the lookup grid
            vertex = self._tree.query(q, k=1)[1].astype(np.intp)
        else:
            vertex = self._refine_nearest(qx, qy, self._grid.nearest_vertex(q), self._grid.window)
        n_seg = len(self._seg)
        best_s = np.empty(len(q))
        best_d = np.empty(len(q))
        best_score = np.full(len(q), np.inf)
        for seg in (np.maximum(vertex - 1, 0), np.minimum(vertex, n_seg - 1)):
            s, d, feasible = self._solve_on_segment(qx, qy, seg)
            score = np.where(feasible, np.abs(d), np.inf)
            better = score < best_score
            best_s[better], best_d[better], best_score[better] = s[better], d[better], score[better]
        lost = np.flatnonzero(~np.isfinite(best_score))
        if len(lost):  # the foot is further along (sharp corner or far point): widen the search
            qx_l, qy_l, v = qx[lost], qy[lost], vertex[lost]
            for offset in (-3, -2, 1, 2):
                s, d, feasible = self._solve_on_segment(qx_l, qy_l, np.clip(v + offset, 0, n_seg - 1))
                score = np.where(feasible, np.abs(d), np.inf)
                better = score < best_score[lost]
                best_s[lost[better]], best_d[lost[better]] = s[better], d[better]
                best_score[lost[better]] = score[better]
        lost = np.flatnonzero(~np.isfinite(best_score))
        if len(lost):  # the grid's guess was off (uneven vertex spacing): ask the k-d tree
            qx_l, qy_l = qx[lost], qy[lost]
            v = self._tree.query(q[lost], k=1)[1].astype(np.intp)
            vertex[lost] = v
            for seg in (np.maximum(v - 1, 0), np.minimum(v, n_seg - 1)):
                s, d, feasible = self._solve_on_segment(qx_l, qy_l, seg)
                score = np.where(feasible, np.abs(d), np.inf)
                better = score < best_score[lost]
                best_s[lost[better]], best_d[lost[better]] = s[better], d[better]
                best_score[lost[better]] = score[better]
        lost = np.flatnonzero(~np.isfinite(best_score))
        if len(lost):  # beyond a corner sharper than the frame can represent: nearest vertex
            v = vertex[lost]
            best_s[lost] = self.s_vertices[v]
            best_d[lost] = np.einsum("ij,ij->i", q[lost] - self.points[v], self._normals[v])
        return best_s, best_d


class _VertexGrid:
    """Nearest path vertex by a lookup table on a square grid around the path.

    Each cell stores the vertex nearest to its centre; the true nearest vertex of any point in the
    cell is then within ``window`` vertices of it. Points off the grid use the k-d tree.
    """

    MARGIN_M = 150.0
    MAX_CELLS = 150_000

    def __init__(self, points: FloatArray, seg_len: FloatArray, tree: cKDTree) -> None:
        self._tree = tree
        lo = points.min(axis=0) - self.MARGIN_M
        hi = points.max(axis=0) + self.MARGIN_M
        area = float(np.prod(hi - lo))
        typical = float(np.median(seg_len))
        cell = max(typical, np.sqrt(area / self.MAX_CELLS), 0.25)
        shape = np.ceil((hi - lo) / cell).astype(np.int64) + 1
        gx = lo[0] + cell * (np.arange(shape[0]) + 0.5)
        gy = lo[1] + cell * (np.arange(shape[1]) + 0.5)
        centres = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
        _, nearest = tree.query(centres, k=1, workers=-1)
        self._lo = lo
        self._cell = cell
        self._shape = shape
        self._nearest = nearest.astype(np.int32).reshape(shape)
        # a point is at most half a cell diagonal from its cell centre: look that far along the path
        reach = cell * np.sqrt(0.5)
        self.window = int(min(8, 1 + np.ceil(reach / max(typical, 1e-3))))

    def nearest_vertex(self, q: FloatArray) -> NDArray[np.intp]:
        """Index of a vertex within ``window`` vertices of the nearest one, for each point of ``q`` ``(N, 2)``."""
        ij = np.floor((q - self._lo) / self._cell).astype(np.int64)
        inside = (ij >= 0).all(axis=1) & (ij[:, 0] < self._shape[0]) & (ij[:, 1] < self._shape[1])
        out = np.empty(len(q), dtype=np.intp)
        out[inside] = self._nearest[ij[inside, 0], ij[inside, 1]]
        if not inside.all():
            _, far = self._tree.query(q[~inside], k=1)
            out[~inside] = far
        return out


def _solve_unit_root(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """The root of ``a t^2 + b t + c = 0`` nearest to the interval [0, 1] (NaN if none)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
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
