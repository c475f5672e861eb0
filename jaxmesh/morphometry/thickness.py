"""Thickness profiles two ways: along the medial normals, and along Laplace streamlines.

Both methods measure at the same stations: the points of the medial axis at arc length
``(k + 1/2) / 100`` of its length from the anterior end (:func:`jaxmesh.morphometry.axis.stations`),
so that their profiles compare point for point. Points are in the canonical frame of
:mod:`jaxmesh.morphometry.measures` (``(x, y)`` mm, ``x`` anterior, ``y`` superior).

``"medial"`` (the default of :func:`jaxmesh.morphometry.measure`)
    The medial model's thickness: the length of the chord through the station along the
    axis normal, from where it first leaves the outline on one side to where it first
    leaves it on the other, each on its own side of the axis (see
    :func:`medial_thickness` for the rare half that slips past the inner corner of a
    tight bend). A mesh's thickness springs join each medial node to its left and right
    boundary nodes along this normal (paper sec. 4); the chord is the same measurement at
    any point of the axis, against the outline itself.
``"laplace"``
    The thickness of Jones et al. (Human Brain Mapping 11, 2000), used for the corpus
    callosum by CCSegThickness (Adamson et al. 2011): Laplace's equation is solved inside
    the outline with ``u = 0`` on the boundary on one side of the two axis ends and
    ``u = 1`` on the other; the thickness at a station is the length of the streamline of
    ``grad u`` through it, from one side to the other. The equation is discretised by the
    5-point stencil on a square grid of spacing :data:`LAPLACE_STEP` pixels (Dirichlet
    values on the two rings of grid nodes just outside the outline, by their nearer side), solved
    directly (SciPy's sparse LU); the streamlines are traced both ways from the station
    with midpoint (RK2) steps of half a grid spacing along the bilinearly interpolated
    unit gradient, and the last step is cut at its exact crossing with the outline.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi
from scipy import sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from .geometry import FoldError, line_crossings, points_in_polygon, polygon_perimeter

__all__ = ["LAPLACE_STEP", "MAX_LAPLACE_NODES", "THICKNESS_METHODS", "laplace_thickness", "medial_thickness"]

#: The two thickness methods.
THICKNESS_METHODS = ("medial", "laplace")
#: Grid spacing of the Laplace solve, in pixels of the input.
LAPLACE_STEP = 0.25
#: Largest number of grid nodes inside the outline that the Laplace solve accepts.
MAX_LAPLACE_NODES = 2_000_000


def medial_thickness(points, normals, outline, tip):
    """Chord lengths through ``points`` along ``normals``, between the outline crossings either side.

    Each half of a chord ends where it first crosses the outline, which must be on its own side: the outline from
    ``outline[0]`` to ``outline[tip]`` on one side of the axis, the rest on the other (the side of each half is the
    one most halves reach). Where a half first crosses the other side instead (its normal has slipped past the
    inner corner of a bend tighter than the half-thickness), it is measured to the nearest point of its own side.

    Parameters
    ----------
    points, normals : (K, 2) float, mm
        Stations on the medial axis and the unit normals there.
    outline : (P, 2) float, mm
        The closed outline, with the axis ends at ``outline[0]`` and ``outline[tip]``.
    tip : int

    Returns
    -------
    thickness : (K,) float, mm
    ends : (K, 2, 2) float, mm
        The chord's two ends (the ``-normal`` side first).
    repaired : int
        How many halves were measured to the nearest point of their side.

    Raises
    ------
    ValueError
        If a station lies outside the outline (a folded mesh).
    """
    lam = line_crossings(points, normals, outline)
    n_pos = np.sum(np.isfinite(lam) & (lam > 0.0), axis=1)
    outside = np.nonzero(n_pos % 2 == 0)[0]
    if outside.size:
        k = int(outside[0])
        raise FoldError(f"thickness station {k + 1} (at {(k + 0.5) / len(points):.1%} of the axis) lies outside "
                         "the outline, so the mesh folds there; refit, or measure the mask instead "
                         "(jm.rasterize(mesh, shape))")
    side = (np.arange(len(outline)) >= tip).astype(np.int64)  # the side of each edge
    sides = (outline[: tip + 1], np.concatenate([outline[tip:], outline[:1]]))
    pos = np.where(lam > 0.0, lam, np.inf)
    neg = np.where(lam <= 0.0, -lam, np.inf)
    i_hi, i_lo = np.argmin(pos, axis=1), np.argmin(neg, axis=1)
    rows = np.arange(len(points))
    hi, lo = pos[rows, i_hi], -neg[rows, i_lo]
    ends = np.stack([points + lo[:, None] * normals, points + hi[:, None] * normals], axis=1)
    s_hi, s_lo = side[i_hi], side[i_lo]
    own_hi = int(np.round(np.mean(s_hi)))  # the side most +normal halves reach
    repaired = 0
    for half, s_half, own in ((1, s_hi, own_hi), (0, s_lo, 1 - own_hi)):
        bad = np.nonzero(s_half != own)[0]
        for k in bad:
            foot = _nearest(sides[own], points[k])
            ends[k, half] = foot
            repaired += 1
    length = np.linalg.norm(ends[:, 1] - points, axis=1) + np.linalg.norm(points - ends[:, 0], axis=1)
    return length, ends, repaired


def _nearest(line, p):
    """The nearest point to ``p`` on the polyline ``line`` (Q, 2)."""
    a, b = line[:-1], line[1:]
    e = b - a
    t = np.clip(np.sum((p - a) * e, axis=1) / np.maximum(np.sum(e * e, axis=1), 1e-300), 0.0, 1.0)
    q = a + t[:, None] * e
    return q[int(np.argmin(np.sum((q - p) ** 2, axis=1)))]


def _densify(line, spacing):
    """The polyline (Q, 2) resampled at most ``spacing`` apart (its vertices kept)."""
    out = [line[:1]]
    for a, b in zip(line[:-1], line[1:]):
        k = max(int(np.ceil(np.linalg.norm(b - a) / spacing)), 1)
        out.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    return np.concatenate(out)


def _grid(outline, step):
    lo = outline.min(axis=0) - 3.5 * step
    hi = outline.max(axis=0) + 3.5 * step
    nx = int(np.ceil((hi[0] - lo[0]) / step)) + 1
    ny = int(np.ceil((hi[1] - lo[1]) / step)) + 1
    return lo, nx, ny


def _solve(outline, tip, step):
    """u (ny, nx) on the grid (nan beyond two nodes outside) and the grid origin."""
    lo, nx, ny = _grid(outline, step)
    gx = lo[0] + step * np.arange(nx)
    gy = lo[1] + step * np.arange(ny)
    xx, yy = np.meshgrid(gx, gy)
    nodes = np.stack([xx.ravel(), yy.ravel()], axis=1)
    inside = points_in_polygon(nodes, outline).reshape(ny, nx)
    n_in = int(inside.sum())
    if n_in > MAX_LAPLACE_NODES:
        raise ValueError(f"the Laplace grid would have {n_in} nodes (more than {MAX_LAPLACE_NODES}); pass a larger "
                         "laplace_step or use thickness='medial'")
    if n_in < 4:
        raise ValueError("the outline is too small for the Laplace grid; pass a smaller laplace_step")
    ring = ndi.binary_dilation(inside, np.ones((3, 3), bool), iterations=2) & ~inside
    # each ring node takes the value of its nearer side, found among the sides' points every half grid step
    side_a = _densify(outline[: tip + 1], 0.5 * step)
    side_b = _densify(np.concatenate([outline[tip:], outline[:1]]), 0.5 * step)
    tree = cKDTree(np.concatenate([side_a, side_b]))
    _, nearest = tree.query(nodes[ring.ravel()])
    value = (nearest >= len(side_a)).astype(np.float64)
    u = np.full((ny, nx), np.nan)
    u[ring] = value
    index = -np.ones((ny, nx), np.int64)
    index[inside] = np.arange(n_in)
    ii, jj = np.nonzero(inside)
    rows, cols, rhs = [np.arange(n_in)], [np.arange(n_in)], np.zeros(n_in)
    vals = [np.full(n_in, 4.0)]
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        ni, nj = ii + di, jj + dj
        nb = index[ni, nj]
        inner = nb >= 0
        rows.append(np.nonzero(inner)[0])
        cols.append(nb[inner])
        vals.append(-np.ones(int(inner.sum())))
        rhs[~inner] += u[ni[~inner], nj[~inner]]
    a = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_in, n_in))
    u[inside] = spsolve(a, rhs)
    return u, lo


def _bilinear(field, lo, step, p):
    """Bilinear interpolation of ``field`` (ny, nx, C) at points p (K, 2); nan where a corner is nan."""
    fx = (p[:, 0] - lo[0]) / step
    fy = (p[:, 1] - lo[1]) / step
    j = np.clip(np.floor(fx).astype(np.int64), 0, field.shape[1] - 2)
    i = np.clip(np.floor(fy).astype(np.int64), 0, field.shape[0] - 2)
    tx, ty = (fx - j)[:, None], (fy - i)[:, None]
    return ((1 - ty) * ((1 - tx) * field[i, j] + tx * field[i, j + 1])
            + ty * ((1 - tx) * field[i + 1, j] + tx * field[i + 1, j + 1]))


def _trace(points, sign, grad, lo, step, outline, max_len):
    """Streamline lengths (K,) and paths from ``points`` along ``sign * grad u`` to the outline."""
    h = 0.5 * step
    p = points.copy()
    length = np.zeros(len(p))
    active = np.ones(len(p), bool)
    paths = [p.copy()]

    def direction(q):
        g = sign * _bilinear(grad, lo, step, q)
        n = np.linalg.norm(g, axis=1, keepdims=True)
        return np.where(n > 1e-12, g / np.where(n > 1e-12, n, 1.0), np.nan)

    for _ in range(int(np.ceil(max_len / h)) + 1):
        if not active.any():
            break
        k = np.nonzero(active)[0]
        q = p[k]
        d1 = direction(q)
        d2 = direction(q + 0.5 * h * d1)
        bad = ~np.all(np.isfinite(d2), axis=1)
        if bad.any():
            raise ValueError(f"a Laplace streamline stalled at station {int(k[bad][0]) + 1} (a flat or undefined "
                             "gradient); use thickness='medial' or a smaller laplace_step")
        nxt = q + h * d2
        out = ~points_in_polygon(nxt, outline)
        if out.any():
            ko = k[out]
            lam = line_crossings(q[out], d2[out], outline)
            lam = np.where(lam > 0.0, lam, np.nan)
            cut = np.nanmin(np.where(np.isfinite(lam), lam, np.inf), axis=1)
            cut = np.where(np.isfinite(cut), np.minimum(cut, h), h)
            p[ko] = q[out] + cut[:, None] * d2[out]
            length[ko] += cut
            active[ko] = False
        kin = k[~out]
        p[kin] = nxt[~out]
        length[kin] += h
        paths.append(p.copy())
    if active.any():
        k = int(np.nonzero(active)[0][0])
        raise ValueError(f"the Laplace streamline of station {k + 1} did not reach the outline within {max_len:.3g} "
                         "mm; use thickness='medial'")
    return length, np.stack(paths, axis=1)


def laplace_thickness(points, outline, tip, *, step):
    """Laplace-streamline thickness (Jones et al. 2000) at ``points`` (see the module text).

    Parameters
    ----------
    points : (K, 2) float, mm
        Stations inside the outline.
    outline : (P, 2) float, mm
        The closed outline; ``outline[0]`` and ``outline[tip]`` are the two axis ends, which split it into the
        ``u = 0`` side (``outline[0..tip]``) and the ``u = 1`` side.
    tip : int
        Index of the second axis end in ``outline``.
    step : float
        Grid spacing, mm.

    Returns
    -------
    thickness : (K,) float, mm
    streamlines : list of K (L_k, 2) float arrays, mm
        Each streamline from its ``u = 0`` end to its ``u = 1`` end.
    """
    u, lo = _solve(outline, tip, step)
    far = np.isnan(u)  # beyond the Dirichlet ring: the nearest ring value, so that the gradient is defined
    u = u[tuple(ndi.distance_transform_edt(far, return_distances=False, return_indices=True))]
    gy, gx = np.gradient(u, step)
    grad = np.stack([gx, gy], axis=-1)
    max_len = polygon_perimeter(outline)
    fwd, pf = _trace(points, 1.0, grad, lo, step, outline, max_len)
    bwd, pb = _trace(points, -1.0, grad, lo, step, outline, max_len)
    lines = []
    for k in range(len(points)):
        a = pb[k][::-1]
        b = pf[k][1:]
        line = np.concatenate([a, b])
        keep = np.concatenate([[True], np.any(np.diff(line, axis=0) != 0.0, axis=1)])
        lines.append(line[keep])
    return fwd + bwd, lines
