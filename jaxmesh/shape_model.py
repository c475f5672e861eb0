"""Hierarchical regional PCA of spring rest lengths (paper sec. 3.4, eq. 11-20) and statistical actuation.

The model is fitted in numpy (:meth:`ShapeModel.fit`); mode weights become rest
lengths in JAX (:func:`rest_lengths`), differentiably, so that a fit can move
along the modes by dynamics (:mod:`jaxmesh.model_fit`) or by autodiff.

Training set
    Corresponding meshes: ladder meshes with the full spring structure of Fig. 9
    and the same ``n_medial`` M (:func:`jaxmesh.mesh_from_mask` makes them from
    masks, all with the same topology). The statistics use each mesh's rest
    lengths (``mesh.rest``; a mesh built from a mask is at rest, so these are its
    spring lengths).

Vectors (eq. 11-13)
    Per deformation type ``def``: ``"S"`` stretch (M - 1 springs ``m_k - m_{k+1}``),
    ``"B"`` bend (M - 2 hinge springs, one per ``(k, k + 2)``, ordered by k),
    ``"TL"`` and ``"TR"`` thickness left and right (M springs ``m_k - l_k`` and
    ``m_k - r_k``), each ordered along the medial axis from ``medial[0]``. In a
    ladder mesh they are the first ``4M - 3`` springs, in this order (the
    "modelled" vector, :data:`DEFS`).

Scale alignment (sec. 3.4: "aligned only with respect to scale")
    Stretch and thickness lengths of every training sample are divided by its
    total medial length ``L_j`` (the sum of its stretch rest lengths), so the
    normalised stretch lengths of every sample, and of the mean, sum to 1. Each
    bend length is aligned by the local scale instead: divided by the two
    stretch lengths its hinge spans, ``b_k = B_k / (S_k + S_{k+1})`` (1 for a
    straight hinge, ``cos(tau/2)`` for equal halves turning by tau). A bend
    spring spans two stretch springs, ``B_k = S_k + S_{k+1} - O(tau^2)``, so with
    the global scale alone its length would carry the stretch variation: on the
    phantom population of ``experiments/figures_pca.py`` (varying splenium
    length) 98 % of the bend variance was that stretch, a bend mode alone
    stretched the mesh past the triangle inequality, and a stretch mode alone
    (bend lengths held) curled it up.
    Lengths are rotation and translation invariant, so nothing else is aligned.
    Actuation undoes it: rest lengths in pixels are ``S = s r_S``, ``TL = s r_TL``,
    ``TR = s r_TR`` and ``B_k = b_k (S_k + S_{k+1})``, with ``s = exp(log_scale)``
    the medial length in px of the mesh being driven (a fitted parameter: the
    scale of the similarity that places the model, then the current medial
    length). So an actuated stretch mode keeps the hinge ratios: the bend
    springs follow the stretch springs they span, and the mesh stretches.

Regions and levels (eq. 15-17)
    For each def with ``N_def`` springs the regions form a documented hierarchy
    (:func:`hierarchy`): level 0 is the whole axis (``loc = 0, scl = N_def``);
    level l has ``scl = ceil(N_def / 2**l)`` and overlapping locations about
    ``scl / 2`` apart, spread evenly from ``loc = 0`` to ``loc = N_def - scl``
    (loc is 0-based, eq. 16: springs ``loc .. loc + scl - 1``). Levels stop
    before ``scl`` falls below ``min_scale`` (default 4).

Statistics (eq. 18-20)
    Each regional model ``(def, loc, scl)`` stores the mean of its springs'
    normalised lengths (``b`` for bend) over the training set (eq. 18), the
    covariance with ``N - 1`` (eq. 20) of the data it models, its eigenvectors and eigenvalues
    (eq. 19, descending) and the variance each explains (``lambda / trace C``).
    Modes with ``lambda <= 1e-6 lambda_max`` (``lambda_max`` the model's largest)
    are dropped, and so are modes at the numerical noise floor (a standard
    deviation ``sqrt(lambda)`` below 1e-9 of the def's RMS mean normalised
    length, e.g. the rounding left by the scale alignment of scaled copies of
    one shape): every stored lambda is > 0, so ``sum w^2 / lambda`` never
    divides by zero. A model has at most ``N - 1`` modes; 2 training meshes are
    enough, 4 or more make sense.

Combining levels (residual hierarchy)
    Level 0 models the centred data. Level l + 1 models the *residual* of
    level l: the data minus the level's reconstruction with its first
    ``n_keep`` modes (the fewest that explain ``keep`` = 90 % of the model's
    variance), the reconstruction of a spring being the mean over the level's
    regions that cover it. Deviations of different levels therefore add with
    no double counting: the coarser levels with their kept modes plus the
    finest with all of its modes reproduce every training sample. A fit activates one level at a
    time (:mod:`jaxmesh.model_fit`), the coarser levels' deviations frozen in the
    basis offset.

Statistical actuation and the combination rule
    :meth:`ShapeModel.basis` selects active models (a static choice) and
    returns a :class:`ModeBasis`, a pytree of constants. With weights ``w`` the
    normalised modelled lengths are ``r = offset + sum_models A_model M_model
    w_model`` (eq. 15 for one model: ``r = rbar + M w`` on that model's springs
    only, every other modelled spring untouched; in pixels a stretch model also
    moves the bend springs that span its springs, at their unchanged hinge
    ratios). Springs shared by several active models of the same level get the
    *mean* of those models' deviations
    (``A`` holds ``1 / (number of active models of that level and def covering
    the spring)``); deviations of different levels add. Weights are bounded to
    ``+-bound sqrt(lambda)``, ``bound = 3`` by default (:data:`DEFAULT_BOUND`;
    every function takes ``bound=`` to override it).

Springs no model covers (boundary and shear)
    They are re-derived from the geometry that the modelled lengths imply
    (:func:`implied_positions`): the medial chain from the stretch lengths and
    the turning angles that the stretch and bend lengths give by the law of
    cosines (the sign of each turn, which a length cannot carry, is the mean
    shape's), and the boundary nodes at the thickness lengths in the mean
    shape's directions relative to the medial tangent. So boundary and shear
    springs never fight the modes: with consistent lengths the mesh has a
    zero-energy equilibrium, the implied geometry. The turn signs are the mean
    shape's by default; a fit passes those of the mesh it drives, and a
    projected sample its own (:func:`turn_signs`), since at nearly straight
    nodes samples differ in them. Bend ratios are clamped at 1 (a straight
    hinge); a ratio past the folded limit is clamped for the geometry (turn
    pi), the bend spring keeping its modelled length.

Placing the model on an image
    The model stores the mean node positions (generalised Procrustes mean of the
    training meshes, each normalised to unit medial length, rotation-aligned).
    :meth:`ShapeModel.place` fits the least-squares similarity (Umeyama, no
    reflection) from the mean shape to a target mesh (or to the mesh of an init
    mask) and returns the mean mesh at that pose with rest lengths
    ``s * implied(rbar)``: a model trained at 1 mm/px placed on a 2 mm/px image
    gets rest lengths half as long.

Everything in JAX here (:func:`rest_lengths`, :func:`project`,
:func:`clip_weights`, :func:`mahalanobis`, :func:`implied_positions`) is pure,
jit/vmap/grad-friendly, with weights as arrays and the statistics as pytree
leaves. Lengths are pixels; positions ``(row, col)`` pixels.
"""

from __future__ import annotations

import dataclasses
import io as _io
import json
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .mesh import Ladder, Mesh, SpringKind, _ladder_table, is_concrete

__all__ = [
    "DEFAULT_BOUND",
    "DEFS",
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "ModeBasis",
    "Placement",
    "RegionalModel",
    "ShapeModel",
    "clip_weights",
    "def_slices",
    "hierarchy",
    "implied_positions",
    "load_model",
    "mahalanobis",
    "mask_files",
    "modelled_lengths",
    "normalise_lengths",
    "project",
    "rest_lengths",
    "similarity_fit",
    "train_from_masks",
    "turn_signs",
    "unit_lengths",
]

#: Deformation types (paper eq. 11-13), in the order of the modelled vector.
DEFS = ("S", "B", "TL", "TR")
DEF_KINDS = {"S": SpringKind.STRETCH, "B": SpringKind.BEND, "TL": SpringKind.THICKNESS_LEFT,
             "TR": SpringKind.THICKNESS_RIGHT}
#: Default weight bound, in standard deviations: ``|w_k| <= 3 sqrt(lambda_k)``.
DEFAULT_BOUND = 3.0
MODEL_FORMAT = "jaxmesh.shape_model"
MODEL_FORMAT_VERSION = 1

_REL_DROP = 1e-6  # modes with lambda <= _REL_DROP * lambda_max are dropped (issue rule)
_NOISE = 1e-9  # and those with sqrt(lambda) <= _NOISE * (RMS mean normalised length of the def): numerical zero
_TINY = 1e-30
_FULL_KINDS = tuple(int(k) for k in SpringKind)


# ---------------------------------------------------------------------------------------------
# layout of the modelled vector and the hierarchy
# ---------------------------------------------------------------------------------------------
def def_sizes(n_medial: int) -> dict:
    """Springs per deformation type for M medial nodes: S M-1, B M-2, TL M, TR M."""
    m = int(n_medial)
    return {"S": m - 1, "B": m - 2, "TL": m, "TR": m}


def def_slices(n_medial: int) -> dict:
    """Slices of each deformation type in the modelled vector (the first 4M-3 springs of a full ladder)."""
    out, start = {}, 0
    for d, n in def_sizes(n_medial).items():
        out[d] = slice(start, start + n)
        start += n
    return out


def normalise_lengths(lengths, n_medial: int, log_scale=None):
    """Scale-aligned modelled vector of a length vector (pure jnp or numpy; see the module docstring).

    Parameters
    ----------
    lengths : (..., S) float, px
        Lengths of a full ladder mesh (at least its first 4M-3 springs).
    n_medial : int
    log_scale : float or None
        log of the scale s; by default the medial length (sum of the stretch lengths).

    Returns
    -------
    r : (..., 4M-3) float
        ``[S / s, B_k / (S_k + S_{k+1}), TL / s, TR / s]``.
    log_scale : float
    """
    xp = jnp if isinstance(lengths, jax.Array) or not is_concrete(lengths) else np
    m = int(n_medial)
    r = lengths[..., : 4 * m - 3]
    st = r[..., : m - 1]
    if log_scale is None:
        log_scale = xp.log(xp.maximum(xp.sum(st, axis=-1), _TINY))
    inv = xp.exp(-xp.asarray(log_scale))[..., None]
    span = st[..., :-1] + st[..., 1:]
    b = r[..., m - 1: 2 * m - 3] / xp.where(span > _TINY, span, 1.0)
    return xp.concatenate([st * inv, b, r[..., 2 * m - 3:] * inv], axis=-1), log_scale


def unit_lengths(r, n_medial: int):
    """Lengths at unit scale from a normalised modelled vector: bend ``B_k = b_k (S_k + S_{k+1})`` (pure jnp)."""
    m = int(n_medial)
    st = r[..., : m - 1]
    b = r[..., m - 1: 2 * m - 3] * (st[..., :-1] + st[..., 1:])
    return jnp.concatenate([st, b, r[..., 2 * m - 3:]], axis=-1)


def hierarchy(n: int, *, min_scale: int = 4, n_levels: int | None = None) -> list[list[tuple[int, int]]]:
    """Regions ``(loc, scl)`` of each level for a deformation type with ``n`` springs.

    Level 0 is ``[(0, n)]``. Level l has ``scl = ceil(n / 2**l)`` and
    ``ceil((n - scl) / ceil(scl / 2)) + 1`` locations spread evenly from 0 to
    ``n - scl`` (neighbours overlap by about half a region). Levels stop before
    ``scl < min_scale`` (or after ``n_levels``). loc is 0-based; a region covers
    springs ``loc .. loc + scl - 1`` (eq. 16).
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"hierarchy needs n >= 1 springs, got {n}")
    if int(min_scale) < 1:
        raise ValueError(f"min_scale={min_scale!r} must be >= 1")
    levels = [[(0, n)]]
    level = 1
    while n_levels is None or level < int(n_levels):
        scl = -(-n // (2 ** level))
        if scl < int(min_scale) or scl >= levels[-1][0][1]:
            break
        step = -(-scl // 2)
        count = -(-(n - scl) // step) + 1
        locs = sorted({int(round(v)) for v in np.linspace(0, n - scl, count)})
        levels.append([(loc, scl) for loc in locs])
        level += 1
    return levels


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
        Acts on (row, col) column vectors; ``rot = jm.rotation_matrix(angle)``.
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


def _medial_length_np(x, m):
    med = np.asarray(x, np.float64)[:m]
    return float(np.sum(np.linalg.norm(np.diff(med, axis=0), axis=1)))


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _reference_angles(x, m):
    """Turn signs (M-2,), left/right thickness angles relative to the medial tangent (M,), from positions."""
    x = np.asarray(x, np.float64)
    med, lef, rig = x[:m], x[m:2 * m], x[2 * m:3 * m]
    seg = np.diff(med, axis=0)
    theta = np.arctan2(-seg[:, 0], seg[:, 1])  # display angle: X = col, Y = -row
    turn = _wrap(np.diff(theta))
    sign = np.where(turn >= 0, 1.0, -1.0)
    tan = np.concatenate([theta[:1], theta[:-1] + 0.5 * turn, theta[-1:]])

    def ang(p):
        d = p - med
        return _wrap(np.arctan2(-d[:, 0], d[:, 1]) - tan)

    return sign, ang(lef), ang(rig)


# ---------------------------------------------------------------------------------------------
# JAX: implied geometry, rest lengths, projection, bounds, prior
# ---------------------------------------------------------------------------------------------
def _safe_sqrt(h):
    ok = h > _TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, h, 1.0)), 0.0)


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
    is ``~ sqrt(S_k + S_{k+1} - B_k)``, so its gradient there is unbounded. The
    square root is guarded (value and gradient 0 at an exactly straight hinge)
    and the folded end is clamped at ``1 - 1e-12``, so gradients stay finite.
    """
    m = turn_sign.shape[0] + 2
    s = r[: m - 1]
    b = r[m - 1: 2 * m - 3]
    tl = r[2 * m - 3: 3 * m - 3]
    tr = r[3 * m - 3: 4 * m - 3]
    a0, a1 = s[:-1], s[1:]
    den = 2.0 * a0 * a1
    den = jnp.where(den > _TINY, den, 1.0)
    cos_alpha = (a0 * a0 + a1 * a1 - b * b) / den
    h = jnp.clip(0.5 * (1.0 + cos_alpha), 0.0, 1.0 - 1e-12)  # sin^2(tau / 2)
    turn = 2.0 * jnp.arcsin(_safe_sqrt(h)) * turn_sign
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


def _check_weights(basis: ModeBasis, w):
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
    w = _check_weights(basis, w)
    r = jnp.maximum(basis.offset + basis.modes @ w, 0.0)
    m = basis.n_medial
    return jnp.concatenate([r[: m - 1], jnp.minimum(r[m - 1: 2 * m - 3], 1.0), r[2 * m - 3:]])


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
    sq = jnp.sum(d * d, axis=1)
    ok = sq > _TINY
    other = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return jnp.exp(jnp.asarray(log_scale, r.dtype)) * jnp.concatenate([r, other])


def medial_log_scale(basis: ModeBasis, lengths):
    """log of the total stretch length (the medial length in px) of a (S,) length vector."""
    m = basis.n_medial
    return jnp.log(jnp.maximum(jnp.sum(lengths[: m - 1]), _TINY))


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
    w = _check_weights(basis, w)
    if is_concrete(bound) and not (np.isfinite(float(bound)) and float(bound) >= 0):
        raise ValueError(f"bound={bound!r} must be a finite number >= 0 (standard deviations)")
    lim = jnp.asarray(bound, w.dtype) * jnp.sqrt(basis.lam)
    return jnp.clip(w, -lim, lim)


def mahalanobis(basis: ModeBasis, w):
    """The shape prior ``sum_k w_k^2 / lambda_k`` over the active modes (0 for an empty basis).

    Every stored lambda is > 0 (degenerate modes are dropped when fitting) and
    the denominator is guarded as well, so this never divides by zero.
    """
    w = _check_weights(basis, w)
    lam = jnp.maximum(basis.lam, jnp.finfo(w.dtype).tiny)
    return jnp.sum(w * w / lam)


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RegionalModel:
    """One deformation-, location- and scale-specific PCA (eq. 15-20).

    Attributes
    ----------
    kind : str
        ``"S"``, ``"B"``, ``"TL"`` or ``"TR"``.
    loc, scl : int
        Springs ``loc .. loc + scl - 1`` of that type (0-based, eq. 16).
    level : int
        Level of the hierarchy (0: the whole axis).
    mean : (scl,) float
        Mean normalised length of its springs over the training set (eq. 18).
    eigenvalues : (K,) float
        Eigenvalues of the covariance (eq. 19-20) of the data this model
        describes (level 0: the lengths; finer levels: the residual of the
        coarser level), descending, all > 0.
    modes : (scl, K) float
        Orthonormal eigenvectors, columns (the columns of M in eq. 15).
    explained : (K,) float
        Variance explained by each mode, ``lambda / trace C``.
    total_variance : float
        ``trace C`` of the modelled data (normalised units squared).
    region_variance : float
        Trace of the covariance of the raw normalised lengths in the region.
    n_keep : int
        Modes this level explains before handing the residual to the next one.
    """

    kind: str
    loc: int
    scl: int
    level: int
    mean: np.ndarray
    eigenvalues: np.ndarray
    modes: np.ndarray
    explained: np.ndarray
    total_variance: float
    region_variance: float
    n_keep: int

    @property
    def key(self) -> tuple:
        return (self.kind, self.loc, self.scl)

    @property
    def n_modes(self) -> int:
        return int(self.eigenvalues.shape[0])


@dataclasses.dataclass(frozen=True)
class Placement:
    """The model placed on a target (:meth:`ShapeModel.place`).

    Attributes
    ----------
    mesh : Mesh
        The mean shape (its rest geometry, :attr:`ShapeModel.rest_shape`) at the
        fitted pose, at rest with rest lengths ``s * implied(rbar)`` px.
    scale : float
        The similarity's scale ``s``: the placed mean shape's medial length, px.
    log_scale : float
        ``log(scale)``.
    angle : float
        Rotation of the mean shape, radians counterclockwise as displayed.
    translation : (2,) float
        ``(row, col)`` px: ``x = s R(angle) xbar + translation``.
    rms : float
        RMS distance (px) between the similarity-mapped mean node positions and the target mesh's nodes.
    """

    mesh: Mesh
    scale: float
    log_scale: float
    angle: float
    translation: np.ndarray
    rms: float


def _key(key) -> tuple:
    if not (isinstance(key, (tuple, list)) and len(key) == 3 and key[0] in DEFS):
        raise ValueError(f"model key {key!r} must be (def, loc, scl) with def one of {DEFS}, e.g. ('S', 0, 29)")
    return (str(key[0]), int(key[1]), int(key[2]))


def _check_training_mesh(mesh, i, m_ref):
    if not isinstance(mesh, Mesh):
        raise ValueError(f"training item {i} is a {type(mesh).__name__}, not a jm.Mesh; pass meshes "
                         "(jm.mesh_from_mask makes them from masks)")
    lay = mesh.layout
    if mesh.x.ndim != 2 or lay is None or tuple(lay.kinds) != _FULL_KINDS:
        raise ValueError(f"training mesh {i} is not a single ladder mesh with the full spring structure; "
                         "build it with jm.mesh_from_mask or jm.from_medial(structure='full')")
    if m_ref is not None and lay.n_medial != m_ref:
        raise ValueError(f"training mesh {i} has n_medial={lay.n_medial} but mesh 0 has {m_ref}; corresponding "
                         "meshes need the same n_medial")
    rest = np.asarray(mesh.rest, np.float64)
    x = np.asarray(mesh.x, np.float64)
    if not (np.all(np.isfinite(rest)) and np.all(np.isfinite(x))):
        raise ValueError(f"training mesh {i} has NaN/inf positions or rest lengths")
    if lay.n_medial < 4:
        raise ValueError(f"training mesh {i} has n_medial={lay.n_medial}; a shape model needs n_medial >= 4")
    return lay.n_medial


def _pca(data, floor):
    """Mean, eigenvalues (desc, > max(1e-6 lmax, floor)), modes, explained, trace of eq. 20's covariance."""
    n = data.shape[0]
    mu = data.mean(axis=0)  # eq. 18
    c = data - mu
    cov = c.T @ c / (n - 1)  # eq. 20
    cov = 0.5 * (cov + cov.T)
    lam, vec = np.linalg.eigh(cov)  # eq. 19
    order = np.argsort(lam)[::-1]
    lam, vec = lam[order], vec[:, order]
    total = float(np.trace(cov))
    lmax = float(lam[0]) if lam.size else 0.0
    keep = (lam > _REL_DROP * lmax) & (lam > floor) & (lam > 0)
    keep[min(n - 1, lam.size):] = False  # rank <= N - 1
    lam, vec = lam[keep], vec[:, keep]
    # a deterministic sign: the largest-magnitude entry of each mode is positive
    if vec.size:
        idx = np.argmax(np.abs(vec), axis=0)
        vec = vec * np.sign(vec[idx, np.arange(vec.shape[1])])[None, :]
    explained = lam / total if total > 0 else np.zeros_like(lam)
    return mu, lam, vec, explained, total


def _n_keep(explained, keep):
    if explained.size == 0:
        return 0
    frac = np.cumsum(explained) / max(float(np.sum(explained)), _TINY)
    return int(min(np.searchsorted(frac, keep - 1e-12) + 1, explained.size))


class ShapeModel:
    """Hierarchical regional PCA of spring rest lengths (paper sec. 3.4). See the module docstring.

    Build with :meth:`fit`, save with :meth:`save`, read with :func:`load_model`.

    Attributes
    ----------
    n_medial : int
    mean_lengths : (4M-3,) float
        Training mean of the normalised modelled lengths ``rbar``.
    mean_shape : (3M, 2) float
        Mean node positions, unit medial length, centred at the origin, (row, col).
    models : dict
        ``{(def, loc, scl): RegionalModel}`` in level order.
    template : dict
        The meshes' topology and constants (``n_medial``, ``kinds``,
        ``n_springs``, ``ks``, ``kd``, ``mass``) and how they were made (``meshing``).
    training : dict
        ``n`` samples, their ``medial_lengths_px``, ``names`` and ``skipped`` (file, reason).
    keep, min_scale
        Hierarchy options used by :meth:`fit`.
    """

    def __init__(self, *, n_medial, mean_lengths, mean_shape, models, template, training, keep, min_scale):
        self.n_medial = int(n_medial)
        self.mean_lengths = np.asarray(mean_lengths, np.float64)
        self.mean_shape = np.asarray(mean_shape, np.float64)
        self.models = dict(models)
        self.template = dict(template)
        self.training = dict(training)
        self.keep = float(keep)
        self.min_scale = int(min_scale)
        self._ref = _reference_angles(self.mean_shape, self.n_medial)
        self._rest_shape = None

    # -- fitting -------------------------------------------------------------------------------
    @classmethod
    def fit(cls, meshes, *, keep: float = 0.9, min_scale: int = 4, n_levels: int | None = None,
            names=None, meshing: dict | None = None) -> ShapeModel:
        """Fit the hierarchical regional PCA to corresponding training meshes (numpy, float64).

        Parameters
        ----------
        meshes : sequence of Mesh
            At least 2 ladder meshes with the full spring structure and the same
            n_medial (4 or more recommended). They are not modified.
        keep : float
            Fraction of each model's variance its level explains (with its
            first ``n_keep`` modes) before the residual goes to the next level.
        min_scale : int
            Smallest region, in springs.
        n_levels : int or None
            At most this many levels (None: down to ``min_scale``).
        names : sequence of str or None
            Names of the samples (e.g. mask file names), kept in the model file.
        meshing : dict or None
            How the meshes were made (kept in the template description).

        Returns
        -------
        ShapeModel
        """
        meshes = list(meshes)
        if len(meshes) < 2:
            raise ValueError(f"ShapeModel.fit needs at least 2 training meshes (4 or more recommended), "
                             f"got {len(meshes)}")
        if not 0 < float(keep) <= 1:
            raise ValueError(f"keep={keep!r} must be in (0, 1]")
        m = None
        for i, mesh in enumerate(meshes):
            m = _check_training_mesh(mesh, i, m)
        if names is not None and len(names) != len(meshes):
            raise ValueError(f"names has {len(names)} entries for {len(meshes)} meshes")
        sl = def_slices(m)
        n_mod = 4 * m - 3
        rest = np.stack([np.asarray(mh.rest, np.float64)[:n_mod] for mh in meshes])
        lengths = rest[:, sl["S"]].sum(axis=1)
        if np.any(lengths <= 0) or np.any(rest[:, sl["S"]] <= 0):
            raise ValueError(f"training mesh {int(np.argmin(rest[:, sl['S']].min(axis=1)))} has a zero stretch "
                             "length; remesh it")
        data, _ = normalise_lengths(rest, m)  # scale alignment (eq. 11-13 vectors, module docstring)
        rbar = data.mean(axis=0)
        models: dict = {}
        for d in DEFS:
            block = data[:, sl[d]]
            resid = block - block.mean(axis=0)
            levels = hierarchy(block.shape[1], min_scale=min_scale, n_levels=n_levels)
            # numerical zero: a standard deviation below 1e-9 of the def's typical normalised length
            floor = (_NOISE * float(np.sqrt(np.mean(block.mean(axis=0) ** 2)))) ** 2
            for level, regions in enumerate(levels):
                recon = np.zeros_like(resid)
                cover = np.zeros(block.shape[1])
                for loc, scl in regions:
                    part = resid[:, loc:loc + scl]
                    mu, lam, vec, expl, total = _pca(part, floor)
                    raw = block[:, loc:loc + scl]
                    raw_c = raw - raw.mean(axis=0)
                    nk = _n_keep(expl, keep)
                    models[(d, loc, scl)] = RegionalModel(
                        kind=d, loc=loc, scl=scl, level=level, mean=raw.mean(axis=0), eigenvalues=lam, modes=vec,
                        explained=expl, total_variance=total,
                        region_variance=float(np.sum(raw_c * raw_c) / (len(meshes) - 1)), n_keep=nk)
                    w = (part - mu) @ vec[:, :nk]
                    recon[:, loc:loc + scl] += mu + w @ vec[:, :nk].T
                    cover[loc:loc + scl] += 1
                resid = resid - recon / cover[None, :]
        # mean shape: generalised Procrustes (rotation only) of unit-medial-length meshes
        shapes = []
        for mh in meshes:
            x = np.asarray(mh.x, np.float64)
            x = (x - x.mean(axis=0)) / _medial_length_np(x, m)
            shapes.append(x)
        ref = shapes[0]
        mean = ref
        for _ in range(20):
            aligned = [(similarity_fit(x, mean, scale=False)[1] @ x.T).T for x in shapes]
            new = np.mean(aligned, axis=0)
            new = new - new.mean(axis=0)
            new = new / _medial_length_np(new, m)
            rot = similarity_fit(new, ref, scale=False)[1]
            new = (rot @ new.T).T
            if np.max(np.abs(new - mean)) < 1e-13:
                mean = new
                break
            mean = new
        first = meshes[0]
        template = {
            "type": "ladder",
            "n_medial": m,
            "kinds": list(_FULL_KINDS),
            "n_springs": int(first.n_springs),
            "ks": np.asarray(first.ks, np.float64).tolist(),
            "kd": np.asarray(first.kd, np.float64).tolist(),
            "mass": np.asarray(first.mass, np.float64).tolist(),
            "node_order": "medial 0..M-1, left M..2M-1, right 2M..3M-1, each along the medial axis",
            "meshing": dict(meshing or {}),
        }
        training = {
            "n": len(meshes),
            "medial_lengths_px": lengths.tolist(),
            "names": [str(n) for n in names] if names is not None else [],
            "skipped": [],
        }
        return cls(n_medial=m, mean_lengths=rbar, mean_shape=mean, models=models, template=template,
                   training=training, keep=keep, min_scale=min_scale)

    # -- access ---------------------------------------------------------------------------------
    def __getitem__(self, key) -> RegionalModel:
        key = _key(key)
        if key not in self.models:
            raise KeyError(f"no regional model {key}; available for {key[0]}: "
                           f"{[k for k in self.models if k[0] == key[0]]}")
        return self.models[key]

    @property
    def n_levels(self) -> int:
        return 1 + max(mdl.level for mdl in self.models.values())

    def keys(self, kind=None, level=None) -> list:
        """Model keys ``(def, loc, scl)``, optionally of one def and/or one level."""
        return [k for k, mdl in self.models.items()
                if (kind is None or k[0] == kind) and (level is None or mdl.level == level)]

    def whole(self, kind) -> tuple:
        """The level-0 key of ``kind`` (the whole medial axis)."""
        return self.keys(kind, 0)[0]

    def find(self, kind, level, fraction) -> tuple:
        """The key of ``kind`` at ``level`` whose region centre is nearest to ``fraction`` of the axis (0..1)."""
        keys = self.keys(kind, level)
        if not keys:
            raise ValueError(f"the model has no level {level} for {kind}; it has {self.n_levels} levels")
        n = def_sizes(self.n_medial)[kind]
        return min(keys, key=lambda k: abs((k[1] + 0.5 * k[2]) / n - float(fraction)))

    @property
    def rest_shape(self):
        """The implied geometry of the mean lengths rbar, rigidly aligned to the mean shape, (3M, 2).

        At rest with rest lengths ``rbar`` (boundary and shear re-derived), unit
        medial length: the equilibrium of statistical actuation at w = 0. See
        the notes of :meth:`place` for how it differs from the mean node positions.
        """
        if self._rest_shape is None:
            sign, phl, phr = self._ref
            r = unit_lengths(jnp.asarray(self.mean_lengths), self.n_medial)
            x = np.asarray(implied_positions(r, jnp.asarray(sign), jnp.asarray(phl), jnp.asarray(phr)),
                           np.float64)  # JAX's default float
            _, rot, t, _ = similarity_fit(x, self.mean_shape, scale=False)
            self._rest_shape = x @ rot.T + t
        return self._rest_shape

    @property
    def reference_angles(self):
        """Turn signs and thickness angles of the mean shape (see :func:`implied_positions`)."""
        return self._ref

    # -- numpy encode / decode -------------------------------------------------------------------
    def normalise(self, lengths):
        """(4M-3,) normalised modelled lengths and the medial length (px) of a (S,) length vector."""
        r = np.asarray(lengths, np.float64)
        n_mod = 4 * self.n_medial - 3
        if r.ndim != 1 or r.shape[0] < n_mod:
            raise ValueError(f"lengths have shape {r.shape}; expected (S,) springs of a ladder with "
                             f"n_medial={self.n_medial}")
        out, log_s = normalise_lengths(r, self.n_medial)
        return out, float(np.exp(log_s))

    def encode(self, lengths, *, modes: str = "kept") -> dict:
        """Hierarchical weights of a length vector: level by level, each level on the previous residual.

        ``modes="kept"`` uses each model's ``n_keep`` modes at every level but
        the finest, where all are used; ``"all"`` uses all modes everywhere (on
        level 0 alone this reproduces any training sample). Returns ``{key: w}``
        (numpy), combined with :meth:`decode`.
        """
        r, _ = self.normalise(lengths)
        resid = r - self.mean_lengths
        sl = def_slices(self.n_medial)
        out = {}
        for level in range(self.n_levels):
            finest = level == self.n_levels - 1
            recon = np.zeros_like(resid)
            cover = np.zeros_like(resid)
            for key in self.keys(level=level):
                mdl = self.models[key]
                off = sl[key[0]].start + key[1]
                k = mdl.n_modes if (modes == "all" or finest) else mdl.n_keep
                seg = slice(off, off + key[2])
                w = mdl.modes[:, :k].T @ resid[seg]
                out[key] = w
                recon[seg] += mdl.modes[:, :k] @ w
                cover[seg] += 1
            resid = resid - recon / np.maximum(cover, 1)
            if modes == "all":
                break
        return out

    def decode(self, weights: dict):
        """Normalised modelled lengths ``rbar + sum`` of the models' deviations (combination rule), (4M-3,)."""
        r = self.mean_lengths.copy()
        sl = def_slices(self.n_medial)
        groups: dict = {}
        for key, w in weights.items():
            key = _key(key)
            mdl = self[key]
            groups.setdefault((mdl.level, key[0]), []).append((key, np.asarray(w, np.float64)))
        for (_, d), items in groups.items():
            dev = np.zeros(def_sizes(self.n_medial)[d])
            cover = np.zeros_like(dev)
            for key, w in items:
                mdl = self.models[key]
                if w.shape[0] > mdl.n_modes:
                    raise ValueError(f"model {key} has {mdl.n_modes} modes but {w.shape[0]} weights were given")
                dev[key[1]:key[1] + key[2]] += mdl.modes[:, :w.shape[0]] @ w
                cover[key[1]:key[1] + key[2]] += 1
            r[sl[d]] += dev / np.maximum(cover, 1)
        return r

    # -- JAX basis --------------------------------------------------------------------------------
    def basis(self, active=(), *, modes="kept", offset=None, dtype=None) -> ModeBasis:
        """The active regional models as a :class:`ModeBasis` (JAX constants).

        Parameters
        ----------
        active : sequence of keys, or int
            ``(def, loc, scl)`` keys, or a level number (every model of that level).
        modes : "kept", "all" or int
            Modes per model: its ``n_keep``, all stored modes, or at most this many.
        offset : (4M-3,) array-like or None
            Normalised lengths at ``w = 0`` (default ``rbar``; pass
            ``decode(coarser weights)`` to freeze a coarser level).
        dtype : floating dtype or None
        """
        if isinstance(active, (int, np.integer)) and not isinstance(active, bool):
            keys = self.keys(level=int(active))
            if not keys:
                raise ValueError(f"level={active} does not exist; the model has levels 0..{self.n_levels - 1}")
        else:
            keys = [_key(k) for k in active]
        if len(set(keys)) != len(keys):
            raise ValueError(f"active models {keys} contain duplicates")
        for k in keys:
            self[k]
        dtype = jnp.dtype(dtype) if dtype is not None else jnp.zeros(()).dtype
        m = self.n_medial
        n_mod = 4 * m - 3
        sl = def_slices(m)
        cover = {}
        for k in keys:
            c = cover.setdefault((self.models[k].level, k[0]), np.zeros(n_mod))
            c[sl[k[0]].start + k[1]: sl[k[0]].start + k[1] + k[2]] += 1
        cols, rows, lams, sizes = [], [], [], []
        for k in keys:
            mdl = self.models[k]
            if modes == "kept":
                n = mdl.n_keep
            elif modes == "all":
                n = mdl.n_modes
            elif isinstance(modes, (int, np.integer)) and not isinstance(modes, bool) and modes >= 0:
                n = min(int(modes), mdl.n_modes)
            else:
                raise ValueError(f"modes={modes!r} must be 'kept', 'all' or an int >= 0")
            off = sl[k[0]].start + k[1]
            c = cover[(mdl.level, k[0])]
            for j in range(n):
                row = np.zeros(n_mod)
                row[off:off + k[2]] = mdl.modes[:, j]
                rows.append(row)
                col = row.copy()
                col[off:off + k[2]] /= c[off:off + k[2]]
                cols.append(col)
                lams.append(mdl.eigenvalues[j])
            sizes.append(n)
        base = self.mean_lengths if offset is None else np.asarray(offset, np.float64)
        if base.shape != (n_mod,):
            raise ValueError(f"offset has shape {base.shape}; expected ({n_mod},) normalised modelled lengths")
        sign, phl, phr = self._ref
        springs = _ladder_table(m, _FULL_KINDS)[0]
        kk = len(lams)
        return ModeBasis(
            offset=jnp.asarray(base, dtype),
            modes=jnp.asarray(np.stack(cols, axis=1) if kk else np.zeros((n_mod, 0)), dtype),
            proj=jnp.asarray(np.stack(rows) if kk else np.zeros((0, n_mod)), dtype),
            lam=jnp.asarray(np.asarray(lams, np.float64), dtype),
            turn_sign=jnp.asarray(sign, dtype),
            phi_left=jnp.asarray(phl, dtype),
            phi_right=jnp.asarray(phr, dtype),
            springs=jnp.asarray(springs),
            keys=tuple(keys),
            sizes=tuple(sizes),
        )

    # -- placing ------------------------------------------------------------------------------------
    def check_mesh(self, mesh: Mesh):
        """ValueError unless ``mesh`` has this model's ladder template."""
        lay = getattr(mesh, "layout", None)
        if not isinstance(mesh, Mesh) or lay is None or lay.n_medial != self.n_medial or \
                tuple(lay.kinds) != _FULL_KINDS:
            got = "not a jm.Mesh" if not isinstance(mesh, Mesh) else (
                "no ladder layout" if lay is None else f"n_medial={lay.n_medial}, kinds={list(lay.kinds)}")
            raise ValueError(f"the mesh does not match the shape model: the model was trained on full ladder "
                             f"meshes with n_medial={self.n_medial}, the mesh has {got}; mesh the image with "
                             f"n_medial={self.n_medial} or retrain the model")

    def place(self, target, *, at_rest: bool = False, dtype=None) -> Placement:
        """Place the mean shape on a target by a least-squares similarity (Umeyama, no reflection).

        Parameters
        ----------
        target : Mesh or (H, W) mask
            A mesh with this model's template, or a mask (meshed with
            ``jm.mesh_from_mask(mask, n_medial=model.n_medial)``).
        at_rest : bool
            Place :attr:`rest_shape` (the geometry of the mean lengths, at rest)
            instead of the mean node positions.
        dtype : floating dtype or None
            Of the placed mesh (default: the target mesh's, or JAX's default float).

        Returns
        -------
        Placement
            ``(s, R, t)`` is the least-squares similarity from the stored mean
            node positions ``xbar`` onto the target's nodes; ``mesh.x = s R xbar
            + t`` (or ``s R x_rest + t``) and ``mesh.rest = s * implied(rbar)`` px
            (:func:`rest_lengths` at w = 0), so rest lengths scale with the
            target's pixel size.

        Notes
        -----
        The mean of the lengths (eq. 18) is not the lengths of the mean shape:
        near a straight hinge a bend length carries the turn only to second
        order (``B = S_k + S_{k+1} - O(tau^2)``) and training shapes differ in the
        turn's sign there, so the geometry of ``rbar`` (:attr:`rest_shape`) is
        more arched than the Procrustes mean (by about 3 % of the medial length,
        RMS, on the bundled MNI slices). The fit starts from the mean node
        positions, the closest to the data; with ``at_rest=True`` the placed
        mesh is in equilibrium.
        """
        if not isinstance(target, Mesh):
            from .meshing import mesh_from_mask

            meshing = self.template.get("meshing", {})
            target = mesh_from_mask(target, n_medial=self.n_medial, sampling=meshing.get("sampling", "uniform"),
                                    start=meshing.get("start", "max_col"), dtype=dtype)
        self.check_mesh(target)
        dtype = jnp.dtype(dtype) if dtype is not None else target.x.dtype
        tx = np.asarray(target.x, np.float64)
        s, rot, t, angle = similarity_fit(self.mean_shape, tx)
        rms = float(np.sqrt(np.mean(np.sum((s * self.mean_shape @ rot.T + t - tx) ** 2, axis=1))))
        x_rest = s * self.rest_shape @ rot.T + t
        sp = _ladder_table(self.n_medial, _FULL_KINDS)[0]
        rest = np.linalg.norm(x_rest[sp[:, 0]] - x_rest[sp[:, 1]], axis=1)  # = s * implied(rbar)
        x = x_rest if at_rest else s * self.mean_shape @ rot.T + t
        mesh = self.template_mesh(x, rest, dtype=dtype)
        return Placement(mesh=mesh, scale=s, log_scale=math.log(s), angle=angle, translation=t, rms=rms)

    def template_mesh(self, x, rest, *, dtype=None) -> Mesh:
        """A mesh with this model's topology and constants at positions ``x`` (3M, 2) with ``rest`` (S,)."""
        dtype = jnp.dtype(dtype) if dtype is not None else jnp.zeros(()).dtype
        m = self.n_medial
        springs, kind = _ladder_table(m, _FULL_KINDS)
        return Mesh(
            x=jnp.asarray(x, dtype), v=jnp.zeros((3 * m, 2), dtype),
            mass=jnp.asarray(self.template["mass"], dtype), springs=jnp.asarray(springs),
            rest=jnp.asarray(rest, dtype), ks=jnp.asarray(self.template["ks"], dtype),
            kd=jnp.asarray(self.template["kd"], dtype), kind=jnp.asarray(kind),
            medial=jnp.arange(0, m, dtype=jnp.int32), left=jnp.arange(m, 2 * m, dtype=jnp.int32),
            right=jnp.arange(2 * m, 3 * m, dtype=jnp.int32), layout=Ladder(m, _FULL_KINDS))

    # -- files ----------------------------------------------------------------------------------------
    def _header(self) -> dict:
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_FORMAT_VERSION,
            "n_medial": self.n_medial,
            "defs": list(DEFS),
            "scale_alignment": "S, TL, TR divided by the total medial (stretch) rest length, bend by the two "
                               "stretch lengths its hinge spans (b_k = B_k / (S_k + S_k+1)); rest px: "
                               "exp(log_scale) * [S, b_k (S_k + S_k+1), TL, TR]",
            "combination": "mean over active models of the same level and def covering a spring; levels add",
            "default_bound": DEFAULT_BOUND,
            "keep": self.keep,
            "min_scale": self.min_scale,
            "template": self.template,
            "training": self.training,
            "models": [
                {"kind": k[0], "loc": k[1], "scl": k[2], "level": mdl.level, "n_keep": mdl.n_keep,
                 "total_variance": mdl.total_variance, "region_variance": mdl.region_variance}
                for k, mdl in self.models.items()
            ],
        }

    def to_arrays(self) -> dict:
        """Every array of the model file (name -> numpy array), the JSON header under ``"header"``."""
        arrays = {"header": np.array(json.dumps(self._header())), "mean_lengths": self.mean_lengths,
                  "mean_shape": self.mean_shape}
        for (d, loc, scl), mdl in self.models.items():
            p = f"{d}.{loc}.{scl}."
            arrays[p + "mean"] = mdl.mean
            arrays[p + "eigenvalues"] = mdl.eigenvalues
            arrays[p + "modes"] = mdl.modes
            arrays[p + "explained"] = mdl.explained
        return arrays

    def save(self, path) -> Path:
        """Write the model to exactly ``path`` (one ``.npz`` file, whatever its suffix), atomically.

        The file is a numpy ``.npz`` archive: a JSON ``header`` (format
        ``"jaxmesh.shape_model"``, version, template description, training
        provenance, per-model level, n_keep and variances) and float64 arrays
        ``mean_lengths``, ``mean_shape`` and ``{def}.{loc}.{scl}.{mean,
        eigenvalues, modes, explained}``. Nothing is written if any value is
        NaN or inf.
        """
        from .io import atomic_write

        arrays = self.to_arrays()
        for name, a in arrays.items():
            if name != "header" and not np.all(np.isfinite(a)):
                raise ValueError(f"refusing to write a shape model whose {name!r} contains NaN or inf")
        buf = _io.BytesIO()
        np.savez(buf, **arrays)
        with atomic_write(path, "wb") as fh:
            fh.write(buf.getvalue())
        return Path(path)

    def summary(self) -> str:
        """A short text description (levels, models per level, modes, variance explained at level 0)."""
        lines = [f"ShapeModel: {self.training.get('n')} training meshes, n_medial={self.n_medial}, "
                 f"{len(self.models)} regional models in {self.n_levels} levels"]
        for d in DEFS:
            w = self.models[self.whole(d)]
            ex = ", ".join(f"{100 * e:.0f}%" for e in w.explained[:3])
            lines.append(f"  {d:>2}: {len(self.keys(d))} models; whole axis {w.n_modes} modes "
                         f"(first: {ex}), keeps {w.n_keep}")
        return "\n".join(lines)


def mask_files(folder) -> list[Path]:
    """The candidate training masks of a folder: every regular, non-hidden file, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"mask folder {str(folder)!r} does not exist or is not a folder; check the path")
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))


def train_from_masks(paths, *, n_medial: int, sampling: str = "uniform", start="max_col", strict: bool = False,
                     **fit_kw) -> ShapeModel:
    """Mesh each training mask (paper sec. 4) and fit a :class:`ShapeModel` (what ``jaxmesh train`` does).

    A mask that cannot be read, is empty, or fails to mesh (too small for
    ``n_medial``, no usable medial axis, ...) is **skipped and reported**: the
    others go on, and the model's ``training["skipped"]`` lists ``[file name,
    reason]`` for each (it is saved in the model file). With ``strict=True``
    the first bad mask is an error instead. At least 2 masks must mesh.

    Parameters
    ----------
    paths : sequence of path
        Mask files (any type :func:`jaxmesh.io.read_mask` reads; nonzero = object).
    n_medial, sampling, start
        Passed to :func:`jaxmesh.mesh_from_mask`.
    strict : bool
        Stop at the first bad mask (ValueError naming it).
    **fit_kw
        Passed to :meth:`ShapeModel.fit`.

    Returns
    -------
    ShapeModel
    """
    from .io import read_mask
    from .meshing import mesh_from_mask

    meshes, names, skipped = [], [], []
    for p in paths:
        p = Path(p)
        try:
            mask = read_mask(p)
            mesh = mesh_from_mask(mask, n_medial=n_medial, sampling=sampling, start=start, dtype=jnp.float64
                                  if jax.config.jax_enable_x64 else None)
        except (ValueError, OSError) as e:
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            if strict:
                raise ValueError(f"training mask {p.name!r} is bad: {reason}") from e
            skipped.append([p.name, reason])
            continue
        meshes.append(mesh)
        names.append(p.name)
    if len(meshes) < 2:
        detail = "; ".join(f"{n}: {r}" for n, r in skipped) or "no files"
        raise ValueError(f"only {len(meshes)} training mask(s) could be meshed with n_medial={n_medial} (a model "
                         f"needs at least 2, 4 or more recommended); skipped: {detail}")
    model = ShapeModel.fit(meshes, names=names, meshing=dict(sampling=sampling, start=start, n_medial=n_medial),
                           **fit_kw)
    model.training["skipped"] = skipped
    return model


def load_model(path) -> ShapeModel:
    """Read a shape model file written by :meth:`ShapeModel.save` (or ``jaxmesh train``).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If it is not a jaxmesh shape model, or of another format version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {str(path)!r} does not exist; check the path (jaxmesh train "
                                "--out writes it)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any reader failure means: not a model file
        raise ValueError(f"{str(path)!r} is not a jaxmesh shape model file ({type(e).__name__}); "
                         "pass the file written by jaxmesh train") from e
    try:
        head = json.loads(str(arrays["header"]))
    except (KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{str(path)!r} is not a jaxmesh shape model file (no header); "
                         "pass the file written by jaxmesh train") from e
    if not isinstance(head, dict) or head.get("format") != MODEL_FORMAT:
        raise ValueError(f"{str(path)!r} is not a jaxmesh shape model file (format {head.get('format')!r})")
    if head.get("version") != MODEL_FORMAT_VERSION:
        raise ValueError(f"model file {str(path)!r} has version {head.get('version')!r}; this jaxmesh reads "
                         f"version {MODEL_FORMAT_VERSION}; retrain it with jaxmesh train")
    try:
        models = {}
        for e in head["models"]:
            p = f"{e['kind']}.{e['loc']}.{e['scl']}."
            models[(e["kind"], int(e["loc"]), int(e["scl"]))] = RegionalModel(
                kind=e["kind"], loc=int(e["loc"]), scl=int(e["scl"]), level=int(e["level"]),
                mean=arrays[p + "mean"], eigenvalues=arrays[p + "eigenvalues"], modes=arrays[p + "modes"],
                explained=arrays[p + "explained"], total_variance=float(e["total_variance"]),
                region_variance=float(e["region_variance"]), n_keep=int(e["n_keep"]))
        model = ShapeModel(n_medial=head["n_medial"], mean_lengths=arrays["mean_lengths"],
                           mean_shape=arrays["mean_shape"], models=models, template=head["template"],
                           training=head["training"], keep=head["keep"], min_scale=head["min_scale"])
    except KeyError as e:
        raise ValueError(f"model file {str(path)!r} lacks {e.args[0]!r}; it is damaged, retrain it") from e
    m = model.n_medial
    if model.mean_lengths.shape != (4 * m - 3,) or model.mean_shape.shape != (3 * m, 2):
        raise ValueError(f"model file {str(path)!r} is inconsistent (n_medial={m}); retrain it")
    return model
