"""Plane geometry for morphometry: polygons, polylines, rays (numpy, outside jit).

Every function here works in one Cartesian frame: points are ``(x, y)`` with ``x`` toward
anterior and ``y`` toward superior, in mm (the *canonical frame* of
:mod:`jaxmesh.morphometry.measures`). Polygons are closed implicitly: ``poly[-1]`` joins
``poly[0]``, and no point is repeated.
"""

from __future__ import annotations

import numpy as np

from ..geometry import arclength, interp_path, signed_area

__all__ = [
    "FoldError",
    "arclength",
    "clip_halfplane",
    "distance_to_polyline",
    "insert_point",
    "line_crossings",
    "point_at",
    "polygon_area",
    "polygon_moments",
    "polygon_perimeter",
    "points_in_polygon",
    "smooth_closed",
    "tangent_at",
]


class FoldError(ValueError):
    """A mesh's outline or medial axis folds (crosses itself, or leaves the outline): it has no well-defined
    inside there. :func:`jaxmesh.measure` then measures the mesh's rasterized mask instead."""


def polygon_area(poly) -> float:
    """Signed shoelace area of a closed polygon (P, 2); positive when counterclockwise."""
    p = np.asarray(poly, np.float64)
    if len(p) < 3:
        return 0.0
    return signed_area(np.concatenate([p, p[:1]]))


def polygon_perimeter(poly) -> float:
    """Length of the closed polygon (P, 2), including the edge from ``poly[-1]`` to ``poly[0]``."""
    p = np.asarray(poly, np.float64)
    return float(np.sum(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)))


def polygon_moments(poly):
    """Area, centroid (2,) and central second-moment matrix (2, 2) of a simple polygon (Green's theorem).

    The matrix is ``integral over the region of (p - c)(p - c)^T dA``, whatever the polygon's orientation.
    """
    p = np.asarray(poly, np.float64)
    q = np.roll(p, -1, axis=0)
    cr = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    a = 0.5 * np.sum(cr)
    if abs(a) <= 0.0:
        raise ValueError("the outline has zero area; pass a mask or mesh that covers a region")
    cx = np.sum((p[:, 0] + q[:, 0]) * cr) / (6.0 * a)
    cy = np.sum((p[:, 1] + q[:, 1]) * cr) / (6.0 * a)
    ixx = np.sum((p[:, 0] ** 2 + p[:, 0] * q[:, 0] + q[:, 0] ** 2) * cr) / 12.0
    iyy = np.sum((p[:, 1] ** 2 + p[:, 1] * q[:, 1] + q[:, 1] ** 2) * cr) / 12.0
    ixy = np.sum((p[:, 0] * q[:, 1] + 2 * p[:, 0] * p[:, 1] + 2 * q[:, 0] * q[:, 1] + q[:, 0] * p[:, 1]) * cr) / 24.0
    sign = np.sign(a)
    m = sign * np.array([[ixx, ixy], [ixy, iyy]]) - abs(a) * np.outer([cx, cy], [cx, cy])
    return abs(a), np.array([cx, cy]), m


def clip_halfplane(poly, normal, offset):
    """The part of a polygon where ``normal . p <= offset`` (Sutherland-Hodgman, one edge).

    The subject polygon may be non-convex: the result may then contain zero-width bridges
    along the clip line, which leave its shoelace area exactly the area of the clipped region.
    Returns an (K, 2) array, possibly empty.
    """
    p = np.asarray(poly, np.float64)
    if len(p) == 0:
        return p.reshape(0, 2)
    n = np.asarray(normal, np.float64)
    d = p @ n - float(offset)
    q = np.roll(p, -1, axis=0)
    dq = np.roll(d, -1)
    out = []
    for k in range(len(p)):
        if d[k] <= 0.0:
            out.append(p[k])
        if (d[k] <= 0.0) != (dq[k] <= 0.0):
            t = d[k] / (d[k] - dq[k])
            out.append(p[k] + t * (q[k] - p[k]))
    return np.asarray(out, np.float64).reshape(-1, 2)


def point_at(path, s_path, s) -> np.ndarray:
    """Points (K, 2) at arc lengths ``s`` (K,) along a polyline with cumulative arc ``s_path`` (clamped to its ends)."""
    return interp_path(np.asarray(path, np.float64), s_path, np.asarray(s, np.float64))


def tangent_at(path, s_path, s, half_width) -> np.ndarray:
    """Unit tangents (K, 2) at arc lengths ``s``: the chord from ``s - h`` to ``s + h`` (clipped to the ends)."""
    s = np.asarray(s, np.float64)
    a = point_at(path, s_path, s - half_width)
    b = point_at(path, s_path, s + half_width)
    d = b - a
    n = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(n <= 0.0):
        raise ValueError("the medial axis has a zero-length stretch; pass a mask or mesh with a non-degenerate axis")
    return d / n


def line_crossings(origins, directions, poly) -> np.ndarray:
    """Parameters ``lam`` (K, P) where the lines ``o + lam d`` cross each polygon edge; ``nan`` where not.

    Edge ``k`` runs from ``poly[k]`` to ``poly[k + 1]``, half-open at its end, so a line
    through a vertex counts it once.
    """
    o = np.asarray(origins, np.float64)[:, None, :]
    d = np.asarray(directions, np.float64)[:, None, :]
    a = np.asarray(poly, np.float64)[None]
    e = np.roll(a, -1, axis=1) - a
    den = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    w = a - o
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / den
        u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den
    ok = (np.abs(den) > 1e-15) & (u >= 0.0) & (u < 1.0)
    return np.where(ok, lam, np.nan)


def points_in_polygon(points, poly) -> np.ndarray:
    """Boolean (K,): which points lie inside the closed polygon (even-odd rule, matplotlib's C code)."""
    from matplotlib.path import Path

    return Path(np.asarray(poly, np.float64), closed=False).contains_points(np.asarray(points, np.float64))


def distance_to_polyline(points, line, *, closed=False, chunk=4096) -> np.ndarray:
    """Distance (K,) from each point to the nearest segment of a polyline (Q, 2) (closed: plus the last edge)."""
    p = np.asarray(points, np.float64)
    a = np.asarray(line, np.float64)
    b = np.roll(a, -1, axis=0) if closed else a[1:]
    a = a if closed else a[:-1]
    e = b - a
    ee = np.maximum(np.sum(e * e, axis=1), 1e-300)
    out = np.empty(len(p))
    for i in range(0, len(p), chunk):
        w = p[i : i + chunk, None, :] - a[None]
        t = np.clip(np.sum(w * e[None], axis=2) / ee[None], 0.0, 1.0)
        r = w - t[..., None] * e[None]
        out[i : i + chunk] = np.sqrt(np.min(np.sum(r * r, axis=2), axis=1))
    return out


def insert_point(poly, point):
    """Insert ``point`` into the closed polygon at its nearest edge; returns (new polygon, its index).

    A point within 1e-9 of a vertex is that vertex (nothing is inserted).
    """
    p = np.asarray(poly, np.float64)
    x = np.asarray(point, np.float64)
    a, b = p, np.roll(p, -1, axis=0)
    e = b - a
    t = np.clip(np.sum((x - a) * e, axis=1) / np.maximum(np.sum(e * e, axis=1), 1e-300), 0.0, 1.0)
    dist = np.linalg.norm(a + t[:, None] * e - x, axis=1)
    k = int(np.argmin(dist))
    scale = max(float(np.ptp(p, axis=0).max()), 1.0)
    if np.linalg.norm(p[k] - x) <= 1e-9 * scale:
        return p.copy(), k
    k1 = (k + 1) % len(p)
    if np.linalg.norm(p[k1] - x) <= 1e-9 * scale:
        return p.copy(), k1
    return np.concatenate([p[: k + 1], x[None], p[k + 1 :]]), k + 1


def smooth_closed(poly, *, spacing, sigma):
    """The closed polygon resampled every ``spacing`` along its arc and smoothed by a Gaussian of ``sigma`` (arc).

    Used on a binary mask's 0.5 iso-contour, whose staircase makes it up to 8 % longer than the curve it
    digitises; the smoothing moves the curve by about ``sigma^2 kappa / 2`` (kappa: its curvature).
    """
    from scipy.ndimage import gaussian_filter1d

    p = np.asarray(poly, np.float64)
    closed = np.concatenate([p, p[:1]])
    s = arclength(closed)
    n = max(int(np.ceil(s[-1] / spacing)), 8)
    q = point_at(closed, s, np.arange(n) * (s[-1] / n))
    sig = sigma / (s[-1] / n)
    return np.stack([gaussian_filter1d(q[:, j], sig, mode="wrap") for j in (0, 1)], axis=1)
