"""The medial axis as a measuring line: ended on the outline, stations, turning and bending.

All points are in the canonical frame of :mod:`jaxmesh.morphometry.measures`: ``(x, y)`` mm,
``x`` toward anterior, ``y`` toward superior. Runs in numpy, outside jit.

**Ending the axis on the outline.** A skeleton (or a mesh's medial chain) is reliable
only away from the object's ends: near a flat end it forks into the corners, near a
rounded end it stops at the centre of the end cap, and the meshing's smoothing and
straight extension to the tips can carry a forked end into a corner (a 4 % longer axis
on a square-ended annular sector). So at each end:

1. **Cut.** Walking inward from the end, the axis is cut at the first point ``c`` whose
   arc distance ``s`` from the end is at least :data:`TRIM_RADII` inscribed radii ``r(s)``
   (the distance to the outline, sampled every quarter pixel from two pixels in), and at
   most :data:`MAX_TRIM` of the length in: one radius for the end's own extent (a flat end
   forks one radius from its face; a round cap's centre is one radius from its apex) and
   one for the smoothing. Near a tip ``r`` grows with ``s`` (as ``s`` at a round tip,
   ``0.7 s`` along a branch into a square corner), so this is where ``r`` has settled.
2. **Centre.** Over the last ``w = max(r_cut, 2 px)`` before ``c`` the axis is moved onto
   the midpoints of its normal chords by a ramp from 0 to 1, so that ``c`` is centred
   without a kink (a skeleton branch into a corner is off-centre there).
3. **Tip.** The chord through ``c`` along the axis normal meets the outline once on each
   side; a first tip is the arc-length midpoint of the outline between the two points,
   around the end. On a bend the outer side is the longer, which moves that midpoint
   outward (by the half-thickness times the angle the axis turns between ``c`` and the
   end), so it is refined once: the chord square to the outline's normal at the first tip,
   ``r_cut`` inside it (closer if that point is outside), has sides of equal length to
   the end up to second order, and the tip is the arc-length midpoint between its ends.
   It is the midpoint of a flat end and the apex of a round one.
4. **Join.** ``c`` is joined to the tip by the cubic Hermite curve that leaves ``c`` along
   the centred axis (its chord over the ``w`` before ``c``) and meets the outline
   square to it (its normal at the tip, from its chord over +-``max(r_cut / 4, 1 px)``),
   with end slopes equal to the distance between them; where that curve would leave the
   outline, by the straight segment; where that would too (a fitted mesh whose thin end
   has collapsed), the axis keeps its own end, up to where it first crosses the outline.

**Turning.** The net turning is taken on the polyline through the two tips and the 100
thickness stations (1 % of the length apart), so that pixel-scale wiggles of the end
pieces do not enter it.
"""

from __future__ import annotations

import numpy as np

from .geometry import (
    FoldError,
    arclength,
    distance_to_polyline,
    insert_point,
    line_crossings,
    point_at,
    points_in_polygon,
    tangent_at,
)

__all__ = ["MAX_TRIM", "N_STATIONS", "TANGENT_HALF_WIDTH", "TRIM_RADII", "bending_angle", "end_on_outline",
           "station_arcs", "stations", "turning_angle"]

#: The axis is cut where the arc distance from its end reaches this many inscribed radii (see the module text).
TRIM_RADII = 2.0
#: At most this fraction of the axis length is cut at each end.
MAX_TRIM = 0.25
#: Half-width of the chord that gives a tangent, as a fraction of the axis length (at least one pixel).
TANGENT_HALF_WIDTH = 0.005
#: Thickness stations along the axis.
N_STATIONS = 100


def _first_exit(origin, direction, outline):
    lam = line_crossings(origin[None], direction[None], outline)[0]
    lam = lam[np.isfinite(lam) & (lam > 1e-12)]
    return None if lam.size == 0 else origin + float(lam.min()) * direction


def _trim_arc(path, s, outline, step):
    """Arc length to cut at the start of ``path``, and the inscribed radius there (see the module text)."""
    limit = MAX_TRIM * s[-1]
    arcs = np.arange(8.0 * step, limit + step, step)  # at least two pixels in
    pts = point_at(path, s, arcs)
    r = distance_to_polyline(pts, outline, closed=True)
    ok = np.nonzero((arcs >= TRIM_RADII * r) & points_in_polygon(pts, outline))[0]
    k = int(ok[0]) if ok.size else len(arcs) - 1
    return float(min(arcs[k], limit)), float(r[k])


def _direction(line, window):
    """Unit direction at the end of ``line``: the chord over its last ``window``."""
    s = arclength(line)
    b, c = point_at(line, s, [s[-1] - window, s[-1]])
    d = c - b
    n = float(np.linalg.norm(d))
    if n <= 0.0:
        raise ValueError("the medial axis has a zero-length end; pass a mask or mesh of an elongated object")
    return d / n


def _chord(outline, p, t):
    """The two ends of the chord through ``p`` along the normal of ``t`` (first crossings), or None."""
    n = np.array([-t[1], t[0]])
    lam = line_crossings(p[None], n[None], outline)[0]
    hi = lam[np.isfinite(lam) & (lam > 0.0)]
    lo = lam[np.isfinite(lam) & (lam <= 0.0)]
    if hi.size == 0 or lo.size == 0:
        return None
    return p + lo.max() * n, p + hi.min() * n


def _arc_midpoint(outline, e1, e2, near):
    """The arc-length midpoint of the outline between ``e1`` and ``e2``, on the side holding ``near``."""
    poly, i1 = insert_point(outline, e1)
    n1 = len(poly)
    poly, i2 = insert_point(poly, e2)
    if len(poly) > n1 and i2 <= i1:  # e2 went in before e1 and shifted it
        i1 += 1
    n = len(poly)
    k_near = int(np.argmin(np.sum((poly - near) ** 2, axis=1)))
    for a, b in ((i1, i2), (i2, i1)):
        idx = (a + np.arange((b - a) % n + 1)) % n
        if k_near in idx:
            arc = poly[idx]
            sa = arclength(arc)
            return point_at(arc, sa, [0.5 * sa[-1]])[0]
    raise ValueError("could not find the end of the outline; check the mask or mesh")  # pragma: no cover


def _outline_normal(outline, point, half_width):
    """Unit normal of the closed outline at ``point`` (on it), from its chord over +-``half_width`` of arc."""
    poly, i = insert_point(outline, point)
    ring = np.roll(poly, -i, axis=0)
    closed = np.concatenate([ring, ring[:1]])
    sc = arclength(closed)
    d = point_at(closed, sc, [half_width])[0] - point_at(closed, sc, [sc[-1] - half_width])[0]
    nd = float(np.linalg.norm(d))
    if nd <= 0.0:
        raise ValueError("the outline is degenerate at an end of the axis; check the mask or mesh")
    return np.array([-d[1], d[0]]) / nd


def _centre_end(line, outline, window, pixel):
    """``line`` (ending at the cut) with its last ``window`` moved onto its normal-chord midpoints by a 0-1 ramp."""
    s = arclength(line)
    sel = np.nonzero(s >= s[-1] - window)[0]
    t = tangent_at(line, s, s[sel], pixel)
    out = line.copy()
    for k, i in enumerate(sel):
        chord = _chord(outline, line[i], t[k])
        if chord is not None:
            ramp = min(max((s[i] - (s[-1] - window)) / window, 0.0), 1.0)
            out[i] = line[i] + ramp * (0.5 * (chord[0] + chord[1]) - line[i])
    return out


def _join(c, t, tip, out_dir, outline, pixel, rest):
    """Points (K, 2) from just after ``c`` to the tip: the Hermite curve of the module text, else the segment, else
    (when both leave the outline, as on a fitted mesh whose end has collapsed) the axis's own end ``rest``."""
    d = float(np.linalg.norm(tip - c))
    if d <= 1e-9:
        return tip[None]
    tau = np.linspace(0.0, 1.0, max(int(np.ceil(d / (0.25 * pixel))), 4) + 1)[1:, None]
    hermite = ((2 * tau**3 - 3 * tau**2 + 1) * c + (tau**3 - 2 * tau**2 + tau) * d * t
               + (-2 * tau**3 + 3 * tau**2) * tip + (tau**3 - tau**2) * d * out_dir)
    for curve in (hermite, c + tau * (tip - c)):
        if np.all(points_in_polygon(curve[:-1], outline)):
            curve[-1] = tip
            return curve
    # the axis's own end, up to where it first leaves the outline (it can, where the outline was smoothed)
    line = np.concatenate([c[None], rest])
    inside = points_in_polygon(line, outline)
    out = np.nonzero(~inside[1:])[0]
    if out.size == 0 or out[0] == len(rest) - 1:
        return rest
    k = int(out[0])  # segment line[k] -> line[k + 1] leaves the outline
    lam = line_crossings(line[k][None], (line[k + 1] - line[k])[None], outline)[0]
    lam = lam[np.isfinite(lam) & (lam > 0.0) & (lam <= 1.0)]
    if not inside[k] or lam.size == 0:
        raise FoldError("the medial axis cannot be joined to the outline inside it near an end (the mesh folds "
                        "there); refit, or measure the mask instead (jm.rasterize(mesh, shape))")
    return np.concatenate([rest[:k], (line[k] + lam.min() * (line[k + 1] - line[k]))[None]])


def _end(line, outline, pixel, r_cut, near, rest):
    """The axis beyond the end of ``line`` (which ends at the cut) to its tip, and ``line`` with its end centred."""
    window = max(r_cut, 2.0 * pixel)
    line = _centre_end(line, outline, window, pixel)
    s = arclength(line)
    c = line[-1]
    t = _direction(line, window)
    chord = _chord(outline, c, tangent_at(line, s, [s[-1]], pixel)[0])
    if chord is None:
        raise FoldError("the medial axis leaves the outline near an end (the mesh folds there); refit, or measure "
                         "the mask instead (jm.rasterize(mesh, shape))")
    tip = _arc_midpoint(outline, chord[0], chord[1], near)
    half = max(0.25 * r_cut, pixel)
    nrm = _outline_normal(outline, tip, half)
    out_dir = nrm if np.dot(nrm, tip - c) >= 0.0 else -nrm
    depth = r_cut
    while depth >= 0.25 * pixel:
        p2 = tip - depth * out_dir
        if points_in_polygon(p2[None], outline)[0]:
            chord2 = _chord(outline, p2, out_dir)
            if chord2 is not None:
                tip = _arc_midpoint(outline, chord2[0], chord2[1], tip)
                nrm = _outline_normal(outline, tip, half)
                out_dir = nrm if np.dot(nrm, tip - c) >= 0.0 else -nrm
            break
        depth *= 0.5
    return _join(c, t, tip, out_dir, outline, pixel, rest), line


def end_on_outline(path, outline, *, pixel):
    """The axis ``path`` (Q, 2), re-ended on ``outline`` (P, 2) at both ends (see the module text).

    Parameters
    ----------
    path : (Q, 2) float, mm
        The medial axis from the anterior end to the posterior end, inside the outline.
    outline : (P, 2) float, mm
        The closed outline.
    pixel : float
        The smaller pixel size, mm.

    Returns
    -------
    (Q', 2) float
        The new axis: the kept middle part, joined at each end to its tip on the outline.
    """
    p = np.asarray(path, np.float64)
    s = arclength(p)
    if s[-1] <= 0.0:
        raise ValueError("the medial axis has zero length; pass a mask or mesh of an elongated object")
    step = 0.25 * pixel
    cut0, r0 = _trim_arc(p, s, outline, step)
    cut1, r1 = _trim_arc(p[::-1], s[-1] - s[::-1], outline, step)
    cut1 = s[-1] - cut1
    if cut1 - cut0 < 2.0 * pixel:  # a short blob: keep the middle two pixels
        mid = 0.5 * (cut0 + cut1)
        cut0, cut1 = mid - pixel, mid + pixel
    ends = point_at(p, s, [cut0, cut1])
    if not np.all(points_in_polygon(ends, outline)):
        raise FoldError("the medial axis leaves the outline near an end (the mesh folds there); refit, or measure "
                         "the mask instead (jm.rasterize(mesh, shape))")
    core = np.concatenate([ends[:1], p[(s > cut0) & (s < cut1)], ends[1:]])
    rest0 = p[s < cut0][::-1]  # the axis's own ends beyond the cuts, outward
    rest1 = p[s > cut1]
    head, core = _end(core[::-1], outline, pixel, r0, p[0], rest0)
    tail, core = _end(core[::-1], outline, pixel, r1, p[-1], rest1)
    return np.concatenate([head[::-1], core, tail])


def station_arcs(length, n=N_STATIONS) -> np.ndarray:
    """Arc lengths ``(k + 1/2) / n * length`` of the ``n`` thickness stations, (n,)."""
    return (np.arange(n) + 0.5) / n * float(length)


def stations(axis, *, pixel, n=N_STATIONS):
    """Points (n, 2), unit tangents (n, 2) and unit normals (n, 2) at the ``n`` stations of ``axis``.

    The tangent is the chord over +-``max(TANGENT_HALF_WIDTH * length, pixel)``; the normal is the tangent turned
    counterclockwise by 90 degrees.
    """
    s = arclength(axis)
    arcs = station_arcs(s[-1], n)
    h = max(TANGENT_HALF_WIDTH * s[-1], pixel)
    t = tangent_at(axis, s, arcs, h)
    return point_at(axis, s, arcs), t, np.stack([-t[:, 1], t[:, 0]], axis=1)


def turning_angle(axis) -> float:
    """Net signed turning of a polyline ``axis`` (Q, 2) from its first to its last segment, radians.

    The sum of the signed exterior angles at its vertices (counterclockwise positive), i.e. the integral of its
    signed curvature; zero-length segments are skipped.
    """
    d = np.diff(np.asarray(axis, np.float64), axis=0)
    d = d[np.linalg.norm(d, axis=1) > 0.0]
    ang = np.arctan2(d[:, 1], d[:, 0])
    return float(np.sum(np.angle(np.exp(1j * np.diff(ang)))))


def bending_angle(axis) -> float:
    """Angle (radians, in [0, pi]) between the chords of the first and the last 10 % of the axis's arc length."""
    p = np.asarray(axis, np.float64)
    s = arclength(p)
    q = point_at(p, s, [0.0, 0.1 * s[-1], 0.9 * s[-1], s[-1]])
    a, b = q[1] - q[0], q[3] - q[2]
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))
