"""Mesh generation from segmented masks, and rasterization back to masks (paper sec. 4, Fig. 16).

:func:`mesh_from_mask` follows the pipeline of paper section 4 and Fig. 16:

1. **Clean-up.** The mask is binarized (non-binary input is thresholded, with a
   warning), its largest 4-connected component is kept (a warning names how
   many were dropped) and its holes are filled: the mesh describes the outer
   boundary of a simply connected object.
2. **Boundary** (Fig. 16b). The spatially ordered boundary is the 0.5
   iso-contour of the zero-padded mask (``skimage.measure.find_contours``): it
   runs half-way between inside and outside pixel centres, so a 3 px thick
   object is 3 px thick, and an object touching the image border is closed
   along the border's outer pixel edge.
3. **Skeleton** (Fig. 16c). ``skimage.morphology.skeletonize``.
4. **Pruned skeleton / medial axis** (Fig. 16d). The skeleton pixels form a
   graph (m-adjacency: 4-neighbours, plus diagonal neighbours that share no
   4-neighbour in the skeleton; edge lengths 1 and sqrt 2). Spurs are removed
   (end branches shorter than 1.5 times the distance to the background at
   their junction, repeated until none is left) and the longest path is kept:
   the shortest path between the two mutually farthest pixels (double-sweep
   Dijkstra). A skeleton with loops is cut at its loops (holes are filled
   first, so loops can only be small digital ones, but the path search does
   not rely on that). Near each end a skeleton may still bend into a corner
   of the object's tip, so the path is cut at its innermost point (within its
   first half) whose maximal inscribed disc still contains the end pixel. The
   path is smoothed (Gaussian, sigma half the median half-width, at least
   1 px) and **extended to the object's tips** along its end tangents: both
   end medial nodes lie on the 0.5 iso-contour. A blob whose skeleton has no
   usable length (a disc) gets a straight medial axis along its principal
   axis through its centroid.
5. **Sampling.** ``n_medial`` points are sampled on the medial path, always
   including both tips, by one of four methods (``sampling=``):

   ``"uniform"``
       equal arc length;
   ``"curvature"``
       non-uniform: the sample density is proportional to
       ``1/2 + 1/2 |kappa(s)| / mean |kappa|`` (the curvature smoothed over
       about one sample spacing), so high-curvature parts get up to many
       times more samples and straight parts at least half the mean density;
   ``"critical"``
       critical-point detection: the local maxima of the smoothed ``|kappa|``
       whose turning angle over one sample spacing on each side exceeds
       ``CRITICAL_ANGLE`` are pinned as samples (highest curvature first, at
       most ``n_medial // 2``, at least one uniform spacing apart), and the
       other samples are spread uniformly between them;
   ``"douglas_peucker"``
       line-segment fitting: the vertices of the Douglas-Peucker
       simplification of the medial path (``cv2.approxPolyDP``, tolerance
       ``DP_TOLERANCE`` px, raised until there are at most ``n_medial // 2``
       vertices) are pinned, and the other samples are spread uniformly along
       the segments.

   In the pinned methods the remaining samples go to the segments between
   pinned points in proportion to their lengths (largest remainder).
6. **Boundary nodes** (Fig. 16e). For each medial sample the boundary node on
   each side is where the line normal to the medial axis first leaves the
   object on that side (a point of the 0.5 iso-contour, so it is on the line
   and on the boundary). The end medial nodes are the tips; their left/right
   nodes are taken on the normal half-way between the tip and the next medial
   sample, so that no thickness spring has zero length. Where normals of
   neighbouring samples cross before reaching the boundary (the inner side of
   a tight bend), the nodes are kept in order along the boundary (isotonic
   repair of their contour positions, at least ``0.1`` px apart); the number
   of repaired nodes is reported in :class:`MeshingInfo`.
7. **Topology** (Fig. 16e-f). The mesh is built by :func:`jaxmesh.from_medial`:
   the fixed template connectivity of paper Fig. 9 (stretch, bend, thickness
   left/right, boundary, shear), the same for every mask with the same
   ``n_medial``, so meshes from different masks correspond node for node.

Node ordering convention
------------------------
Nodes are ``medial (0..M-1), left (M..2M-1), right (2M..3M-1)``, each ordered
along the medial axis from ``medial[0]`` to ``medial[-1]``. Walking along the
medial axis with unit tangent ``t = (t_row, t_col)``, left is always
``n = (-t_col, t_row)``. ``medial[0]`` is, by default (``start="max_col"``),
the tip with the larger column (ties: the smaller row). For the corpus callosum
shown as ``np.rot90`` of a sagittal slice (anterior at higher col) this puts
``medial[0]`` at the genu end (the rostrum tip) and the axis runs to the
splenium; left is then the inferior side. ``start`` overrides the rule (see
:func:`mesh_from_mask`).

Coordinates are ``(row, col)`` pixels throughout; OpenCV's ``(x, y) = (col,
row)`` is converted inside this module only. Nothing here is jitted: the work
is data-dependent and runs in numpy, scikit-image, SciPy and OpenCV, and the
output (a :class:`~jaxmesh.mesh.Mesh` of fixed size for a given ``n_medial``)
is what jitted code sees.
"""

from __future__ import annotations

import dataclasses
import warnings

import cv2
import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from skimage.measure import find_contours
from skimage.morphology import skeletonize

from .mesh import Mesh
from .templates import DEFAULT_KD, DEFAULT_KS, DEFAULT_MASS, from_medial

__all__ = [
    "CRITICAL_ANGLE",
    "DP_TOLERANCE",
    "SAMPLING_METHODS",
    "MaskGeometry",
    "MeshingInfo",
    "dice",
    "mask_geometry",
    "mesh_from_mask",
    "rasterize",
]

#: The four medial sampling methods of paper sec. 4.
SAMPLING_METHODS = ("uniform", "curvature", "critical", "douglas_peucker")

#: Smallest turning angle (radians) over one sample spacing on each side for a
#: curvature maximum to count as a critical point (``sampling="critical"``).
CRITICAL_ANGLE = np.deg2rad(20.0)

#: Initial Douglas-Peucker tolerance, pixels (``sampling="douglas_peucker"``).
DP_TOLERANCE = 1.0

_SPUR_RATIO = 1.5  # spur: an end branch shorter than this times the distance-to-background at its junction
_TRIM_RATIO = 1.0  # fork trimming: cut the ends whose end pixel lies within ratio x the maximal disc
_SMOOTH = 0.5  # medial path smoothing sigma, as a fraction of the median half-width (at least 1 px)
_DENSE_STEP = 0.25  # px, resampling step of the dense medial path
_MIN_GAP = 0.1  # px, smallest spacing kept between boundary nodes along the contour
# shoelace sign, in (row, col), of the boundary polygon medial[0], left..., medial[-1], right reversed
# (for a ribbon along +col the left side is at smaller row, and this polygon has negative area)
_POLY_SIGN = -1.0


# ---------------------------------------------------------------------------------------------
# small geometry helpers (numpy, (row, col))
# ---------------------------------------------------------------------------------------------
def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _signed_area(poly):
    """Shoelace area of a closed (first == last) polyline in (row, col) coordinates."""
    return 0.5 * float(np.sum(_cross(poly[:-1], poly[1:])))


def _arclength(path):
    seg = np.sqrt(np.sum(np.diff(path, axis=0) ** 2, axis=1))
    return np.concatenate([[0.0], np.cumsum(seg)])


def _dedupe(path, eps=1e-9):
    keep = np.concatenate([[True], np.sum(np.diff(path, axis=0) ** 2, axis=1) > eps**2])
    return path[keep]


def _interp(path, s_path, s):
    return np.stack([np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])], axis=-1)


def _resample(path, step):
    path = _dedupe(path)
    s = _arclength(path)
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    return _interp(path, s, np.linspace(0.0, s[-1], n))


def _left_normal(t):
    """Left normal n = (-t_col, t_row) of unit tangents t, (..., 2) (row, col)."""
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


def _unit(v):
    nrm = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    return v / np.where(nrm > 0, nrm, 1.0)


def _ray_hits(origin, direction, a, b):
    """Intersections of the ray ``origin + s * direction`` (s > 0) with segments a->b.

    Returns (s, u, seg_index, exits) for every hit; ``u`` in [0, 1] is the
    position on the segment, ``exits`` is the sign of cross(edge, direction).
    """
    e = b - a
    denom = _cross(direction[None, :], e)
    ok = np.abs(denom) > 1e-12
    rel = a - origin[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(ok, _cross(rel, e) / np.where(ok, denom, 1.0), -1.0)
        u = np.where(ok, _cross(rel, direction[None, :]) / np.where(ok, denom, 1.0), -1.0)
    hit = ok & (s > 1e-9) & (u >= 0.0) & (u <= 1.0)
    idx = np.nonzero(hit)[0]
    return s[idx], u[idx], idx, np.sign(_cross(e[idx], direction[None, :]))


def _first_exit(origin, direction, poly, area_sign):
    """First point where the ray leaves the closed (row, col) polygon ``poly`` (first == last).

    ``area_sign`` is the sign of the polygon's shoelace area: the ray leaves
    through an edge e when ``cross(e, d) * area_sign < 0``. Returns (point,
    segment index, u) or None.
    """
    s, u, idx, sgn = _ray_hits(origin, direction, poly[:-1], poly[1:])
    out = sgn * area_sign < 0
    if not out.any():
        return None
    k = np.argmin(np.where(out, s, np.inf))
    return origin + s[k] * direction, int(idx[k]), float(u[k])


def _chain_position(chain_s, seg, u):
    return chain_s[seg] + u * (chain_s[seg + 1] - chain_s[seg])


# ---------------------------------------------------------------------------------------------
# input clean-up
# ---------------------------------------------------------------------------------------------
def _binarize(mask, threshold):
    arr = np.asarray(mask)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"mask has dtype {arr.dtype}; pass a 2D boolean or numeric array")
    if arr.ndim != 2:
        raise ValueError(f"mask has shape {arr.shape}; pass a 2D (rows, cols) array (one slice, one channel)")
    if arr.size == 0 or min(arr.shape) < 1:
        raise ValueError(f"mask has shape {arr.shape}; it must have at least one row and one column")
    if arr.dtype == bool:
        return arr.copy()
    if np.iscomplexobj(arr):
        raise ValueError("mask is complex; pass a real boolean or numeric array")
    a = arr.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError("mask contains NaN or inf; replace them (e.g. np.nan_to_num) before meshing")
    values = np.unique(a)
    if threshold is None:
        if values.size <= 2 and np.all(np.isin(values, (0.0, 1.0, 255.0))):
            return a > 0
        top = float(values.max())
        threshold = 0.5 if top <= 1.0 else 0.5 * top
        warnings.warn(
            f"mask is not binary ({values.size} distinct values in [{values.min():g}, {top:g}]); "
            f"thresholding it at {threshold:g} (pass threshold= to choose, or a boolean mask)",
            stacklevel=3,
        )
    elif not np.isfinite(threshold):
        raise ValueError(f"threshold={threshold!r} must be a finite number")
    return a > float(threshold)


def _clean(binary):
    """Largest 4-connected component (warning if others are dropped), holes filled."""
    if not binary.any():
        raise ValueError("mask is empty (no foreground pixel); pass a mask with the object set to True")
    if binary.all():
        raise ValueError(
            f"mask is all True ({binary.shape[0]}x{binary.shape[1]}); the object needs background around it"
        )
    lab, n = ndi.label(binary)
    if n > 1:
        sizes = np.bincount(lab.ravel())[1:]
        keep = int(np.argmax(sizes)) + 1
        warnings.warn(
            f"mask has {n} connected components; keeping the largest ({int(sizes[keep - 1])} px) and dropping "
            f"{n - 1} smaller one(s) ({int(sizes.sum() - sizes[keep - 1])} px)",
            stacklevel=3,
        )
        binary = lab == keep
    return ndi.binary_fill_holes(binary)


# ---------------------------------------------------------------------------------------------
# geometry of a mask: boundary, skeleton, medial path
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class MaskGeometry:
    """Intermediate results of the meshing pipeline (paper Fig. 16b-d).

    Attributes
    ----------
    mask : (H, W) bool
        The cleaned mask that was meshed (largest component, holes filled).
    contour : (P, 2) float, (row, col) pixels
        Closed 0.5 iso-contour (first point == last point), oriented like the
        mesh's boundary polygon: from ``tips[0]`` forward along the left side.
    skeleton : (H, W) bool
        The skeleton of ``mask``.
    pruned : (H, W) bool
        The pixels of the longest skeleton path (spurs removed).
    skeleton_path : (K, 2) float, (row, col) pixels
        The pruned skeleton's pixel centres, in order from ``tips[0]`` to ``tips[1]``.
    medial_path : (Q, 2) float, (row, col) pixels
        The smoothed medial path extended to the tips, resampled every 0.25 px.
    tips : (2, 2) float, (row, col) pixels
        ``medial_path[0]`` and ``medial_path[-1]``, both on ``contour``.
    fallback : bool
        True when the skeleton had no usable length and the principal axis was used.
    """

    mask: np.ndarray
    contour: np.ndarray
    skeleton: np.ndarray
    pruned: np.ndarray
    skeleton_path: np.ndarray
    medial_path: np.ndarray
    tips: np.ndarray
    fallback: bool

    @property
    def length(self) -> float:
        """Arc length of the medial path, pixels."""
        return float(_arclength(self.medial_path)[-1])


_OFFSETS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _skeleton_graph(skel):
    """Skeleton pixels (K, 2) and their neighbour lists under m-adjacency.

    4-neighbours are always joined; diagonal neighbours only when no shared
    4-neighbour is a skeleton pixel, so the staircases of an 8-connected
    skeleton do not form spurious triangles (and junctions are real).
    """
    pts = np.argwhere(skel)
    index = -np.ones((skel.shape[0] + 2, skel.shape[1] + 2), np.int64)
    index[pts[:, 0] + 1, pts[:, 1] + 1] = np.arange(len(pts))
    on = index >= 0
    nbrs = [[] for _ in range(len(pts))]
    wts = [[] for _ in range(len(pts))]
    for dr, dc in _OFFSETS:
        r, c = pts[:, 0] + 1 + dr, pts[:, 1] + 1 + dc
        nb = index[r, c]
        ok = nb >= 0
        if dr and dc:
            ok &= ~on[pts[:, 0] + 1 + dr, pts[:, 1] + 1] & ~on[pts[:, 0] + 1, pts[:, 1] + 1 + dc]
        for i in np.nonzero(ok)[0]:
            nbrs[i].append(int(nb[i]))
            wts[i].append(float(np.hypot(dr, dc)))
    return pts, nbrs, wts


def _prune_spurs(pts, nbrs, wts, dist):
    """Alive flags after removing spurs: end branches shorter than _SPUR_RATIO x the radius at their junction."""
    alive = np.ones(len(pts), bool)
    radius = dist[pts[:, 0], pts[:, 1]] if len(pts) else np.zeros(0)
    for _ in range(100):
        deg = np.array([sum(alive[j] for j in nb) for nb in nbrs]) * alive
        remove = []
        for e in np.nonzero(deg == 1)[0]:
            branch, prev = [int(e)], int(e)
            cur = next(j for j in nbrs[e] if alive[j])
            length = wts[e][nbrs[e].index(cur)]
            steps = 0
            while deg[cur] == 2 and steps < len(pts):
                nxt = next(j for j in nbrs[cur] if alive[j] and j != prev)
                length += wts[cur][nbrs[cur].index(nxt)]
                branch.append(cur)
                prev, cur = cur, nxt
                steps += 1
            if deg[cur] >= 3 and length < _SPUR_RATIO * radius[cur]:
                remove.extend(branch)
        if not remove:
            break
        alive[np.asarray(remove)] = False
    return alive


def _longest_path(pts, nbrs, wts, alive):
    """Indices of the shortest path between the two mutually farthest alive pixels (double sweep)."""
    idx = np.nonzero(alive)[0]
    if len(idx) == 1:
        return idx
    local = -np.ones(len(pts), np.int64)
    local[idx] = np.arange(len(idx))
    rows, cols, w = [], [], []
    for i in idx:
        for j, wt in zip(nbrs[i], wts[i]):
            if alive[j]:
                rows.append(local[i])
                cols.append(local[j])
                w.append(wt)
    graph = coo_matrix((w, (rows, cols)), shape=(len(idx), len(idx))).tocsr()
    ncomp, labels = connected_components(graph, directed=False)
    start = 0
    if ncomp > 1:  # a (rarely) disconnected skeleton: work in its largest piece
        start = int(np.nonzero(labels == np.argmax(np.bincount(labels)))[0][0])
    d0 = dijkstra(graph, directed=False, indices=start)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1.0)))
    da, pred = dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1.0)))
    order = [b]
    while order[-1] != a:
        order.append(int(pred[order[-1]]))
    return idx[np.array(order[::-1])]


def _trim_fork(path, dist):
    """Number of points to cut from ``path[0]``'s end: the innermost point (in the first half)
    whose maximal disc, enlarged by ``_TRIM_RATIO``, still contains the end pixel."""
    e = path[0].astype(np.float64)
    half = max(len(path) // 2, 1)
    p = path[:half].astype(np.float64)
    d = dist[path[:half, 0], path[:half, 1]]
    inside = np.sqrt(np.sum((p - e) ** 2, axis=1)) <= _TRIM_RATIO * d
    return int(np.nonzero(inside)[0].max())


def _end_tangent(path, length):
    """Unit tangent leaving ``path[-1]``, from the chord over the last ``length`` px."""
    s = _arclength(path)
    k = int(np.searchsorted(s, s[-1] - length, side="right")) - 1
    k = min(max(k, 0), len(path) - 2)
    return _unit(path[-1] - path[k])


def _principal_axis(mask):
    pts = np.argwhere(mask).astype(np.float64)
    c = pts.mean(axis=0)
    if len(pts) < 2:
        return c, np.array([0.0, 1.0])
    w, v = np.linalg.eigh(np.cov((pts - c).T))
    axis = v[:, int(np.argmax(w))]
    if w.max() - w.min() <= 1e-9 * max(w.max(), 1.0):  # isotropic: lay the axis along +col
        axis = np.array([0.0, 1.0])
    return c, axis


def _orient_contour(contour, sign):
    """Closed contour with shoelace-area sign ``sign`` (+1 or -1)."""
    return contour if np.sign(_signed_area(contour)) == sign else contour[::-1].copy()


def _choose_start(tips, start):
    """True if the path must be reversed so that medial[0] follows the ``start`` rule."""
    t0, t1 = tips
    if start is None or (isinstance(start, str) and start == "max_col"):
        key0, key1 = (t0[1], -t0[0]), (t1[1], -t1[0])
        return key1 > key0
    if isinstance(start, str):
        rules = {"min_col": (1, -1), "max_row": (0, 1), "min_row": (0, -1)}
        if start not in rules:
            raise ValueError(
                f"start={start!r} is unknown; use 'max_col', 'min_col', 'max_row', 'min_row' or a (row, col) point"
            )
        axis, sgn = rules[start]
        return sgn * t1[axis] > sgn * t0[axis]
    p = np.asarray(start, np.float64)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"start={start!r} must be a rule name or a finite (row, col) point")
    return np.sum((t1 - p) ** 2) < np.sum((t0 - p) ** 2)


def mask_geometry(mask, *, threshold=None, start="max_col") -> MaskGeometry:
    """Boundary, skeleton, pruned skeleton and extended medial path of a mask (paper Fig. 16b-d).

    Parameters
    ----------
    mask : (H, W) array-like
        Boolean or numeric mask (see :func:`mesh_from_mask` for non-binary input).
    threshold, start
        As in :func:`mesh_from_mask`.

    Returns
    -------
    MaskGeometry
    """
    binary = _clean(_binarize(mask, threshold))
    padded = np.pad(binary, 1)
    dist = ndi.distance_transform_edt(padded)[1:-1, 1:-1]
    contours = find_contours(padded.astype(np.float64), 0.5)
    contour = max(contours, key=len) - 1.0
    if not np.allclose(contour[0], contour[-1]):
        contour = np.concatenate([contour, contour[:1]])
    contour = _dedupe(contour)
    if len(contour) < 4:  # pragma: no cover - a 4-connected component always has a closed contour
        raise ValueError("mask boundary is degenerate; pass a larger object")
    area_sign = np.sign(_signed_area(contour))

    skel = skeletonize(binary)
    if not skel.any():
        skel = np.zeros_like(binary)
        r, c = np.unravel_index(np.argmax(dist), dist.shape)
        skel[r, c] = True
    pts, nbrs, wts = _skeleton_graph(skel)
    alive = _prune_spurs(pts, nbrs, wts, dist)
    pix = pts[_longest_path(pts, nbrs, wts, alive)]
    pruned = np.zeros_like(skel)
    pruned[pix[:, 0], pix[:, 1]] = True

    # trim the end forks from both ends
    i0 = _trim_fork(pix, dist)
    i1 = len(pix) - 1 - _trim_fork(pix[::-1], dist)
    core = pix[i0 : i1 + 1].astype(np.float64) if i1 - i0 >= 1 else None
    fallback = False
    if core is not None:
        half = dist[pix[:, 0], pix[:, 1]]
        sigma = max(1.0, _SMOOTH * float(np.median(half)))
        dense = _resample(core, 0.5)
        if len(dense) >= 3:
            sig = sigma / 0.5
            dense = np.stack([ndi.gaussian_filter1d(dense[:, j], sig, mode="nearest") for j in (0, 1)], axis=1)
        dense = _dedupe(dense)
        if len(dense) < 2 or _arclength(dense)[-1] < 1.0:
            core = None
    if core is None:
        fallback = True
        c, axis = _principal_axis(binary)
        dense = np.stack([c - 0.25 * axis, c + 0.25 * axis])
        win = 0.5
    else:
        win = max(2.0, min(float(np.median(dist[pix[:, 0], pix[:, 1]])), 0.25 * _arclength(dense)[-1]))

    ends = []
    for end, path in ((0, dense[::-1]), (1, dense)):
        t = _end_tangent(path, win) if not fallback else (axis if end == 1 else -axis)
        hit = _first_exit(path[-1], t, contour, area_sign)
        if hit is None:  # the path end lies outside (thin, curved object): nearest contour point
            k = int(np.argmin(np.sum((contour - path[-1]) ** 2, axis=1)))
            ends.append(contour[k].copy())
        else:
            ends.append(hit[0])
    medial = _dedupe(np.concatenate([ends[0][None], dense, ends[1][None]]))
    tips = np.stack([medial[0], medial[-1]])
    skel_path = pix.astype(np.float64)
    if _choose_start(tips, start):
        medial, tips, skel_path = medial[::-1].copy(), tips[::-1].copy(), skel_path[::-1].copy()
    medial = _resample(medial, _DENSE_STEP)
    medial[0], medial[-1] = tips[0], tips[1]
    # orient the contour like the boundary polygon (medial[0], left..., medial[-1], right reversed)
    contour = _orient_contour(contour, _POLY_SIGN)
    return MaskGeometry(binary, contour, skel, pruned, skel_path, medial, tips, fallback)


# ---------------------------------------------------------------------------------------------
# sampling along the medial path
# ---------------------------------------------------------------------------------------------
def _curvature(path, s, sigma_px):
    """|kappa| (1/px) along a dense path, with tangent angles smoothed over sigma_px."""
    d = np.gradient(path, s, axis=0)
    theta = np.unwrap(np.arctan2(d[:, 0], d[:, 1]))
    step = max(float(np.median(np.diff(s))), 1e-9)
    theta = ndi.gaussian_filter1d(theta, max(sigma_px / step, 1e-3), mode="nearest")
    return np.abs(np.gradient(theta, s)), theta


def _fill(breaks, length, n):
    """n arc positions including the sorted ``breaks`` (first 0, last length), the rest spread uniformly."""
    breaks = np.asarray(breaks, np.float64)
    seg = np.diff(breaks)
    extra = n - len(breaks)
    if extra < 0:  # pragma: no cover - callers cap the number of breaks
        raise ValueError("too many pinned samples")
    share = seg / seg.sum() * extra
    counts = np.floor(share).astype(int)
    rest = extra - counts.sum()
    if rest > 0:
        # largest remainder, ties to the longer segment (per new sample)
        order = np.lexsort((-seg / (counts + 1), -(share - counts)))
        counts[order[:rest]] += 1
    out = [breaks[:1]]
    for j, c in enumerate(counts):
        out.append(np.linspace(breaks[j], breaks[j + 1], c + 2)[1:])
    s = np.concatenate(out)
    s[-1] = length
    return s


def _spread_breaks(candidates, length, n, min_sep):
    """Pinned positions from candidates (in priority order), ends first, at least min_sep apart."""
    kept = [0.0, length]
    cap = max(n // 2, 2)
    for c in candidates:
        if len(kept) >= cap:
            break
        if np.min(np.abs(np.asarray(kept) - c)) >= min_sep:
            kept.append(float(c))
    return np.sort(np.asarray(kept))


def _sample_positions(path, n, method):
    """Arc positions (n,) of the medial samples and the pinned positions (ends, critical points, DP vertices)."""
    s = _arclength(path)
    length = s[-1]
    spacing = length / (n - 1)
    ends = np.array([0.0, length])
    if method == "uniform":
        return np.linspace(0.0, length, n), ends
    kappa, theta = _curvature(path, s, max(spacing, 1.0))
    if method == "curvature":
        mean = float(np.mean(kappa))
        if mean <= 1e-12:
            return np.linspace(0.0, length, n), ends
        w = 0.5 + 0.5 * kappa / mean
        cw = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(s))])
        out = np.interp(np.linspace(0.0, cw[-1], n), cw, s)
        out[0], out[-1] = 0.0, length
        return out, ends
    if method == "critical":
        interior = np.arange(1, len(s) - 1)
        peak = interior[(kappa[interior] >= kappa[interior - 1]) & (kappa[interior] > kappa[interior + 1])]
        lo = np.interp(s[peak] - spacing, s, theta)
        hi = np.interp(s[peak] + spacing, s, theta)
        turn = np.abs(hi - lo)
        peak = peak[turn >= CRITICAL_ANGLE]
        order = peak[np.argsort(-kappa[peak], kind="stable")]
        pins = _spread_breaks(s[order], length, n, spacing)
        return _fill(pins, length, n), pins
    if method == "douglas_peucker":
        xy = np.ascontiguousarray(path[:, ::-1], dtype=np.float32).reshape(-1, 1, 2)  # OpenCV wants (x, y)
        eps = DP_TOLERANCE
        for _ in range(60):
            approx = cv2.approxPolyDP(xy, eps, False).reshape(-1, 2)[:, ::-1].astype(np.float64)  # back to (row, col)
            if len(approx) <= max(n // 2, 2):
                break
            eps *= 1.5
        # vertices are points of the path: map them back to arc positions
        idx = [int(np.argmin(np.sum((path - v) ** 2, axis=1))) for v in approx]
        cand = s[np.asarray(idx[1:-1], dtype=int)] if len(idx) > 2 else np.zeros(0)
        pins = _spread_breaks(cand, length, n, 0.5 * spacing)
        return _fill(pins, length, n), pins
    raise ValueError(f"sampling={method!r} is unknown; choose one of {SAMPLING_METHODS}")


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
        return _dedupe(np.concatenate([start_pt[None], pts[idx], end_pt[None]]))

    left = walk(pos0, pos1, tips[0], tips[1])
    right = walk(pos1, pos0, tips[1], tips[0])[::-1].copy()
    return left, right


def _boundary_nodes(chain, origins, directions, area_sign):
    """Boundary node on ``chain`` for each normal ray; returns (nodes, positions, n_repaired)."""
    s_chain = _arclength(chain)
    a, b = chain[:-1], chain[1:]
    pos = np.empty(len(origins))
    for k, (o, d) in enumerate(zip(origins, directions)):
        s, u, idx, sgn = _ray_hits(o, d, a, b)
        if len(s):
            out = sgn * area_sign < 0
            pick = np.where(out, s, np.inf) if out.any() else s
            j = int(np.argmin(pick))
            pos[k] = _chain_position(s_chain, idx[j], u[j])
        else:  # no crossing: the chain vertex closest to the normal line, on the ray's side
            rel = chain - o
            along = rel @ d
            perp = np.abs(_cross(rel, d[None, :]))
            j = int(np.argmin(np.where(along > 0, perp, np.inf))) if (along > 0).any() else int(np.argmin(perp))
            pos[k] = s_chain[j]
    total = s_chain[-1]
    gap = min(_MIN_GAP, total / (4.0 * (len(pos) + 1)))
    fixed = _isotonic(pos)
    fixed = np.clip(fixed, gap, total - gap)
    for k in range(len(fixed)):  # strictly increasing, away from both tips
        lo = gap * (k + 1)
        fixed[k] = max(fixed[k], lo if k == 0 else fixed[k - 1] + gap)
    for k in range(len(fixed) - 1, -1, -1):
        hi = total - gap if k == len(fixed) - 1 else fixed[k + 1] - gap
        fixed[k] = min(fixed[k], hi)
    repaired = int(np.sum(np.abs(fixed - pos) > 1e-9))
    return _interp(chain, s_chain, fixed), fixed, repaired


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


def _check_n_medial(n_medial):
    if isinstance(n_medial, bool) or not isinstance(n_medial, (int, np.integer)) or n_medial < 3:
        raise ValueError(f"n_medial={n_medial!r} must be an int >= 3")
    return int(n_medial)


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
        Passed to :func:`jaxmesh.from_medial` (defaults: the full Fig. 9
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
        When components are dropped (the largest is kept) and when a non-binary
        mask is thresholded.

    Examples
    --------
    >>> import numpy as np, jaxmesh as jm
    >>> rr, cc = np.mgrid[:64, :96]
    >>> mask = ((rr - 32) / 12.0) ** 2 + ((cc - 48) / 36.0) ** 2 <= 1
    >>> mesh = jm.mesh_from_mask(mask, n_medial=20)
    >>> mesh.x.shape
    (60, 2)
    """
    n = _check_n_medial(n_medial)
    if sampling not in SAMPLING_METHODS:
        raise ValueError(f"sampling={sampling!r} is unknown; choose one of {SAMPLING_METHODS}")
    if isinstance(start, str) and start not in ("max_col", "min_col", "max_row", "min_row"):
        _choose_start(np.zeros((2, 2)), start)  # raises the error
    geom = mask_geometry(mask, threshold=threshold, start=start)
    path = geom.medial_path
    s_path = _arclength(path)
    length = s_path[-1]
    if length < n - 1:
        raise ValueError(
            f"mask is too small for n_medial={n}: its medial axis is {length:.1f} px long, shorter than "
            f"n_medial - 1 = {n - 1} px; use n_medial <= {max(int(np.floor(length)) + 1, 2)} or a larger object"
        )
    arc, pins = _sample_positions(path, n, sampling)
    med = _interp(path, s_path, arc)
    med[0], med[-1] = geom.tips[0], geom.tips[1]

    # normal rays: interior samples at their own position, the ends half-way to their neighbour
    ray_s = arc.copy()
    ray_s[0] = 0.5 * (arc[0] + arc[1])
    ray_s[-1] = 0.5 * (arc[-2] + arc[-1])
    origins = _interp(path, s_path, ray_s)
    h = float(np.clip(0.5 * np.diff(arc).min(), 0.5, 1.0))  # tangent from the chord over +-h px
    ahead = _interp(path, s_path, np.clip(ray_s + h, 0.0, length))
    t = _unit(ahead - _interp(path, s_path, np.clip(ray_s - h, 0.0, length)))
    nrm = _left_normal(t)
    left_chain, right_chain = _split_contour(geom.contour, geom.tips)
    # a chain runs tip0 -> tip1; the closed polygon tip0 -> left -> tip1 -> right reversed has sign _POLY_SIGN,
    # so the left chain is traversed like the polygon and the right chain against it
    left, _, rep_l = _boundary_nodes(left_chain, origins, nrm, _POLY_SIGN)
    right, _, rep_r = _boundary_nodes(right_chain, origins, -nrm, -_POLY_SIGN)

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


# ---------------------------------------------------------------------------------------------
# mesh -> mask
# ---------------------------------------------------------------------------------------------
def _check_shape(shape):
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape={shape!r} must be (rows, cols), two positive ints") from None
    if h <= 0 or w <= 0 or (h, w) != tuple(shape):
        raise ValueError(f"shape={shape!r} must be (rows, cols), two positive ints")
    return h, w


def rasterize(mesh: Mesh, shape) -> np.ndarray:
    """Boolean mask of the pixel centres inside the mesh's boundary polygon.

    The polygon is ``medial[0], left..., medial[-1], right reversed...``
    (:meth:`~jaxmesh.mesh.Mesh.boundary_polygon`); pixel ``(r, c)`` has its
    centre at ``(row, col) = (r, c)``. The even-odd rule decides inside, with
    half-open edges (a centre exactly on a left or upper edge is inside, on a
    right or lower edge outside), so two meshes sharing an edge never both
    claim a pixel. Runs in numpy, outside jit.

    Parameters
    ----------
    mesh : Mesh
        One mesh (no batch axis), positions in (row, col) pixels.
    shape : (int, int)
        ``(rows, cols)`` of the output.

    Returns
    -------
    (rows, cols) bool
    """
    h, w = _check_shape(shape)
    x = np.asarray(mesh.x)
    if x.ndim != 2:
        raise ValueError(f"rasterize takes one mesh; got x of shape {x.shape} (index the batch first)")
    poly = np.asarray(mesh.boundary_polygon(), np.float64)
    if not np.all(np.isfinite(poly)):
        raise ValueError("mesh has NaN or inf boundary positions; cannot rasterize it")
    return _rasterize_polygon(poly, (h, w))


def _rasterize_polygon(poly, shape):
    h, w = shape
    out = np.zeros((h, w), bool)
    a = poly
    b = np.roll(poly, -1, axis=0)
    lo = np.minimum(a[:, 0], b[:, 0])
    hi = np.maximum(a[:, 0], b[:, 0])
    keep = hi > lo  # horizontal edges never cross a scanline under the half-open rule
    a, b, lo, hi = a[keep], b[keep], lo[keep], hi[keep]
    if not len(a):
        return out
    r0 = max(int(np.ceil(lo.min())), 0)
    r1 = min(int(np.ceil(hi.max())) - 1, h - 1)
    cols = np.arange(w, dtype=np.float64)
    for r in range(r0, r1 + 1):
        sel = (lo <= r) & (r < hi)
        if not sel.any():
            continue
        aa, bb = a[sel], b[sel]
        xs = np.sort(aa[:, 1] + (r - aa[:, 0]) * (bb[:, 1] - aa[:, 1]) / (bb[:, 0] - aa[:, 0]))
        # centre c is inside when an odd number of crossings lie at or left of it (half-open [x_in, x_out))
        count = np.searchsorted(xs, cols, side="right")
        out[r] = (count % 2) == 1
    return out


def dice(a, b) -> float:
    """Dice overlap ``2 |A & B| / (|A| + |B|)`` of two boolean masks of the same shape (1.0 if both empty)."""
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"dice needs masks of the same shape, got {a.shape} and {b.shape}")
    tot = int(a.sum()) + int(b.sum())
    return 1.0 if tot == 0 else 2.0 * float(np.logical_and(a, b).sum()) / tot
