"""The mesh built from a mask (paper sec. 4, Fig. 16e-f): medial samples, boundary nodes on the normals,
the fixed template connectivity of Fig. 9.

:func:`mesh_from_mask` is the whole pipeline; the steps and the node-ordering convention are in
:mod:`jaxmesh.meshing`.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ..geometry import arclength, cross2, dedupe, interp_path, left_normal, ray_segment_hits, unit
from ..mesh import Mesh
from ..templates import DEFAULT_KD, DEFAULT_KS, DEFAULT_MASS, check_n_medial, from_medial
from .medial import POLY_SIGN, MaskGeometry, choose_start, mask_geometry
from .sampling import SAMPLING_METHODS, sample_positions

__all__ = ["FALLBACK_WARNING", "MeshingInfo", "mesh_from_mask"]

#: What :func:`mesh_from_mask` warns (and :func:`jaxmesh.segment` records in ``info.warnings``) when a mask
#: has no elongated part and its medial axis falls back to the principal axis.
FALLBACK_WARNING = ("mask has no elongated part (its skeleton has no usable length, as for a disc or a square): "
                    "the medial axis is its principal axis, a straight line through its centre; check that the "
                    "mask is the object (MeshingInfo.geometry.fallback)")

MIN_GAP = 0.1  # px, smallest spacing kept between boundary nodes along the contour


def _chain_position(chain_s, seg, u):
    return chain_s[seg] + u * (chain_s[seg + 1] - chain_s[seg])


# ---------------------------------------------------------------------------------------------
# boundary nodes
# ---------------------------------------------------------------------------------------------
def _split_contour(contour, tips):
    """Left and right chains (tip0 -> tip1) of the oriented closed contour, each (K, 2)."""
    pts = contour[:-1]
    n = len(pts)

    def locate(p):
        a, b = pts, np.roll(pts, -1, axis=0)
        e = b - a
        ee = np.maximum(np.sum(e * e, axis=1), 1e-18)
        u = np.clip(np.sum((p - a) * e, axis=1) / ee, 0.0, 1.0)
        d = np.sum((a + u[:, None] * e - p) ** 2, axis=1)
        k = int(np.argmin(d))
        return k, float(u[k])

    k0, u0 = locate(tips[0])
    k1, u1 = locate(tips[1])
    pos0, pos1 = k0 + u0, k1 + u1
    # walk forward from tip0 to tip1 (left chain), then from tip1 to tip0 (right chain, reversed)
    def walk(pa, pb, start_pt, end_pt):
        ka = int(np.floor(pa))
        kb = int(np.floor(pb))
        if pb <= pa:
            kb += n
        idx = [(j % n) for j in range(ka + 1, kb + 1)]
        return dedupe(np.concatenate([start_pt[None], pts[idx], end_pt[None]]))

    left = walk(pos0, pos1, tips[0], tips[1])
    right = walk(pos1, pos0, tips[1], tips[0])[::-1].copy()
    return left, right


def _boundary_nodes(chain, origins, directions, area_sign):
    """Boundary node on ``chain`` for each normal ray; returns (nodes, positions, n_repaired)."""
    s_chain = arclength(chain)
    a, b = chain[:-1], chain[1:]
    pos = np.empty(len(origins))
    s, u, hit, sgn = ray_segment_hits(origins, directions, a, b)  # every ray at once, (R, S)
    out = hit & (sgn * area_sign < 0)
    # the nearest exit through the chain, else the nearest crossing of any direction
    pick = np.where(np.where(out.any(axis=1)[:, None], out, hit), s, np.inf)
    first = np.argmin(pick, axis=1)
    for k, (o, d) in enumerate(zip(origins, directions)):
        if hit[k].any():
            j = first[k]
            pos[k] = _chain_position(s_chain, j, u[k, j])
        else:  # no crossing: the chain vertex closest to the normal line, on the ray's side
            rel = chain - o
            along = rel @ d
            perp = np.abs(cross2(rel, d[None, :]))
            j = int(np.argmin(np.where(along > 0, perp, np.inf))) if (along > 0).any() else int(np.argmin(perp))
            pos[k] = s_chain[j]
    total = s_chain[-1]
    gap = min(MIN_GAP, total / (4.0 * (len(pos) + 1)))
    fixed = _isotonic(pos)
    fixed = np.clip(fixed, gap, total - gap)
    for k in range(len(fixed)):  # strictly increasing, away from both tips
        lo = gap * (k + 1)
        fixed[k] = max(fixed[k], lo if k == 0 else fixed[k - 1] + gap)
    for k in range(len(fixed) - 1, -1, -1):
        hi = total - gap if k == len(fixed) - 1 else fixed[k + 1] - gap
        fixed[k] = min(fixed[k], hi)
    repaired = int(np.sum(np.abs(fixed - pos) > 1e-9))
    return interp_path(chain, s_chain, fixed), fixed, repaired


def _isotonic(y):
    """Non-decreasing least-squares fit to y (pool adjacent violators)."""
    vals, wts, lens = [], [], []
    for v in y:
        vals.append(float(v))
        wts.append(1.0)
        lens.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            w = wts[-2] + wts[-1]
            v2 = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / w
            n2 = lens[-2] + lens[-1]
            del vals[-1], wts[-1], lens[-1]
            vals[-1], wts[-1], lens[-1] = v2, w, n2
    return np.repeat(vals, lens)


@dataclasses.dataclass(frozen=True)
class MeshingInfo:
    """What :func:`mesh_from_mask` did.

    Attributes
    ----------
    geometry : MaskGeometry
        Boundary, skeleton, pruned skeleton and medial path (Fig. 16b-d).
    arc : (M,) float
        Arc positions of the medial samples along ``geometry.medial_path``, pixels.
    sampling : str
        The sampling method used.
    pinned : (J,) float
        Arc positions that the method pinned (both tips; plus the critical
        points or Douglas-Peucker vertices); each is one of ``arc``.
    repaired : int
        Number of boundary nodes moved to keep the nodes in order along the boundary.
    """

    geometry: MaskGeometry
    arc: np.ndarray
    sampling: str
    pinned: np.ndarray
    repaired: int


def mesh_from_mask(
    mask,
    n_medial: int = 30,
    sampling: str = "uniform",
    *,
    start="max_col",
    threshold=None,
    structure="full",
    ks=DEFAULT_KS,
    kd=DEFAULT_KD,
    mass=DEFAULT_MASS,
    dtype=None,
    return_info: bool = False,
):
    """Build a medial spring-mass mesh from a segmented mask (paper sec. 4, Fig. 16).

    See the module docstring for the pipeline and the node-ordering convention.
    Runs in numpy / scikit-image / OpenCV, outside jit.

    Parameters
    ----------
    mask : (H, W) array-like
        The segmented object. Boolean masks are used as they are; numeric masks
        whose values are all in {0, 1} or {0, 255} are read as binary;
        other numeric input is thresholded at ``threshold`` (default: 0.5 for
        values up to 1, half the maximum otherwise) with a warning.
    n_medial : int
        Number of medial nodes M (>= 3); the mesh has 3M nodes. The medial axis
        must be at least ``n_medial - 1`` px long (the 2 mm/px MNI corpus
        callosum, about 35 px, meshes at n_medial = 30).
    sampling : str
        ``"uniform"``, ``"curvature"``, ``"critical"`` or ``"douglas_peucker"``
        (see the module docstring).
    start : str or (2,) float
        Which tip is ``medial[0]``: ``"max_col"`` (default; ties: smaller row),
        ``"min_col"``, ``"max_row"``, ``"min_row"``, or a ``(row, col)`` point
        (the tip nearest to it).
    threshold : float or None
        Binarization threshold for non-binary input (``mask > threshold``).
    structure, ks, kd, mass, dtype
        Passed to :func:`jaxmesh.templates.from_medial` (defaults: the full Fig. 9
        structure, ks = 10, kd = 1, mass = 1).
    return_info : bool
        Also return a :class:`MeshingInfo`.

    Returns
    -------
    Mesh, or (Mesh, MeshingInfo)
        At rest, with a Ladder layout: medial nodes ``0..M-1``, left ``M..2M-1``,
        right ``2M..3M-1``; positions in (row, col) pixels.

    Raises
    ------
    ValueError
        For an empty or all-True mask; a mask that is not 2D, holds NaN/inf or
        is not numeric; an object whose medial axis is shorter than
        ``n_medial - 1`` px ("too small"); an unknown ``sampling`` or ``start``;
        ``n_medial < 3``; or a shape for which no non-degenerate mesh exists.

    Warns
    -----
    UserWarning
        When components are dropped (the largest is kept), when a non-binary
        mask is thresholded, and when the mask has no elongated part (its medial
        axis is then its principal axis, ``MaskGeometry.fallback``).

    Examples
    --------
    >>> import numpy as np, jaxmesh as jm
    >>> rr, cc = np.mgrid[:64, :96]
    >>> mask = ((rr - 32) / 12.0) ** 2 + ((cc - 48) / 36.0) ** 2 <= 1
    >>> mesh = jm.mesh_from_mask(mask, n_medial=20)
    >>> mesh.x.shape
    (60, 2)
    """
    n = check_n_medial(n_medial)
    if sampling not in SAMPLING_METHODS:
        raise ValueError(f"sampling={sampling!r} is unknown; choose one of {SAMPLING_METHODS}")
    if isinstance(start, str) and start not in ("max_col", "min_col", "max_row", "min_row"):
        choose_start(np.zeros((2, 2)), start)  # raises the error
    geom = mask_geometry(mask, threshold=threshold, start=start)
    path = geom.medial_path
    s_path = arclength(path)
    length = s_path[-1]
    if length < n - 1:
        raise ValueError(
            f"mask is too small for n_medial={n}: its medial axis is {length:.1f} px long, shorter than "
            f"n_medial - 1 = {n - 1} px; use n_medial <= {max(int(np.floor(length)) + 1, 2)} or a larger object"
        )
    if geom.fallback:
        warnings.warn(FALLBACK_WARNING, stacklevel=2)
    arc, pins = sample_positions(path, n, sampling)
    med = interp_path(path, s_path, arc)
    med[0], med[-1] = geom.tips[0], geom.tips[1]

    # normal rays: interior samples at their own position, the ends half-way to their neighbour
    ray_s = arc.copy()
    ray_s[0] = 0.5 * (arc[0] + arc[1])
    ray_s[-1] = 0.5 * (arc[-2] + arc[-1])
    origins = interp_path(path, s_path, ray_s)
    h = float(np.clip(0.5 * np.diff(arc).min(), 0.5, 1.0))  # tangent from the chord over +-h px
    ahead = interp_path(path, s_path, np.clip(ray_s + h, 0.0, length))
    t = unit(ahead - interp_path(path, s_path, np.clip(ray_s - h, 0.0, length)))
    nrm = left_normal(t)
    left_chain, right_chain = _split_contour(geom.contour, geom.tips)
    # a chain runs tip0 -> tip1; the closed polygon tip0 -> left -> tip1 -> right reversed has sign POLY_SIGN,
    # so the left chain is traversed like the polygon and the right chain against it
    left, _, rep_l = _boundary_nodes(left_chain, origins, nrm, POLY_SIGN)
    right, _, rep_r = _boundary_nodes(right_chain, origins, -nrm, -POLY_SIGN)

    mesh = from_medial(med, left, right, structure=structure, ks=ks, kd=kd, mass=mass, dtype=dtype)
    _check_mesh(mesh)
    if return_info:
        return mesh, MeshingInfo(geom, arc, sampling, pins, rep_l + rep_r)
    return mesh


def _check_mesh(mesh: Mesh):
    x = np.asarray(mesh.x, np.float64)
    if not np.all(np.isfinite(x)):  # pragma: no cover - guarded by construction
        raise ValueError("meshing produced non-finite node positions; check the mask")
    sp = np.asarray(mesh.springs)
    lengths = np.sqrt(np.sum((x[sp[:, 0]] - x[sp[:, 1]]) ** 2, axis=1))
    if lengths.min() <= 1e-6:
        k = int(np.argmin(lengths))
        raise ValueError(
            f"meshing produced a degenerate spring ({sp[k, 0]}-{sp[k, 1]}, length {lengths[k]:.2g} px) for this "
            "shape; use a smaller n_medial or smooth the mask"
        )

