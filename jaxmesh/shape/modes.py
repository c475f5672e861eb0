"""Statistical actuation in JAX (paper eq. 15): mode weights -> rest lengths, projection, bounds, prior.

A :class:`ModeBasis` holds the active regional models as pytree constants; :func:`rest_lengths`
turns weights and a scale into the rest lengths of every spring (modelled springs from
``offset + modes @ w``, boundary and shear springs from the geometry those lengths imply,
:func:`implied_positions`), :func:`project` goes back, :func:`clip_weights` bounds the weights and
:func:`mahalanobis` is the prior. Everything here is pure and jit/vmap/grad-friendly.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import TINY, safe_norm
from ..mesh import is_concrete
from .pca import DEFAULT_BOUND, normalise_lengths, unit_lengths

__all__ = ["HINGE_H0", "ModeBasis", "check_weights", "clip_weights", "hinge_sqrt", "implied_positions", "mahalanobis",
           "medial_length_np", "medial_log_scale", "modelled_lengths", "project", "reference_angles", "rest_lengths",
           "turn_signs", "wrap_angle"]


def medial_length_np(x, m):
    med = np.asarray(x, np.float64)[:m]
    return float(np.sum(np.linalg.norm(np.diff(med, axis=0), axis=1)))


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def reference_angles(x, m):
    """Turn signs (M-2,), left/right thickness angles relative to the medial tangent (M,), from positions."""
    x = np.asarray(x, np.float64)
    med, lef, rig = x[:m], x[m:2 * m], x[2 * m:3 * m]
    seg = np.diff(med, axis=0)
    theta = np.arctan2(-seg[:, 0], seg[:, 1])  # display angle: X = col, Y = -row
    turn = wrap_angle(np.diff(theta))
    sign = np.where(turn >= 0, 1.0, -1.0)
    tan = np.concatenate([theta[:1], theta[:-1] + 0.5 * turn, theta[-1:]])

    def ang(p):
        d = p - med
        return wrap_angle(np.arctan2(-d[:, 0], d[:, 1]) - tan)

    return sign, ang(lef), ang(rig)


#: Below this ``h = sin^2(turn / 2)`` (turns under ``2 arcsin(sqrt(HINGE_H0))``, about 1.15 degrees)
#: :func:`hinge_sqrt` is the C1 quadratic instead of the square root.
HINGE_H0 = 1e-4


def hinge_sqrt(h, h0=HINGE_H0):
    """``sqrt(h)`` for ``h >= h0``; below, the quadratic ``(h / sqrt(h0)) (3/2 - h / (2 h0))``.

    The quadratic is 0 at 0 and meets the square root with the same value and slope at ``h0``,
    so the function is C1 with a finite slope ``1.5 / sqrt(h0)`` at ``h = 0`` (``h >= 0``).
    """
    h0 = float(h0)
    r0 = float(np.sqrt(h0))  # Python floats: weakly typed, so a float32 h stays float32
    root = jnp.sqrt(jnp.where(h >= h0, h, h0))
    return jnp.where(h >= h0, root, (h / r0) * (1.5 - h / (2.0 * h0)))


def implied_positions(r, turn_sign, phi_left, phi_right):
    """Node positions implied by modelled lengths (the geometry behind boundary and shear rest lengths).

    The medial chain is built from the stretch lengths and the turning angles
    ``|tau_k| = pi - alpha_k`` with ``cos alpha_k = (S_k^2 + S_{k+1}^2 -
    B_k^2) / (2 S_k S_{k+1})`` (law of cosines, clamped to a valid triangle),
    signed by ``turn_sign``; boundary node ``l_k = m_k + TL_k (cos, sin)(tan_k +
    phi_left_k)`` (display angles), and likewise on the right, with ``tan_k`` the
    medial tangent (the bisector at interior nodes). The frame is arbitrary
    (``m_0`` at the origin, the first segment along +col).

    Parameters
    ----------
    r : (4M-3,) float
        Modelled lengths ``[S (M-1), B (M-2), TL (M), TR (M)]``, any unit.
    turn_sign : (M-2,) float
        +1 (counterclockwise as displayed) or -1 per interior medial node.
    phi_left, phi_right : (M,) float
        Angles of the thickness springs from the medial tangent, radians.

    Returns
    -------
    (3M, 2) float
        ``(row, col)`` positions, medial then left then right, in the unit of ``r``.

    Notes
    -----
    A length cannot carry the sign of a turn; near a straight hinge the turn
    is ``~ sqrt(S_k + S_{k+1} - B_k)``, so the exact gradient there is unbounded
    (and a guarded square root would give 0 at an exactly straight hinge and a
    near-infinite value just off it). :func:`hinge_sqrt` replaces the square root
    below ``h = HINGE_H0`` (turns under about 1.15 degrees) by the C1 quadratic that
    meets it there, so the turn and its gradient are continuous and finite
    everywhere (at most ``1.5 / sqrt(HINGE_H0)`` per unit of ``h``), exact above the
    band and within 0.2 degrees inside it; the folded end is clamped at ``1 - 1e-12``.
    """
    m = turn_sign.shape[0] + 2
    s = r[: m - 1]
    b = r[m - 1: 2 * m - 3]
    tl = r[2 * m - 3: 3 * m - 3]
    tr = r[3 * m - 3: 4 * m - 3]
    a0, a1 = s[:-1], s[1:]
    den = 2.0 * a0 * a1
    den = jnp.where(den > TINY, den, 1.0)
    cos_alpha = (a0 * a0 + a1 * a1 - b * b) / den
    h = 0.5 * (1.0 + cos_alpha)  # sin^2(tau / 2); >= 0 for a valid triangle, 0 at a straight hinge
    # clamped by where (not clip), so a hinge exactly at a bound keeps its one-sided gradient
    h = jnp.where(h < 0.0, 0.0, jnp.where(h > 1.0 - 1e-12, 1.0 - 1e-12, h))
    turn = 2.0 * jnp.arcsin(hinge_sqrt(h)) * turn_sign
    zero = jnp.zeros((1,), r.dtype)
    theta = jnp.concatenate([zero, jnp.cumsum(turn)])
    px = jnp.concatenate([zero, jnp.cumsum(s * jnp.cos(theta))])
    py = jnp.concatenate([zero, jnp.cumsum(s * jnp.sin(theta))])
    tan = jnp.concatenate([theta[:1], theta[:-1] + 0.5 * turn, theta[-1:]])
    lx, ly = px + tl * jnp.cos(tan + phi_left), py + tl * jnp.sin(tan + phi_left)
    rx, ry = px + tr * jnp.cos(tan + phi_right), py + tr * jnp.sin(tan + phi_right)
    xs = jnp.concatenate([px, lx, rx])
    ys = jnp.concatenate([py, ly, ry])
    return jnp.stack([-ys, xs], axis=1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModeBasis:
    """The active regional models of a :class:`ShapeModel`, as JAX constants (a pytree).

    Made by :meth:`ShapeModel.basis`; every array is a leaf, the choice of
    models is static. ``K`` is the total number of active modes; the weight
    vector ``w`` (K,) is the concatenation of the active models' weights in
    ``keys`` order (``sizes`` modes each; :meth:`unflatten`).

    Attributes
    ----------
    offset : (4M-3,) float
        Normalised modelled lengths at ``w = 0``: the training mean ``rbar``,
        plus any frozen deviations of coarser levels.
    modes : (4M-3, K) float
        Column k: mode k scattered to its model's springs, times the
        combination weights (1 / number of active models of the same level and
        def covering each spring).
    proj : (K, 4M-3) float
        Row k: mode k on its model's springs (orthonormal per model): the
        projection ``w = proj @ (r / s - offset)``.
    lam : (K,) float
        Eigenvalues (variances, normalised units squared), all > 0.
    turn_sign, phi_left, phi_right
        Reference angles of the mean shape (see :func:`implied_positions`).
    springs : (S, 2) int
        The full ladder's springs (for the boundary and shear lengths).
    keys : tuple, static
        Active ``(def, loc, scl)`` keys.
    sizes : tuple of int, static
        Modes per active model.
    """

    offset: Any
    modes: Any
    proj: Any
    lam: Any
    turn_sign: Any
    phi_left: Any
    phi_right: Any
    springs: Any
    keys: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    sizes: tuple = dataclasses.field(default=(), metadata=dict(static=True))

    @property
    def n_medial(self) -> int:
        return int(self.turn_sign.shape[-1]) + 2

    @property
    def n_weights(self) -> int:
        return int(sum(self.sizes))

    def zeros(self):
        """Zero weights, (K,)."""
        return jnp.zeros((self.n_weights,), self.offset.dtype)

    def unflatten(self, w) -> dict:
        """``{key: (n_k,) weights}`` from the flat (K,) vector."""
        out, start = {}, 0
        for key, n in zip(self.keys, self.sizes):
            out[key] = w[start:start + n]
            start += n
        return out

    def flatten(self, weights: dict):
        """The flat (K,) vector from ``{key: weights}`` (missing keys are zero; extra keys are an error)."""
        extra = set(weights) - set(self.keys)
        if extra:
            raise ValueError(f"weights given for models {sorted(extra)} that are not active in this basis; "
                             f"active: {list(self.keys)}")
        parts = []
        for key, n in zip(self.keys, self.sizes):
            if key in weights:
                a = jnp.asarray(weights[key], self.offset.dtype).reshape(-1)
                if a.shape[0] > n:
                    raise ValueError(f"model {key} has {n} modes but {a.shape[0]} weights were given")
                a = jnp.concatenate([a, jnp.zeros((n - a.shape[0],), a.dtype)])
            else:
                a = jnp.zeros((n,), self.offset.dtype)
            parts.append(a)
        return jnp.concatenate(parts) if parts else self.zeros()

    def sigma(self):
        """Standard deviations ``sqrt(lambda)``, (K,)."""
        return jnp.sqrt(self.lam)


def check_weights(basis: ModeBasis, w):
    w = jnp.asarray(w, basis.offset.dtype)
    if w.shape != (basis.n_weights,):
        raise ValueError(f"weights have shape {w.shape}; this basis has {basis.n_weights} modes "
                         f"({dict(zip(basis.keys, basis.sizes))}); use basis.flatten({{key: w}})")
    return w


def modelled_lengths(basis: ModeBasis, w):
    """Normalised modelled lengths ``offset + modes @ w`` (eq. 15), (4M-3,).

    Clamped at 0, and the bend ratios at 1 (a hinge cannot be longer than the
    two stretch springs it spans).
    """
    w = check_weights(basis, w)
    r = basis.offset + basis.modes @ w
    r = jnp.where(r < 0.0, 0.0, r)
    m = basis.n_medial
    b = r[m - 1: 2 * m - 3]
    # where, not minimum: a hinge exactly at the bound (straight) keeps its one-sided gradient
    return jnp.concatenate([r[: m - 1], jnp.where(b > 1.0, 1.0, b), r[2 * m - 3:]])


def turn_signs(x, n_medial: int):
    """Sign (+1 counterclockwise as displayed, -1 clockwise) of the turn at each interior medial node, (M-2,).

    Parameters
    ----------
    x : (N, 2) float, (row, col) pixels
        Positions of a ladder mesh (medial nodes first).
    n_medial : int
    """
    med = x[:n_medial]
    d = med[1:] - med[:-1]
    # cross product in display coordinates (X = col, Y = -row)
    cross = d[:-1, 1] * (-d[1:, 0]) - (-d[:-1, 0]) * d[1:, 1]
    return jnp.where(cross >= 0, 1.0, -1.0).astype(x.dtype)


def rest_lengths(basis: ModeBasis, w, log_scale, turn_sign=None):
    """Rest lengths in px of every spring, from mode weights and a log scale (statistical actuation).

    ``r = exp(log_scale) * [unit_lengths(offset + modes @ w) ; boundary and
    shear lengths of implied_positions(...)]``: eq. 15 on the active models'
    springs, every other modelled spring at the offset (bend springs at their
    hinge ratio times the stretch lengths they span), boundary and shear
    springs re-derived from the implied geometry (module docstring). Pure and differentiable in
    ``w`` and ``log_scale`` (jit/vmap/grad).

    Parameters
    ----------
    basis : ModeBasis
    w : (K,) float
        Mode weights (normalised units; bound them with :func:`clip_weights`).
    log_scale : float
        log of the medial length in px.
    turn_sign : (M-2,) float or None
        Signs of the medial turns for the implied geometry; the mean shape's
        when None. A length cannot carry the sign of a turn, and at nearly
        straight nodes training shapes differ in it: pass
        ``turn_signs(mesh.x, M)`` of the mesh being fitted (or of the sample
        whose lengths were projected) to keep its sense of bending.

    Returns
    -------
    (S,) float
        Rest lengths, px, in the ladder's canonical spring order.
    """
    r = unit_lengths(modelled_lengths(basis, w), basis.n_medial)
    sign = basis.turn_sign if turn_sign is None else jnp.asarray(turn_sign, r.dtype)
    if sign.shape != basis.turn_sign.shape:
        raise ValueError(f"turn_sign has shape {sign.shape}; expected {basis.turn_sign.shape} (one per interior "
                         "medial node)")
    x = implied_positions(r, sign, basis.phi_left, basis.phi_right)
    n_mod = r.shape[0]
    d = x[basis.springs[n_mod:, 0]] - x[basis.springs[n_mod:, 1]]
    other = safe_norm(d, axis=1)
    return jnp.exp(jnp.asarray(log_scale, r.dtype)) * jnp.concatenate([r, other])


def medial_log_scale(basis: ModeBasis, lengths):
    """log of the total stretch length (the medial length in px) of a (S,) length vector."""
    m = basis.n_medial
    return jnp.log(jnp.maximum(jnp.sum(lengths[: m - 1]), TINY))


def project(basis: ModeBasis, lengths, log_scale=None):
    """Mode weights of spring lengths on the active models (orthogonal projection per model).

    ``w = proj @ (normalise_lengths(lengths) - offset)`` with the scale
    ``s = exp(log_scale)``, by default the medial length of ``lengths``. Unclipped: see
    :func:`clip_weights`.

    Parameters
    ----------
    basis : ModeBasis
    lengths : (S,) float, px
        Current (or rest) lengths of a full ladder mesh.
    log_scale : float or None

    Returns
    -------
    w : (K,) float
    log_scale : float
    """
    lengths = jnp.asarray(lengths, basis.offset.dtype)
    n_mod = basis.offset.shape[0]
    if lengths.ndim != 1 or lengths.shape[0] < n_mod:
        raise ValueError(f"project: lengths have shape {lengths.shape}; expected (S,) with S >= {n_mod} "
                         "springs of the model's ladder")
    if log_scale is None:
        log_scale = medial_log_scale(basis, lengths)
    log_scale = jnp.asarray(log_scale, lengths.dtype)
    r, _ = normalise_lengths(lengths, basis.n_medial, log_scale)
    return basis.proj @ (r - basis.offset), log_scale


def clip_weights(basis: ModeBasis, w, bound=DEFAULT_BOUND):
    """Weights clipped to ``+-bound sqrt(lambda)`` (default 3 standard deviations)."""
    w = check_weights(basis, w)
    if is_concrete(bound) and not (np.isfinite(float(bound)) and float(bound) >= 0):
        raise ValueError(f"bound={bound!r} must be a finite number >= 0 (standard deviations)")
    lim = jnp.asarray(bound, w.dtype) * jnp.sqrt(basis.lam)
    return jnp.clip(w, -lim, lim)


def mahalanobis(basis: ModeBasis, w):
    """The shape prior ``sum_k w_k^2 / lambda_k`` over the active modes (0 for an empty basis).

    Every stored lambda is > 0 (degenerate modes are dropped when fitting) and
    the denominator is guarded as well, so this never divides by zero.
    """
    w = check_weights(basis, w)
    lam = jnp.maximum(basis.lam, jnp.finfo(w.dtype).tiny)
    return jnp.sum(w * w / lam)

