"""Mesh to mask: :func:`rasterize` fills the boundary polygon (:meth:`jaxmesh.Mesh.outline_index`), in numpy."""

from __future__ import annotations

import numpy as np

from ..mesh import Mesh

__all__ = ["rasterize"]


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

