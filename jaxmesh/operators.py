"""Rest-length deformation operators (paper sec. 3.2, eq. 5-10; scaling, sec. 3.3).

Every operator is a pure ``Mesh -> Mesh`` function with keyword-only
hyperparameters: it reads the mesh's current geometry (``mesh.x``) and returns a
new mesh whose rest lengths are ``factor * rest`` (``dataclasses.replace(mesh,
rest=...)``); nothing else changes and the input is never modified. Operators
compose as functions, ``bend(bulge(taper(mesh, ...), ...), ...)`` (paper Fig.
8g): each multiplies the rest lengths left by the previous one, with the factor
computed on the same geometry. The shape changes only when the dynamics run
with the new rest lengths: that is :func:`jaxmesh.actuate` (spring actuation, sec. 3.2).

Region rule (sec. 3.2), shared by all localized operators: a spring s_ij is
affected iff at least one of its terminal nodes lies within the region,
``|x_i - C| <= R`` or ``|x_j - C| <= R``. Springs with no endpoint in the region
keep their rest length exactly (bit for bit).

Factors and the safe range. For an amplitude K > 0 every factor lies between
``min(K, 1/K)`` and ``max(K, 1/K)`` (between 1 and K for eq. 5-6), so rest
lengths stay finite and strictly positive for any finite K > 0; K <= 0, NaN or
inf raise a ValueError. Measured on the template ribbon (21 medial nodes,
200 x 40 px, operator at the middle; ``experiments/figures_operators.py``
writes the table to ``results/operators/safe_range.md``), the equilibrium
outline stays a simple (non-self-intersecting) polygon for K in about
[0.5, 5] for bulge (R = 40), [0.2, 5] for stretch along the axis (R = 50),
[0.33, 5] for local scale (R = 50), [0.5, 2] for bend (R = 50) and
[0.05, 20] for taper (R = 110). Outside it the equilibrium is still finite (tested
at K = 0.01 and 100), but the mesh folds over itself: the spring network
has no term that prevents inversion, so springs asked to shrink to 1 % of
their length, or to grow 100 times, crumple their neighbours.

All operators are jit/vmap/grad-friendly: centre, radius, amplitude and
direction may be traced, and ``jax.grad`` with respect to them is finite
(angles are ``atan2(|s x L|, |s . L|)``, never ``arccos``, so exactly parallel
springs have finite gradients). The region membership is a step function of C
and R: the gradient is that of the factor inside the region (exact almost
everywhere; it ignores springs entering or leaving the region).

Coordinates are ``(row, col)`` pixels throughout.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from .geometry import TINY, safe_norm
from .mesh import Mesh, is_concrete

__all__ = [
    "bend",
    "bulge",
    "eq5_factor",
    "local_scale",
    "medial_frame",
    "medial_point",
    "region_mask",
    "scale",
    "stretch",
    "taper",
]

# -----------------------------------------------------------------------------------------
# Validation (value checks on concrete inputs only; never on tracers)
# -----------------------------------------------------------------------------------------
def _check_mesh(mesh, op):
    if not isinstance(mesh, Mesh):
        raise ValueError(f"{op} expects a jm.Mesh, got {type(mesh).__name__}")
    if mesh.x.ndim != 2:
        raise ValueError(f"{op} takes one mesh, got x of shape {mesh.x.shape}; use jax.vmap({op}) for a batch")
    if is_concrete(mesh.x) and not bool(np.all(np.isfinite(np.asarray(mesh.x)))):
        raise ValueError(f"{op}: mesh.x contains NaN or inf; operators need finite node positions")


def _scalar(value, name, op, dtype, *, positive=True):
    a = jnp.asarray(value, dtype)
    if a.ndim != 0:
        raise ValueError(f"{op}: {name} must be a scalar, got shape {a.shape}")
    if is_concrete(a):
        v = float(a)
        if not math.isfinite(v):
            raise ValueError(f"{op}: {name}={v!r} must be finite")
        if positive and v <= 0:
            raise ValueError(f"{op}: {name}={v!r} must be > 0")
    return a


def _point(value, name, op, dtype):
    a = jnp.asarray(value, dtype)
    if a.shape != (2,):
        raise ValueError(f"{op}: {name} must be a (row, col) point of shape (2,), got shape {a.shape}")
    if is_concrete(a) and not bool(np.all(np.isfinite(np.asarray(a)))):
        raise ValueError(f"{op}: {name}={np.asarray(a).tolist()} must be finite (row, col) pixels")
    return a


def _direction(value, name, op, dtype):
    a = _point(value, name, op, dtype)
    if is_concrete(a) and float(np.hypot(*np.asarray(a, np.float64))) == 0.0:
        raise ValueError(f"{op}: {name}={np.asarray(a).tolist()} is a zero vector; give a nonzero (row, col) direction")
    return a


# -----------------------------------------------------------------------------------------
# Geometry helpers (pure jnp, gradient-safe)
# -----------------------------------------------------------------------------------------
def _region_args(mesh, op, center, radius, amplitude):
    """Checked ``(dtype, C, R, K)`` of a region operator (ValueError naming ``op`` and the bad value)."""
    _check_mesh(mesh, op)
    dt = mesh.x.dtype
    return (dt, _point(center, "center", op, dt), _scalar(radius, "radius", op, dt),
            _scalar(amplitude, "amplitude", op, dt))


def _endpoints(mesh):
    return mesh.x[mesh.springs[:, 0]], mesh.x[mesh.springs[:, 1]]


def _line_angle(a, b):
    """Angle in [0, pi/2] between the lines of vectors ``a`` and ``b`` (..., 2).

    ``atan2(|a x b|, |a . b|)``: finite value and gradient for parallel and
    perpendicular vectors; 0 (with zero gradient) when either vector is zero.
    """
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = jnp.sum(a * b, axis=-1)
    y, x = jnp.abs(cross), jnp.abs(dot)
    ok = (y * y + x * x) > TINY
    return jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0))


def region_mask(mesh, center, radius):
    """Springs affected by a region (sec. 3.2): at least one endpoint within ``radius`` of ``center``.

    Parameters
    ----------
    mesh : Mesh
    center : (2,) float, (row, col) pixels
    radius : float, pixels

    Returns
    -------
    (S,) bool
        True where ``|x_i - C| <= R`` or ``|x_j - C| <= R``.
    """
    xi, xj = _endpoints(mesh)
    c = jnp.asarray(center, mesh.x.dtype)[None, :]
    r2 = jnp.asarray(radius, mesh.x.dtype) ** 2
    return (jnp.sum((xi - c) ** 2, -1) <= r2) | (jnp.sum((xj - c) ** 2, -1) <= r2)


def eq5_factor(d, theta, radius, amplitude):
    """The coefficient of paper eq. 5: ``(1 - d/R)_+ (1 - 2 theta/pi) (K - 1) + 1``.

    ``(1 - d/R)`` is clamped at 0, so a spring in the region whose midpoint is
    farther than R from C keeps its rest length. This is the map of paper Fig. 5.

    Parameters
    ----------
    d : array, pixels
        Distance of the spring's midpoint from C.
    theta : array, radians in [0, pi/2]
        Angle between the spring and L (bulge) or D (stretch).
    radius, amplitude : float
        R (pixels) and K.
    """
    w = jnp.clip(1.0 - d / radius, 0.0, 1.0)
    return w * (1.0 - 2.0 * theta / jnp.pi) * (amplitude - 1.0) + 1.0


def _apply(mesh, inside, factor):
    new = jnp.where(inside, factor.astype(mesh.rest.dtype) * mesh.rest, mesh.rest)
    return dataclasses.replace(mesh, rest=new)


def medial_frame(mesh, points):
    """Closest point on the medial polyline, and the local frame there, for each of ``points``.

    The medial polyline is ``mesh.x[mesh.medial]``. For each point p the closest
    segment k is found (projection clamped to the segment); the frame is that
    segment's unit tangent t (from ``medial[k]`` to ``medial[k+1]``) and the
    left normal ``n = (-t_col, t_row)``.

    Parameters
    ----------
    mesh : Mesh
    points : (P, 2) float, (row, col) pixels

    Returns
    -------
    dict with
        ``foot`` (P, 2) closest point; ``tangent`` (P, 2) unit tangent;
        ``offset`` (P,) signed perpendicular distance ``n . (p - foot)``
        (positive on the left side), pixels; ``segment`` (P,) int; ``u`` (P,)
        position along the segment in [0, 1].
    """
    med = mesh.x[mesh.medial]
    if med.shape[0] < 2:
        raise ValueError(f"medial_frame needs at least 2 medial nodes, got {med.shape[0]}")
    a, e = med[:-1], med[1:] - med[:-1]  # (K, 2)
    len2 = jnp.sum(e * e, -1)
    okl = len2 > TINY
    rel = points[:, None, :] - a[None]  # (P, K, 2)
    u = jnp.clip(jnp.sum(rel * e[None], -1) / jnp.where(okl, len2, 1.0)[None], 0.0, 1.0)
    u = jnp.where(okl[None], u, 0.0)
    foot = a[None] + u[..., None] * e[None]
    k = jnp.argmin(jnp.sum((points[:, None, :] - foot) ** 2, -1), axis=1)
    rows = jnp.arange(points.shape[0])
    foot_k, u_k = foot[rows, k], u[rows, k]
    t = e[k] / jnp.where(okl[k], jnp.sqrt(jnp.where(okl[k], len2[k], 1.0)), 1.0)[:, None]
    n = jnp.stack([-t[:, 1], t[:, 0]], -1)
    offset = jnp.sum((points - foot_k) * n, -1)
    return dict(foot=foot_k, tangent=t, offset=offset, segment=k, u=u_k)


def medial_point(mesh, fraction):
    """The point at arclength ``fraction`` in [0, 1] along the medial polyline, (2,) (row, col) pixels.

    A convenience for placing operator centres: ``medial_point(mesh, 0.5)`` is
    the middle of the medial axis.
    """
    f = jnp.asarray(fraction, mesh.x.dtype)
    if is_concrete(f) and not (0.0 <= float(f) <= 1.0):
        raise ValueError(f"medial_point: fraction={float(f)!r} must be in [0, 1]")
    med = mesh.x[mesh.medial]
    seg = safe_norm(med[1:] - med[:-1], axis=-1)
    s = jnp.concatenate([jnp.zeros((1,), med.dtype), jnp.cumsum(seg)])
    target = f * s[-1]
    return jnp.stack([jnp.interp(target, s, med[:, 0]), jnp.interp(target, s, med[:, 1])])


# -----------------------------------------------------------------------------------------
# Operators
# -----------------------------------------------------------------------------------------
def bulge(mesh: Mesh, *, center, radius, amplitude) -> Mesh:
    """Radial bulge (paper eq. 5, Fig. 4a).

    For each spring s_ij with an endpoint within R of C::

        r_ij = ((1 - d/R) (1 - 2 theta/pi) (K - 1) + 1) r_ij_old        (eq. 5)

    where L is the line from the spring's midpoint to C, ``d = |L|`` and
    ``theta in [0, pi/2]`` is the angle between the spring and L, computed as
    ``atan2(|s x L|, |s . L|)``. Springs near C and pointing radially change
    most (paper Fig. 5). ``(1 - d/R)`` is clamped at 0: an affected spring whose
    midpoint lies farther than R from C (possible, since only one endpoint
    need be inside) keeps its rest length. A spring whose midpoint is exactly
    at C has no direction to L; it gets theta = 0 (the full factor K).

    Parameters
    ----------
    mesh : Mesh
    center : (2,) float, (row, col) pixels
        C, the centre of the deformation region.
    radius : float, pixels
        R > 0, the radius of the region.
    amplitude : float
        K > 0. K > 1 bulges (lengthens), K < 1 squashes.

    Returns
    -------
    Mesh
        The same mesh with new rest lengths.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=21)
    >>> fat = jm.bulge(mesh, center=(128.0, 128.0), radius=40.0, amplitude=1.5)
    """
    dt, c, r, k = _region_args(mesh, "bulge", center, radius, amplitude)
    xi, xj = _endpoints(mesh)
    mid = 0.5 * (xi + xj)
    line = c[None] - mid
    d = safe_norm(line, axis=-1)
    theta = _line_angle(xj - xi, line)
    return _apply(mesh, region_mask(mesh, c, r), eq5_factor(d, theta, r, k))


def stretch(mesh: Mesh, *, center, radius, amplitude, direction) -> Mesh:
    """Directional bulge (stretch), paper eq. 5 with theta measured to D (Fig. 4b).

    For each spring with an endpoint within R of C,
    ``r_ij = ((1 - d/R) (1 - 2 theta/pi) (K - 1) + 1) r_ij_old`` with d the
    distance from the spring's midpoint to C and ``theta in [0, pi/2]`` the
    angle between the spring and the direction D (the sign of D does not
    matter). ``(1 - d/R)`` is clamped at 0, as in :func:`bulge`.

    Parameters
    ----------
    mesh : Mesh
    center : (2,) float, (row, col) pixels
    radius : float, pixels, > 0
    amplitude : float, > 0
    direction : (2,) float, (row, col)
        D, nonzero; only its line matters.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=21)
    >>> longer = jm.stretch(mesh, center=(128.0, 128.0), radius=60.0, amplitude=1.5, direction=(0.0, 1.0))
    """
    dt, c, r, k = _region_args(mesh, "stretch", center, radius, amplitude)
    dvec = _direction(direction, "direction", "stretch", dt)
    xi, xj = _endpoints(mesh)
    d = safe_norm(c[None] - 0.5 * (xi + xj), axis=-1)
    theta = _line_angle(xj - xi, jnp.broadcast_to(dvec, xi.shape))
    return _apply(mesh, region_mask(mesh, c, r), eq5_factor(d, theta, r, k))


def local_scale(mesh: Mesh, *, center, radius, amplitude) -> Mesh:
    """Localized scaling (paper eq. 6, Fig. 4c), independent of spring direction.

    For each spring with an endpoint within R of C::

        r_ij = ((1 - d/R) (K - 1) + 1) r_ij_old        (eq. 6)

    with d the distance from the spring's midpoint to C, ``(1 - d/R)`` clamped at 0.

    Parameters
    ----------
    mesh : Mesh
    center : (2,) float, (row, col) pixels
    radius : float, pixels, > 0
    amplitude : float, > 0

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=21)
    >>> big_end = jm.local_scale(mesh, center=(128.0, 200.0), radius=40.0, amplitude=1.4)
    """
    dt, c, r, k = _region_args(mesh, "local_scale", center, radius, amplitude)
    xi, xj = _endpoints(mesh)
    d = safe_norm(c[None] - 0.5 * (xi + xj), axis=-1)
    w = jnp.clip(1.0 - d / r, 0.0, 1.0)
    return _apply(mesh, region_mask(mesh, c, r), w * (k - 1.0) + 1.0)


def _half_widths(mesh, op):
    m, nl, nr = mesh.medial.shape[0], mesh.left.shape[0], mesh.right.shape[0]
    if not (nl == nr == m):
        raise ValueError(
            f"{op} needs one left and one right boundary node per medial node (got {m} medial, {nl} left, "
            f"{nr} right); use a ladder mesh such as jm.ribbon or jm.templates.from_medial"
        )
    med = mesh.x[mesh.medial]
    return safe_norm(mesh.x[mesh.left] - med, axis=-1), safe_norm(mesh.x[mesh.right] - med, axis=-1)


def bend(mesh: Mesh, *, center, radius, amplitude) -> Mesh:
    """Localized bending (paper eq. 7-8, Fig. 6).

    Paper Fig. 6 is not available; this is the geometry used here. Springs with
    an endpoint within R of C are split by the medial axis into two regions:
    the left side (offset along the left normal ``n = (-t_col, t_row)`` of the
    medial tangent t) and the right side. For each such spring, with its
    midpoint's closest point on the medial polyline ``mesh.x[mesh.medial]``:

    - ``d`` is the perpendicular distance of the midpoint from the medial polyline;
    - ``R_1`` and ``R_2`` are the local half-widths at that point, on the left and
      on the right (``|x_left - x_medial|`` and ``|x_right - x_medial|`` at the
      medial nodes, interpolated linearly along the segment), and ``d/R`` is
      clamped to [0, 1];
    - ``theta`` in [0, pi/2] is the angle between the spring and the local medial
      tangent (``atan2(|s x t|, |s . t|)``).

    The left side is lengthened and the right side shortened::

        r_ij = ((d/R_1) (1 - 2 theta/pi) (K - 1) + 1) r_ij_old       left  (eq. 7)
        r_ij = ((d/R_2) (1 - 2 theta/pi) (1/K - 1) + 1) r_ij_old     right (eq. 8)

    so springs parallel to the axis near the boundary change most, springs on
    the axis (stretch, hinge) and across it (thickness) hardly at all. The
    resulting curvature: with K > 1 the left side grows and the right side
    shrinks, so the medial axis curves toward the right (shortened) side;
    ``amplitude=1/K`` gives the mirror image. The bent part is close to a
    circular arc that turns by about ``arc (K - 1/K) / w`` radians, for a
    ribbon of width w and an arc of length ``arc`` inside the region (boundary
    fibres at +-w/2 lengthened by K and shortened by 1/K): on the template
    ribbon (w = 40, R = 50, arc ~ 100 px) K = 1.2 turns it by 54 degrees and
    K = 1.5 by 122 (formula: 53 and 119; ``results/operators/bend_curvature.png``).

    The factor does not depend on C and R except through the region
    membership, so its gradient with respect to them is zero.

    Parameters
    ----------
    mesh : Mesh
        Needs one left and one right node per medial node (a ladder mesh).
    center : (2,) float, (row, col) pixels
    radius : float, pixels, > 0
    amplitude : float, > 0
        K; 1 leaves the mesh unchanged.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=21)
    >>> curved = jm.bend(mesh, center=(128.0, 128.0), radius=50.0, amplitude=1.3)
    """
    dt, c, r, k = _region_args(mesh, "bend", center, radius, amplitude)
    hl, hr = _half_widths(mesh, "bend")
    xi, xj = _endpoints(mesh)
    fr = medial_frame(mesh, 0.5 * (xi + xj))
    seg, u = fr["segment"], fr["u"]
    r1 = hl[seg] * (1 - u) + hl[seg + 1] * u
    r2 = hr[seg] * (1 - u) + hr[seg + 1] * u
    off = fr["offset"]
    d = jnp.abs(off)
    left = off > 0
    half = jnp.where(left, r1, r2)
    okh = half > 0
    ratio = jnp.where(okh, jnp.clip(d / jnp.where(okh, half, 1.0), 0.0, 1.0), 0.0)
    theta = _line_angle(xj - xi, fr["tangent"])
    gain = jnp.where(left, k - 1.0, 1.0 / k - 1.0)
    factor = ratio * (1.0 - 2.0 * theta / jnp.pi) * gain + 1.0
    return _apply(mesh, region_mask(mesh, c, r), factor)


def taper(mesh: Mesh, *, center, radius, amplitude, direction=None) -> Mesh:
    """Localized tapering (paper eq. 9-10, Fig. 7).

    Paper Fig. 7 is not available; this is the geometry used here. The base is
    the line through C perpendicular to the direction D; by default D is the
    local medial tangent (the tangent of the medial segment closest to C,
    pointing from ``medial[0]`` toward ``medial[-1]``). For each spring with an
    endpoint within R of C, ``d`` is the distance of its midpoint from the base,
    clamped to R (so ``R_1 = R_2 = R``). Springs on the +D side grow, those on
    the -D side shrink::

        r_ij = ((d/R) (K - 1) + 1) r_ij_old        +D side  (eq. 9)
        r_ij = ((d/R) (1/K - 1) + 1) r_ij_old      -D side  (eq. 10)

    With K > 1 the object widens (and lengthens) progressively along D across
    the region and narrows on the other side: the width profile is monotone
    across the region. The factor is 1 on the base, so it is continuous there.

    Parameters
    ----------
    mesh : Mesh
    center : (2,) float, (row, col) pixels
        C, a point of the base.
    radius : float, pixels, > 0
    amplitude : float, > 0
    direction : (2,) float, (row, col), or None
        D, nonzero; None for the local medial tangent at C.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=21)
    >>> wedge = jm.taper(mesh, center=(128.0, 128.0), radius=110.0, amplitude=1.5)
    """
    dt, c, r, k = _region_args(mesh, "taper", center, radius, amplitude)
    if direction is None:
        dvec = medial_frame(mesh, c[None])["tangent"][0]
    else:
        dvec = _direction(direction, "direction", "taper", dt)
    nrm = safe_norm(dvec)
    dhat = dvec / jnp.where(nrm > 0, nrm, 1.0)
    xi, xj = _endpoints(mesh)
    along = jnp.sum((0.5 * (xi + xj) - c[None]) * dhat[None], -1)
    w = jnp.minimum(jnp.abs(along), r) / r
    gain = jnp.where(along > 0, k - 1.0, 1.0 / k - 1.0)
    return _apply(mesh, region_mask(mesh, c, r), w * gain + 1.0)


def scale(mesh: Mesh, *, factor) -> Mesh:
    """Global scaling by spring actuation (paper sec. 3.3): ``r_ij = S r_ij_old`` for every spring.

    After :func:`actuate` the mesh is the same shape scaled by S about a point
    (lengths by S, areas by S^2).

    Parameters
    ----------
    mesh : Mesh
    factor : float
        S > 0.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> bigger = jm.scale(jm.ribbon(n_medial=21), factor=1.5)
    """
    _check_mesh(mesh, "scale")
    s = _scalar(factor, "factor", "scale", mesh.rest.dtype)
    return dataclasses.replace(mesh, rest=s * mesh.rest)


