"""Synthetic corpus callosum phantoms: seeded CC-like shapes with a known mesh, rendered as MRI-like images.

:func:`cc_phantom` draws a seeded CC-like shape with controlled variation (length, thickness at
the genu, body and splenium, arch curvature, genu turn, pose), renders an MRI-like image (tissue
background, a lateral ventricle under the body, blur, a multiplicative bias field and Gaussian
noise) and returns the true mask and the true mesh. :func:`phantom_population` draws many.
MNI is a single symmetric brain (its parasagittal slices are near-duplicates); the phantoms
supply the shape variation a training set of many subjects would. Also re-exported by
:mod:`jaxmesh.data`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from scipy import ndimage as ndi

from .geometry import arclength, interp_path, left_normal, resample_path, unit
from .templates import check_n_medial, from_medial

__all__ = ["PHANTOM_DEFAULTS", "PHANTOM_RANGES", "Phantom", "PhantomParams", "cc_phantom", "phantom_population"]


# ---------------------------------------------------------------------------------------------
# synthetic CC phantoms
# ---------------------------------------------------------------------------------------------
#: Mean (MNI-like, 1 mm/px) phantom shape. Lengths and thicknesses in px; angles in radians.
PHANTOM_DEFAULTS = {
    "length": 92.0,  # tip-to-tip medial axis length (rostrum tip to splenium tip)
    "t_genu": 11.0,  # full thickness at the genu
    "t_body": 6.0,  # full thickness of the body
    "t_splenium": 13.0,  # full thickness of the splenium
    "arch": np.deg2rad(45.0),  # turning of the medial axis over the body and splenium
    "genu_turn": np.deg2rad(125.0),  # turning of the medial axis around the genu
    "angle": 0.0,  # rotation of the whole shape (CCW as displayed); 0: the mid-body runs along -col
    "ventricle": 10.0,  # depth of the lateral ventricle under the body
}

#: Ranges (uniform) of the parameters a seeded phantom draws; pose adds a centre jitter of +-3 px.
PHANTOM_RANGES = {
    "length": (75.0, 110.0),
    "t_genu": (8.0, 14.0),
    "t_body": (4.0, 8.0),
    "t_splenium": (9.0, 16.0),
    "arch": (np.deg2rad(20.0), np.deg2rad(70.0)),
    "genu_turn": (np.deg2rad(110.0), np.deg2rad(140.0)),
    "angle": (np.deg2rad(-6.0), np.deg2rad(6.0)),
    "ventricle": (6.0, 14.0),
}

_TISSUE, _WHITE, _CSF = 0.45, 0.85, 0.12
_BODY_U = 0.45  # s / L0 of the mid-body, where the tangent is set to -col (rotated by ``angle``)
_T_KNOTS = (0.0, 0.08, 0.2, 0.45, 0.70, 0.88, 1.0)  # s / L0 of the thickness control points
_R0, _R1 = 0.3, 0.9  # end thicknesses as fractions of t_genu (rostrum tip) and t_splenium


@dataclasses.dataclass(frozen=True)
class PhantomParams:
    """Everything that defines one phantom (pixels, radians; ``scale`` already applied to lengths)."""

    seed: int
    length: float
    t_genu: float
    t_body: float
    t_splenium: float
    arch: float
    genu_turn: float
    angle: float
    ventricle: float
    center: tuple[float, float]
    shape: tuple[int, int]
    scale: float
    noise: float
    bias: float
    blur: float

    def to_dict(self) -> dict:
        """The parameters as a JSON-ready dict."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


class Phantom(NamedTuple):
    """One synthetic CC: ``image, mask, mesh, params = cc_phantom(seed)``."""

    image: np.ndarray
    mask: np.ndarray
    mesh: object
    params: PhantomParams


def _thickness_profile(u, p):
    """Full thickness along the generating curve, u = s / L0 in [0, 1] (monotone cubic through control points)."""
    from scipy.interpolate import PchipInterpolator

    vals = np.array([_R0 * p["t_genu"], 0.5 * p["t_genu"], p["t_genu"], p["t_body"], 0.85 * p["t_body"],
                     p["t_splenium"], _R1 * p["t_splenium"]])
    return PchipInterpolator(np.array(_T_KNOTS), vals)(u)


def _raised_cosine(u, a, b):
    w = np.zeros_like(u)
    inside = (u >= a) & (u <= b)
    w[inside] = 0.5 - 0.5 * np.cos(2 * np.pi * (u[inside] - a) / (b - a))
    return w / max(float(np.sum(0.5 * (w[1:] + w[:-1]) * np.diff(u))), 1e-12)


def _generating_curve(p):
    """Centres c(s) (n, 2) (row, col), radii r(s), unit tangents, for s in [0, L0], centred at the origin."""
    r_end0 = 0.5 * _R0 * p["t_genu"]
    r_end1 = 0.5 * _R1 * p["t_splenium"]
    l0 = p["length"] - r_end0 - r_end1
    if l0 <= 0.2 * p["length"]:
        raise ValueError(
            f"phantom length={p['length']:.3g} px is too short for its end thicknesses; raise length or "
            "lower t_genu / t_splenium"
        )
    u = np.linspace(0.0, 1.0, max(int(np.ceil(l0 / 0.25)), 16) + 1)  # centres every <= 0.25 px
    kappa_u = p["genu_turn"] * _raised_cosine(u, 0.0, 0.36) + p["arch"] * _raised_cosine(u, 0.3, 1.0)
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (kappa_u[1:] + kappa_u[:-1]) * np.diff(u))])
    psi = psi + (np.pi + p["angle"] - np.interp(_BODY_U, u, psi))  # the mid-body heads along -col (posterior)
    t = np.stack([-np.sin(psi), np.cos(psi)], axis=1)
    ds = l0 / (len(u) - 1)
    c = np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (t[1:] + t[:-1]) * ds, axis=0)])
    r = 0.5 * _thickness_profile(u, p)
    return c, r, t


def _sq_dists(p, c):
    """Squared distances (P, n) between points p (P, 2) and c (n, 2)."""
    d2 = (p * p).sum(1)[:, None] - 2.0 * (p @ c.T) + (c * c).sum(1)[None, :]
    return np.maximum(d2, 0.0)


def _swept_sd(points, c, r, chunk=2048):
    """min_s |p - c(s)| - r(s) for points (P, 2): < 0 inside the swept-disc shape (exact zero level set)."""
    out = np.empty(len(points))
    for i in range(0, len(points), chunk):
        out[i : i + chunk] = (np.sqrt(_sq_dists(points[i : i + chunk], c)) - r[None, :]).min(axis=1)
    return out


def _rays_to_outline(origins, dirs, c, r, step=0.25):
    """First λ > 0 with sd(o + λ d) = 0 for each ray (origins inside), by stepping then bisection, (K, 2)."""
    max_len = 4.0 * float(r.max()) + 4.0
    lam = np.arange(step, max_len + step, step)
    k = len(origins)
    pts = origins[:, None, :] + lam[None, :, None] * dirs[:, None, :]
    sd = _swept_sd(pts.reshape(-1, 2), c, r).reshape(k, len(lam))
    first = np.where((sd > 0).any(axis=1), np.argmax(sd > 0, axis=1), len(lam) - 1)
    lo = np.where(first > 0, lam[np.maximum(first - 1, 0)], 0.0)
    hi = lam[first]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        out = _swept_sd(origins + mid[:, None] * dirs, c, r) > 0
        hi = np.where(out, mid, hi)
        lo = np.where(out, lo, mid)
    return origins + (0.5 * (lo + hi))[:, None] * dirs


def _draw_params(seed, vary, overrides, scale):
    rng = np.random.default_rng(seed)
    p = {}
    for k, v in PHANTOM_DEFAULTS.items():
        lo, hi = PHANTOM_RANGES[k]
        drawn = float(rng.uniform(lo, hi))  # always draw, so overriding one parameter keeps the others
        p[k] = drawn if vary else float(v)
    jitter = rng.uniform(-3.0, 3.0, size=2) if vary else np.zeros(2)
    for k, v in overrides.items():
        if k not in PHANTOM_DEFAULTS:
            raise ValueError(f"cc_phantom got an unknown parameter {k!r}; known: {sorted(PHANTOM_DEFAULTS)}")
        if not np.isfinite(v):
            raise ValueError(f"cc_phantom parameter {k}={v!r} must be finite")
        p[k] = float(v)
    for k in ("length", "t_genu", "t_body", "t_splenium", "ventricle"):
        if p[k] <= 0:
            raise ValueError(f"cc_phantom parameter {k}={p[k]!r} must be > 0 (pixels at scale 1)")
        p[k] *= scale
    return p, jitter * scale, rng


def cc_phantom(
    seed: int = 0,
    *,
    shape=None,
    n_medial: int = 30,
    scale: float = 1.0,
    vary: bool = True,
    noise: float = 0.04,
    bias: float = 0.15,
    blur: float = 1.0,
    dtype=None,
    **overrides,
) -> Phantom:
    """A seeded synthetic corpus callosum: MRI-like image, true mask and true mesh.

    The shape is a swept disc: discs of radius ``r(s)`` centred on a smooth
    generating curve ``c(s)``. The curve's tangent turns counterclockwise (as
    displayed) by ``genu_turn`` around the genu and by ``arch`` over the body
    and splenium (raised-cosine curvature profiles over ``s / L0`` in [0, 0.36]
    and [0.3, 1]), and at the mid-body (``s / L0 = 0.45``) it points along -col,
    rotated by ``angle``. The full thickness ``2 r`` passes through
    ``0.3 t_genu`` (rostrum tip), ``0.5 t_genu``, ``t_genu``, ``t_body``,
    ``0.85 t_body`` (isthmus), ``t_splenium`` and ``0.9 t_splenium`` at
    ``s / L0 = 0, 0.08, 0.2, 0.45, 0.70, 0.88, 1`` (monotone cubic). ``length``
    is the tip-to-tip medial length. The image shows it as a CC in the bundled
    MNI orientation (genu at higher col, splenium at lower col, superior up).

    Parameters
    ----------
    seed : int
        Seeds every random draw (shape, pose, bias field, noise).
    shape : (int, int) or None
        Image (rows, cols); default ``(96, 144)`` times ``scale``.
    n_medial : int
        Medial nodes of the true mesh.
    scale : float
        Pixels per unit of the 1 mm/px defaults (0.5 gives a 2 mm/px phantom).
    vary : bool
        Draw the shape parameters uniformly from :data:`PHANTOM_RANGES`
        (default) or use :data:`PHANTOM_DEFAULTS` (the MNI-like mean shape).
    noise : float
        Standard deviation of the additive Gaussian noise (intensity units; tissue is 0.45, CC 0.85).
    bias : float
        Amplitude of the multiplicative bias field: a random smooth field in ``[1 - bias, 1 + bias]``.
    blur : float
        Gaussian blur sigma, pixels (applied to the partial-volume image before bias and noise).
    dtype : floating dtype or None
        dtype of the mesh.
    **overrides : float
        Fix any of :data:`PHANTOM_DEFAULTS` (at scale 1), e.g. ``t_genu=12.0``.

    Returns
    -------
    Phantom
        ``(image, mask, mesh, params)``: image (H, W) float32 in [0, 1]; mask
        (H, W) bool, the pixel centres inside the shape; mesh, the true Mesh
        (``medial[0]`` at the rostrum tip, left = inferior, nodes by the
        conventions of :func:`jaxmesh.mesh_from_mask` with uniform sampling:
        medial nodes at equal arc length on the tip-to-tip medial axis,
        boundary nodes where the medial normals meet the true outline);
        params, a :class:`PhantomParams`.

    Examples
    --------
    >>> from jaxmesh.data import cc_phantom
    >>> image, mask, mesh, params = cc_phantom(3)
    >>> image.shape, int(mesh.medial.shape[0])
    ((96, 144), 30)
    """
    n = check_n_medial(n_medial)
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale={scale!r} must be finite and > 0")
    for name, v in (("noise", noise), ("bias", bias), ("blur", blur)):
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"{name}={v!r} must be finite and >= 0")
    if bias >= 1:
        raise ValueError(f"bias={bias!r} must be < 1 (the field is 1 +- bias)")
    seed = int(seed)
    if shape is None:
        shape = (int(round(96 * scale)), int(round(144 * scale)))
    h, w = (int(v) for v in shape)
    p, jitter, rng = _draw_params(seed, vary, overrides, float(scale))
    c, r, t = _generating_curve(p)
    tips = np.stack([c[0] - r[0] * t[0], c[-1] + r[-1] * t[-1]])
    # place the shape's bounding box at the image centre (+ jitter)
    lo = np.minimum((c - r[:, None]).min(0), tips.min(0))
    hi = np.maximum((c + r[:, None]).max(0), tips.max(0))
    shift = np.array([(h - 1) / 2.0, (w - 1) / 2.0]) + jitter - 0.5 * (lo + hi)
    if np.any(hi - lo > np.array([h, w]) - 4):
        raise ValueError(
            f"the phantom ({hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} px) does not fit in shape={shape}; "
            "pass a larger shape or a smaller scale / length"
        )
    c, tips = c + shift, tips + shift

    # true mask and partial-volume image
    rr, cc = np.mgrid[0:h, 0:w]
    grid = np.stack([rr.ravel(), cc.ravel()], axis=1).astype(np.float64)
    near = np.all((grid >= lo + shift - 2.0) & (grid <= hi + shift + 2.0), 1)
    sd = np.full(len(grid), np.inf)
    sd[near] = _swept_sd(grid[near], c, r)
    sd = sd.reshape(h, w)
    mask = sd <= 0.0

    # ventricle: below the body (left = inferior side of the medial curve), under the CC's inner surface
    u = np.linspace(0.0, 1.0, len(c))
    nrm = left_normal(t)
    depth = p["ventricle"] * np.clip(np.sin(np.pi * (u - 0.22) / 0.6), 0.0, None) * ((u > 0.22) & (u < 0.82))
    vent = np.zeros(len(grid))
    pad = p["ventricle"] + 2.0
    sel = np.nonzero(np.all((grid >= lo + shift - pad) & (grid <= hi + shift + pad), 1))[0]
    gi = grid[sel]
    for i in range(0, len(gi), 2048):
        q = gi[i : i + 2048]
        k = np.argmin(_sq_dists(q, c), axis=1)
        rel = q - c[k]
        off = np.sum(rel * nrm[k], axis=1)  # > 0 on the left (inferior) side
        along = np.abs(np.sum(rel * t[k], axis=1))
        lo_v = r[k]
        inside = (off > lo_v) & (off < lo_v + depth[k]) & (along < 1.0)
        frac = np.clip(np.minimum(off - lo_v, lo_v + depth[k] - off) + 0.5, 0.0, 1.0) * inside
        vent[sel[i : i + 2048]] = frac
    vent = vent.reshape(h, w)
    cc_frac = np.clip(0.5 - sd, 0.0, 1.0)
    img = _TISSUE + (_WHITE - _TISSUE) * cc_frac
    img = img + (_CSF - img) * vent * (1.0 - cc_frac)
    if blur > 0:
        img = ndi.gaussian_filter(img, blur, mode="nearest")
    # smooth bias field: random quadratic polynomial over the image, scaled to [1 - bias, 1 + bias]
    yy, xx = (rr / max(h - 1, 1)) * 2 - 1, (cc / max(w - 1, 1)) * 2 - 1
    coef = rng.normal(size=6)
    field = coef[0] * yy + coef[1] * xx + coef[2] * yy * xx + coef[3] * yy**2 + coef[4] * xx**2 + 0.2 * coef[5]
    field = field / max(np.abs(field).max(), 1e-12)
    img = img * (1.0 + bias * field)
    img = img + rng.normal(scale=noise, size=img.shape) if noise > 0 else img
    image = np.clip(img, 0.0, 1.0).astype(np.float32)

    # true mesh: uniform arc length on the tip-to-tip axis, boundary nodes on the medial normals
    path = resample_path(np.concatenate([tips[:1], c, tips[1:]]), 0.25)
    s = arclength(path)
    arc = np.linspace(0.0, s[-1], n)
    med = interp_path(path, s, arc)
    med[0], med[-1] = tips[0], tips[1]
    ray_s = arc.copy()
    ray_s[0], ray_s[-1] = 0.5 * (arc[0] + arc[1]), 0.5 * (arc[-2] + arc[-1])
    hh = min(2.0, 0.5 * (arc[1] - arc[0]))
    origins = interp_path(path, s, ray_s)
    tan = unit(interp_path(path, s, np.clip(ray_s + hh, 0, s[-1]))
               - interp_path(path, s, np.clip(ray_s - hh, 0, s[-1])))
    nr = left_normal(tan)
    left = _rays_to_outline(origins, nr, c, r)
    right = _rays_to_outline(origins, -nr, c, r)
    mesh = from_medial(med, left, right, dtype=dtype)

    params = PhantomParams(
        seed=seed, length=p["length"], t_genu=p["t_genu"], t_body=p["t_body"], t_splenium=p["t_splenium"],
        arch=p["arch"], genu_turn=p["genu_turn"], angle=p["angle"], ventricle=p["ventricle"],
        center=(float(0.5 * (lo + hi)[0] + shift[0]), float(0.5 * (lo + hi)[1] + shift[1])), shape=(h, w),
        scale=float(scale), noise=float(noise), bias=float(bias), blur=float(blur),
    )
    return Phantom(image, mask, mesh, params)


def phantom_population(n: int, seed: int = 0, **kwargs) -> list[Phantom]:
    """``n`` phantoms with independent seeds derived from ``seed`` (``kwargs`` as in :func:`cc_phantom`).

    Member ``i`` is ``cc_phantom(seeds[i], **kwargs)`` with
    ``seeds = np.random.SeedSequence(seed).generate_state(n)``, so a population
    is reproducible and its first members do not depend on ``n``.
    """
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n={n!r} must be an int >= 1")
    seeds = np.random.SeedSequence(int(seed)).generate_state(int(n))
    return [cc_phantom(int(s), **kwargs) for s in seeds]
