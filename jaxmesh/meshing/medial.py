"""From a mask to its outer boundary, skeleton and medial path (paper sec. 4, Fig. 16b-d), in numpy.

:func:`mask_geometry` binarises the mask (:func:`jaxmesh.image.binarize`), keeps its largest
4-connected component with holes filled, takes the 0.5 iso-contour, skeletonises, prunes the
spurs, keeps the longest path, smooths it and extends it to the object's tips. The steps are
described in :mod:`jaxmesh.meshing`.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from skimage.measure import find_contours
from skimage.morphology import skeletonize

from ..geometry import arclength, crop_window, dedupe, first_exit, paste_window, resample_path, signed_area, unit
from ..image.preprocess import binarize

__all__ = ["DENSE_STEP", "POLY_SIGN", "MaskGeometry", "choose_start", "mask_geometry", "principal_axis"]

_SPUR_RATIO = 1.5  # spur: an end branch shorter than this times the distance-to-background at its junction
_TRIM_RATIO = 1.0  # fork trimming: cut the ends whose end pixel lies within ratio x the maximal disc
_SMOOTH = 0.5  # medial path smoothing sigma, as a fraction of the median half-width (at least 1 px)
DENSE_STEP = 0.25  # px, resampling step of the dense medial path


# shoelace sign, in (row, col), of the boundary polygon medial[0], left..., medial[-1], right reversed
# (for a ribbon along +col the left side is at smaller row, and this polygon has negative area)
POLY_SIGN = -1.0


def _check_not_empty(binary):
    if not binary.any():
        raise ValueError("mask is empty (no foreground pixel); pass a mask with the object set to True")
    if binary.all():
        raise ValueError(
            f"mask is all True ({binary.shape[0]}x{binary.shape[1]}); the object needs background around it"
        )


def _clean(binary):
    """Largest 4-connected component (warning if others are dropped), holes filled; ``binary`` has
    passed :func:`_check_not_empty`."""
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


#: Background pixels kept around the object's bounding box by :func:`_crop`.
_CROP_MARGIN = 2


def _crop(binary):
    """The bounding box of ``binary``'s foreground with :data:`_CROP_MARGIN` background pixels on every
    side (zeros beyond the image's edges), and the box's top-left corner in the image ``(r0, c0)``.

    Component labelling, hole filling, the distance transform, the iso-contour and the skeleton are
    translation-invariant once at least one background pixel surrounds the object (the distance
    transform too: clamping any background pixel outside the box onto the box brings it no farther
    from a pixel inside), so on the crop they give the image's values at a fraction of its size.
    """
    rows, cols = np.nonzero(binary.any(axis=1))[0], np.nonzero(binary.any(axis=0))[0]
    m = _CROP_MARGIN
    r0, c0 = int(rows[0]) - m, int(cols[0]) - m
    return crop_window(binary, r0, c0, int(rows[-1]) + m + 1 - r0, int(cols[-1]) + m + 1 - c0), (r0, c0)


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
        return float(arclength(self.medial_path)[-1])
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
    s = arclength(path)
    k = int(np.searchsorted(s, s[-1] - length, side="right")) - 1
    k = min(max(k, 0), len(path) - 2)
    return unit(path[-1] - path[k])


def principal_axis(mask):
    """``(centre, unit axis)`` of a mask's pixels: the direction of their largest variance (+col if isotropic)."""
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
    return contour if np.sign(signed_area(contour)) == sign else contour[::-1].copy()


def choose_start(tips, start):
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
    raw = binarize(mask, threshold)
    _check_not_empty(raw)
    # the pixel steps run on the object's bounding box with a background margin (:func:`_crop`)
    crop, (r0, c0) = _crop(raw)
    crop = _clean(crop)
    contours = find_contours(crop.astype(np.float64), 0.5)
    contour = max(contours, key=len) + np.array([r0, c0], np.float64)
    binary, dist, skel = (paste_window(a, raw.shape, r0, c0)
                          for a in (crop, ndi.distance_transform_edt(crop), skeletonize(crop)))
    if not np.allclose(contour[0], contour[-1]):
        contour = np.concatenate([contour, contour[:1]])
    contour = dedupe(contour)
    if len(contour) < 4:  # pragma: no cover - a 4-connected component always has a closed contour
        raise ValueError("mask boundary is degenerate; pass a larger object")
    area_sign = np.sign(signed_area(contour))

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
        dense = resample_path(core, 0.5)
        if len(dense) >= 3:
            sig = sigma / 0.5
            dense = np.stack([ndi.gaussian_filter1d(dense[:, j], sig, mode="nearest") for j in (0, 1)], axis=1)
        dense = dedupe(dense)
        if len(dense) < 2 or arclength(dense)[-1] < 1.0:
            core = None
    if core is None:
        fallback = True
        c, axis = principal_axis(binary)
        dense = np.stack([c - 0.25 * axis, c + 0.25 * axis])
        win = 0.5
    else:
        win = max(2.0, min(float(np.median(dist[pix[:, 0], pix[:, 1]])), 0.25 * arclength(dense)[-1]))

    ends = []
    for end, path in ((0, dense[::-1]), (1, dense)):
        t = _end_tangent(path, win) if not fallback else (axis if end == 1 else -axis)
        hit = first_exit(path[-1], t, contour, area_sign)
        if hit is None:  # the path end lies outside (thin, curved object): nearest contour point
            k = int(np.argmin(np.sum((contour - path[-1]) ** 2, axis=1)))
            ends.append(contour[k].copy())
        else:
            ends.append(hit[0])
    medial = dedupe(np.concatenate([ends[0][None], dense, ends[1][None]]))
    tips = np.stack([medial[0], medial[-1]])
    skel_path = pix.astype(np.float64)
    if choose_start(tips, start):
        medial, tips, skel_path = medial[::-1].copy(), tips[::-1].copy(), skel_path[::-1].copy()
    medial = resample_path(medial, DENSE_STEP)
    medial[0], medial[-1] = tips[0], tips[1]
    # orient the contour like the boundary polygon (medial[0], left..., medial[-1], right reversed)
    contour = _orient_contour(contour, POLY_SIGN)
    return MaskGeometry(binary, contour, skel, pruned, skel_path, medial, tips, fallback)

