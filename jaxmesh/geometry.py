"""Geometry shared by every layer: gradient-safe norms, rotations, the similarity transform and its
least-squares fit (Umeyama), and numpy polyline helpers.

Coordinates are ``(row, col)`` pixels throughout (scikit-image's convention); angles are radians,
positive counterclockwise as displayed (from +col toward -row). The JAX functions here are pure and
jit/vmap/grad-safe (STYLE item 6: square first, guard with ``where``, then ``sqrt``); the numpy
helpers serve the data-dependent code that runs outside jit (meshing, phantoms, measures).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "TINY",
    "arclength",
    "concrete",
    "crop_window",
    "cross2",
    "dedupe",
    "default_float",
    "first_exit",
    "interp_path",
    "left_normal",
    "paste_window",
    "perp",
    "pose_transform",
    "ray_hits",
    "ray_segment_hits",
    "resample_path",
    "rotation_matrix",
    "safe_norm",
    "safe_sqrt",
    "signed_area",
    "similarity_fit",
    "to_device",
    "to_device_many",
    "transform_points",
    "unit",
]

#: Squared-length guard of the safe square roots (below it a length is 0, with a zero gradient).
TINY = 1e-30


def concrete(*trees) -> bool:
    """True when no leaf of ``trees`` is a JAX tracer.

    The JAX functions here then do their work in numpy and return a JAX array of the same dtype: on
    concrete inputs (the preparation around the compiled fits) that is the same value without a
    compiled program per operation, which a fresh process would otherwise have to build for each.
    """
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(trees))


def default_float():
    """JAX's default floating dtype (float32, or float64 with ``jax_enable_x64``), without a computation."""
    return np.dtype(jax.dtypes.canonicalize_dtype(np.float64))


def to_device(x, dtype=None):
    """``jnp.asarray(x, dtype)`` as a plain transfer: the cast done in numpy, then ``jax.device_put``.

    (``jnp.asarray`` of a numpy array builds and compiles a small program per shape, which a fresh
    process pays for every array it makes.)
    """
    return jax.device_put(_host(x, dtype))


def to_device_many(*pairs):
    """:func:`to_device` of several ``(x, dtype)`` pairs (dtype None: x's own) in one transfer, as a list.

    (A transfer's cost is mostly per call: four arrays in one call take about half the time of four calls.)
    """
    return jax.device_put([_host(x, dtype) for x, dtype in pairs])


def _host(x, dtype=None):
    """``x`` as a numpy array of JAX's canonical form of ``dtype`` (default: x's own), cast in numpy."""
    a = np.asarray(x)
    return a.astype(np.dtype(jax.dtypes.canonicalize_dtype(a.dtype if dtype is None else dtype)), copy=False)


# ------------------------------------------------------------------------------------------
# gradient-safe JAX geometry
# ------------------------------------------------------------------------------------------
def safe_sqrt(h):
    """``sqrt(h)`` that is 0 with a zero gradient for ``h <= TINY`` (never NaN or inf)."""
    ok = h > TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, h, 1.0)), 0.0)


def safe_norm(d, axis=-1, keepdims=False):
    """Euclidean norm that is 0 with a zero gradient at ``d = 0`` (never NaN).

    The square is guarded before the square root, so both the value and the
    gradient stay finite for coincident nodes.
    """
    return safe_sqrt(jnp.sum(d * d, axis=axis, keepdims=keepdims))


def perp(d, axis=-1):
    """Rotate vectors by +90 degrees counterclockwise as displayed: ``(r, c) -> (-c, r)``.

    In ``(row, col)`` coordinates with rows growing downward, this takes +col to
    -row, i.e. the medial tangent to its "left" normal.
    """
    r = jnp.take(d, 0, axis=axis)
    c = jnp.take(d, 1, axis=axis)
    return jnp.stack([-c, r], axis=axis)


# -----------------------------------------------------------------------------------------
# Direct, differentiable pose transforms
# -----------------------------------------------------------------------------------------
def rotation_matrix(angle):
    """2x2 matrix rotating ``(row, col)`` vectors by ``angle`` counterclockwise as displayed.

    ``R = [[cos, -sin], [sin, cos]]`` acting on ``(row, col)``: it takes +col,
    ``(0, 1)``, to ``(-sin, cos)`` (toward -row, i.e. up on screen, for a small
    positive angle).

    Parameters
    ----------
    angle : float, radians

    Returns
    -------
    (2, 2) float
    """
    if concrete(angle):
        a = np.asarray(angle)
        return to_device(_np_rotation(a), a.dtype if np.issubdtype(a.dtype, np.floating) else default_float())
    a = jnp.asarray(angle)
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def transform_points(points, *, angle=0.0, scale=1.0, translation=(0.0, 0.0), center=None):
    """Similarity transform of points: ``p' = c + scale R(angle) (p - c) + translation``.

    Pure and differentiable in every argument (jit/vmap/grad).

    Parameters
    ----------
    points : (..., N, 2) float, (row, col) pixels
    angle : float, radians
        Counterclockwise as displayed.
    scale : float
        Isotropic scale factor (> 0 for a proper similarity).
    translation : (2,) float, (row, col) pixels
    center : (2,) float or None
        The fixed point of the rotation and scaling; the centroid of ``points``
        (mean over N) when None.

    Returns
    -------
    (..., N, 2) float
        Same shape and dtype as ``points``.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=11)
    >>> x = jm.geometry.transform_points(mesh.x, angle=0.3, scale=1.2, translation=(5.0, -3.0))
    """
    if concrete(points, angle, scale, translation, center):
        return to_device(_np_transform_points(points, angle, scale, translation, center))
    p = jnp.asarray(points)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise ValueError(f"transform_points: points has shape {p.shape}; expected (..., N, 2) (row, col) points")
    dtype = p.dtype if jnp.issubdtype(p.dtype, jnp.floating) else default_float()
    p = p.astype(dtype)
    t = jnp.asarray(translation, dtype)
    if t.shape != (2,):
        raise ValueError(f"transform_points: translation has shape {t.shape}; expected (2,) (row, col)")
    if center is None:
        c = jnp.mean(p, axis=-2, keepdims=True)
    else:
        c = jnp.asarray(center, dtype)
        if c.shape != (2,):
            raise ValueError(f"transform_points: center has shape {c.shape}; expected (2,) (row, col)")
        c = jnp.reshape(c, (1,) * (p.ndim - 1) + (2,))
    rot = rotation_matrix(jnp.asarray(angle, dtype)).astype(dtype)
    s = jnp.asarray(scale, dtype)
    return c + s * jnp.einsum("ij,...nj->...ni", rot, p - c) + jnp.reshape(t, c.shape[:-1] + (2,))



def _np_rotation(angle):
    """:func:`rotation_matrix` in float64 numpy."""
    c, s = np.cos(np.float64(angle)), np.sin(np.float64(angle))
    return np.array([[c, -s], [s, c]])


def _np_transform_points(points, angle, scale, translation, center):
    """:func:`transform_points` in numpy (float64 inside, the points' dtype out)."""
    p = np.asarray(points)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise ValueError(f"transform_points: points has shape {p.shape}; expected (..., N, 2) (row, col) points")
    dtype = p.dtype if np.issubdtype(p.dtype, np.floating) else default_float()
    p = p.astype(np.float64)
    t = np.asarray(translation, np.float64)
    if t.shape != (2,):
        raise ValueError(f"transform_points: translation has shape {t.shape}; expected (2,) (row, col)")
    if center is None:
        c = np.mean(p, axis=-2, keepdims=True)
    else:
        c = np.asarray(center, np.float64)
        if c.shape != (2,):
            raise ValueError(f"transform_points: center has shape {c.shape}; expected (2,) (row, col)")
        c = np.reshape(c, (1,) * (p.ndim - 1) + (2,))
    rot = _np_rotation(np.asarray(angle))
    s = float(np.asarray(scale))
    return (c + s * np.einsum("ij,...nj->...ni", rot, p - c) + np.reshape(t, c.shape[:-1] + (2,))).astype(dtype)


def pose_transform(points, center, q):
    """The similarity transform in the fits' generalised coordinates ``q = (t_row, t_col, angle, log S)``.

    ``x = c + t + exp(log S) R(angle) (p - c)``: :func:`transform_points` with
    ``angle = q[2]``, ``scale = exp(q[3])``, ``translation = q[:2]`` and ``center = c``.
    Pure and differentiable in ``q`` (the pose grid and the pose dynamics use it).

    Parameters
    ----------
    points : (N, 2) float, (row, col) pixels
    center : (2,) float, (row, col) pixels
    q : (4,) float

    Returns
    -------
    (N, 2) float
    """
    if concrete(points, center, q):
        q = np.asarray(q, np.float64)
        return to_device(_np_transform_points(points, q[2], np.exp(q[3]), q[:2], center))
    return transform_points(points, angle=q[2], scale=jnp.exp(q[3]), translation=q[:2], center=center)


# ------------------------------------------------------------------------------------------
# numpy: the least-squares similarity and polylines
# ------------------------------------------------------------------------------------------
# ---------------------------------------------------------------------------------------------
# numpy geometry
# ---------------------------------------------------------------------------------------------
def similarity_fit(src, dst, *, scale: bool = True):
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama; a proper rotation, no reflection).

    Parameters
    ----------
    src, dst : (N, 2) float, (row, col) pixels
        Corresponding points.
    scale : bool
        Fit the scale (else s = 1: a rigid fit).

    Returns
    -------
    s : float
    rot : (2, 2) float
        Acts on (row, col) column vectors; ``rot = jm.geometry.rotation_matrix(angle)``.
    t : (2,) float
    angle : float
        Radians, counterclockwise as displayed.
    """
    a = np.asarray(src, np.float64)
    b = np.asarray(dst, np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"similarity_fit: src {a.shape} and dst {b.shape} must be matching (N, 2) point sets")
    ma, mb = a.mean(0), b.mean(0)
    a0, b0 = a - ma, b - mb
    h = a0.T @ b0
    u, sv, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    dd = np.diag([1.0, d])
    rot = vt.T @ dd @ u.T
    var = float(np.sum(a0 * a0))
    s = float(np.trace(np.diag(sv) @ dd) / var) if (scale and var > 0) else 1.0
    t = mb - s * rot @ ma
    angle = float(np.arctan2(rot[1, 0], rot[0, 0]))
    return s, rot, t, angle



# ---------------------------------------------------------------------------------------------
# small geometry helpers (numpy, (row, col))
# ---------------------------------------------------------------------------------------------
def cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def signed_area(poly):
    """Shoelace area of a closed (first == last) polyline in (row, col) coordinates."""
    return 0.5 * float(np.sum(cross2(poly[:-1], poly[1:])))


def arclength(path):
    seg = np.sqrt(np.sum(np.diff(path, axis=0) ** 2, axis=1))
    return np.concatenate([[0.0], np.cumsum(seg)])


def dedupe(path, eps=1e-9):
    keep = np.concatenate([[True], np.sum(np.diff(path, axis=0) ** 2, axis=1) > eps**2])
    return path[keep]


def interp_path(path, s_path, s):
    return np.stack([np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])], axis=-1)


def resample_path(path, step):
    path = dedupe(path)
    s = arclength(path)
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    return interp_path(path, s, np.linspace(0.0, s[-1], n))


def left_normal(t):
    """Left normal n = (-t_col, t_row) of unit tangents t, (..., 2) (row, col)."""
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


def unit(v):
    nrm = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    return v / np.where(nrm > 0, nrm, 1.0)


def ray_segment_hits(origins, directions, a, b):
    """Intersections of R rays ``origins[r] + s * directions[r]`` (s > 0) with S segments a->b, (R, S) each.

    Returns ``(s, u, hit, exits)``: ``u`` in [0, 1] is the position on the segment, ``hit`` where a ray
    crosses a segment (``s`` and ``u`` are meaningless elsewhere), ``exits`` the sign of cross(edge, direction).
    """
    e = (b - a)[None, :, :]
    d = directions[:, None, :]
    denom = cross2(d, e)
    ok = np.abs(denom) > 1e-12
    rel = a[None, :, :] - origins[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(ok, cross2(rel, e) / np.where(ok, denom, 1.0), -1.0)
        u = np.where(ok, cross2(rel, d) / np.where(ok, denom, 1.0), -1.0)
    hit = ok & (s > 1e-9) & (u >= 0.0) & (u <= 1.0)
    return s, u, hit, np.sign(cross2(e, d))


def ray_hits(origin, direction, a, b):
    """Intersections of the ray ``origin + s * direction`` (s > 0) with segments a->b.

    Returns (s, u, seg_index, exits) for every hit; ``u`` in [0, 1] is the
    position on the segment, ``exits`` is the sign of cross(edge, direction).
    """
    s, u, hit, exits = ray_segment_hits(np.asarray(origin)[None], np.asarray(direction)[None], a, b)
    idx = np.nonzero(hit[0])[0]
    return s[0, idx], u[0, idx], idx, exits[0, idx]


def first_exit(origin, direction, poly, area_sign):
    """First point where the ray leaves the closed (row, col) polygon ``poly`` (first == last).

    ``area_sign`` is the sign of the polygon's shoelace area: the ray leaves
    through an edge e when ``cross(e, d) * area_sign < 0``. Returns (point,
    segment index, u) or None.
    """
    s, u, idx, sgn = ray_hits(origin, direction, poly[:-1], poly[1:])
    out = sgn * area_sign < 0
    if not out.any():
        return None
    k = np.argmin(np.where(out, s, np.inf))
    return origin + s[k] * direction, int(idx[k]), float(u[k])



def _overlap(r0, c0, h, w, shape):
    """Where an (h, w) window with its top-left corner at ``(r0, c0)`` overlaps an array of ``shape``:
    the slices in the array and in the window (empty where they do not overlap)."""
    rs, cs = max(r0, 0), max(c0, 0)
    re, ce = max(min(r0 + h, shape[0]), rs), max(min(c0 + w, shape[1]), cs)
    return (slice(rs, re), slice(cs, ce)), (slice(rs - r0, re - r0), slice(cs - c0, ce - c0))


def crop_window(a, r0, c0, h, w):
    """``a[r0:r0+h, c0:c0+w]`` as a new (h, w) array, zeros where the window leaves ``a``."""
    out = np.zeros((h, w), a.dtype)
    big, small = _overlap(r0, c0, h, w, a.shape)
    out[small] = a[big]
    return out


def paste_window(a, shape, r0, c0):
    """An array of ``shape``, zeros except the window ``a`` placed with its top-left corner at ``(r0, c0)``
    (the part outside the array dropped): the inverse of :func:`crop_window` on the overlap."""
    out = np.zeros(shape, a.dtype)
    big, small = _overlap(r0, c0, a.shape[0], a.shape[1], shape)
    out[big] = a[small]
    return out
