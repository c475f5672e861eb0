"""The data everyone works with: MNI152 corpus callosum slices and synthetic CC phantoms.

Real data (bundled, offline, no nilearn needed)
-----------------------------------------------
Sagittal slices x = 0, 1, ..., 6 mm of the MNI ICBM 2009a nonlinear symmetric T1
template, as shipped inside nilearn (``load_mni152_template(resolution=1)``,
shape (197, 233, 189), 1 mm voxels, first-axis index 98 is x = 0), each with
the template's white-matter probability slice
(``load_mni152_wm_template(resolution=1)``) and a corpus callosum (CC)
reference mask derived from it. The template is exactly left/right symmetric,
so x = -k is x = +k. ``experiments/make_mni_data.py`` regenerates the files
from nilearn; the template's copyright and permission notice is
:data:`MNI_NOTICE` (and ``jaxmesh/data/MNI152_NOTICE.txt``).

Orientation: every slice is ``np.rot90(volume[98 + x])``, the whole slice
(189 x 233 px at 1 mm): rows run superior to inferior, columns posterior to
anterior, so the CC is a bright arch with the genu at higher col and the
splenium at lower col. Pixel ``(row, col)`` is at MNI ``y = col - 134``,
``z = 116 - row`` (mm). ``crop=True`` returns the fixed window
``rows 64:144, cols 64:192`` (80 x 128 px) that holds the CC of every bundled
slice. ``resolution=2`` returns a 2 mm/px version: the (even-cropped, 188 x 232)
1 mm slice averaged over 2x2 pixel blocks, its reference mask being the block
mean of the 1 mm mask >= 0.5 (the CC is then about 45 px long along its
medial axis).

**Reference rule** (:func:`cc_reference_mask`): the CC at slice x is the
4-connected component containing the seed pixel ``(row, col) = (90, 130)``
(MNI y = -4, z = 26 mm, inside the CC body in every slice x = 0..7) of
``{WM(x) >= 0.5}`` restricted to the mid-sagittal reference dilated by a disc
of radius 2 px; holes are filled. The mid-sagittal reference (x = 0) is the same
component without the restriction. The 0.5 threshold separates the CC from
the fornix (a separate component below it at x <= 4) and from the cingulum
(above it, separated by the callosal sulcus up to x = 6); the restriction to
within 2 mm of the mid-sagittal CC cuts the subcallosal white matter that
joins the rostrum at x = 6. At x >= 7 the CC merges with the hemispheres'
white matter and no rule of this kind isolates it; only x = 0..6 are bundled.
``results/meshing/mni_references.png`` shows every reference on its slice.

Synthetic data
--------------
:func:`cc_phantom` draws a seeded CC-like shape with controlled variation
(length, thickness at the genu, body and splenium, arch curvature, genu turn,
pose), renders an MRI-like image (tissue background, a lateral ventricle
under the body, blur, a multiplicative bias field and Gaussian noise) and
returns the true mask and the true mesh. :func:`phantom_population` draws many.
MNI is a single symmetric brain (its parasagittal slices are near-duplicates);
the phantoms supply the shape variation a training set of many subjects would.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from importlib import resources
from typing import NamedTuple

import numpy as np
from scipy import ndimage as ndi

__all__ = [
    "CC_CROP",
    "CC_SEED",
    "MNI_NOTICE",
    "PHANTOM_DEFAULTS",
    "PHANTOM_RANGES",
    "Phantom",
    "PhantomParams",
    "cc_phantom",
    "cc_reference_mask",
    "load_mni_slice",
    "load_mni_wm",
    "mni_slices",
    "phantom_population",
]

#: Seed pixel (row, col) of the CC reference rule, in the rot90 1 mm slice (MNI y = -4, z = 26 mm).
CC_SEED = (90, 130)
#: Crop window (row0, row1, col0, col1) of ``load_mni_slice(..., crop=True)`` at 1 mm.
CC_CROP = (64, 144, 64, 192)
_REF_THRESHOLD = 0.5
_REF_MARGIN = 2  # px: parasagittal references stay within this of the mid-sagittal one
_INDEX = "mni_index.json"

#: Copyright and permission notice of the MNI ICBM152 template (it must go with every copy of the data).
MNI_NOTICE = (
    "Copyright (C) 1993-2004 Louis Collins, McConnell Brain Imaging Centre, Montreal Neurological "
    "Institute, McGill University. Permission to use, copy, modify, and distribute this software and "
    "its documentation for any purpose and without fee is hereby granted, provided that the above "
    "copyright notice appear in all copies. The authors and McGill University make no representations "
    "about the suitability of this software for any purpose. It is provided \"as is\" without express "
    "or implied warranty. The authors are not responsible for any data loss, equipment damage, property "
    "loss, or injury to subjects or patients resulting from the use or misuse of this software package."
)


# ---------------------------------------------------------------------------------------------
# the reference rule
# ---------------------------------------------------------------------------------------------
def _seed_component(binary, seed):
    lab, _ = ndi.label(binary)  # 4-connectivity (cross structure)
    k = lab[seed]
    if k == 0:
        raise ValueError(
            f"the CC seed pixel {seed} is not white matter (WM < {_REF_THRESHOLD}) in this slice; "
            "pass a sagittal slice in the bundled np.rot90 orientation at 1 mm"
        )
    return lab == k


def cc_reference_mask(wm, mid_wm=None):
    """The corpus callosum reference mask of a WM probability slice (the rule of the module docstring).

    Parameters
    ----------
    wm : (189, 233) float
        White-matter probability in [0, 1] of the slice, ``np.rot90(wm_volume[98 + x])`` at 1 mm.
    mid_wm : (189, 233) float or None
        The mid-sagittal (x = 0) WM slice; None when ``wm`` is itself mid-sagittal.

    Returns
    -------
    (189, 233) bool
    """
    wm = np.asarray(wm, np.float64)
    if wm.ndim != 2 or not (0 <= CC_SEED[0] < wm.shape[0] and 0 <= CC_SEED[1] < wm.shape[1]):
        raise ValueError(f"wm has shape {wm.shape}; pass a 2D 1 mm sagittal slice (189, 233) in rot90 orientation")
    binary = wm >= _REF_THRESHOLD
    if mid_wm is not None:
        mid = cc_reference_mask(mid_wm)
        if mid.shape != wm.shape:
            raise ValueError(f"mid_wm has shape {mid.shape}; it must match wm {wm.shape}")
        disc = _disc(_REF_MARGIN)
        binary &= ndi.binary_dilation(mid, structure=disc)
    return ndi.binary_fill_holes(_seed_component(binary, CC_SEED))


def _disc(r):
    rr, cc = np.mgrid[-r : r + 1, -r : r + 1]
    return rr * rr + cc * cc <= r * r


# ---------------------------------------------------------------------------------------------
# bundled MNI slices
# ---------------------------------------------------------------------------------------------
def _data_file(name):
    return resources.files("jaxmesh").joinpath("data", name)


@functools.lru_cache(maxsize=1)
def _index():
    f = _data_file(_INDEX)
    if not f.is_file():  # pragma: no cover - only a broken install gets here
        raise FileNotFoundError(
            "jaxmesh's bundled MNI data is missing; reinstall jaxmesh or run experiments/make_mni_data.py"
        )
    return json.loads(f.read_text())


@functools.lru_cache(maxsize=64)
def _png(name):
    import cv2

    buf = np.frombuffer(_data_file(name).read_bytes(), np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint8:  # pragma: no cover
        raise ValueError(f"bundled file {name!r} is not an 8-bit grayscale PNG; reinstall jaxmesh")
    img.setflags(write=False)
    return img


def mni_slices() -> tuple[int, ...]:
    """The bundled sagittal positions x (mm): ``(0, 1, 2, 3, 4, 5, 6)``."""
    return tuple(int(s["x_mm"]) for s in _index()["slices"])


def _entry(x_mm):
    if isinstance(x_mm, bool) or not float(x_mm).is_integer():
        raise ValueError(f"x_mm={x_mm!r} must be an integer number of mm; bundled slices are {mni_slices()}")
    x = abs(int(x_mm))  # the template is exactly left/right symmetric
    for s in _index()["slices"]:
        if int(s["x_mm"]) == x:
            return s
    raise ValueError(
        f"x_mm={x_mm!r} is not bundled; choose one of {mni_slices()} (or their negatives: the template is "
        "symmetric). Beyond 6 mm the CC merges with the hemispheres' white matter"
    )


def _block_mean(a):
    h, w = (a.shape[0] // 2) * 2, (a.shape[1] // 2) * 2
    a = a[:h, :w]
    return a.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))


def _finish(img, crop, resolution):
    if crop:
        r0, r1, c0, c1 = CC_CROP
        img = img[r0:r1, c0:c1]
    if resolution == 2:
        img = _block_mean(img)
    return img


def _check_resolution(resolution):
    if resolution not in (1, 2) or isinstance(resolution, bool):
        raise ValueError(f"resolution={resolution!r} must be 1 or 2 (mm per pixel)")
    return int(resolution)


def load_mni_slice(x_mm: int = 0, *, resolution: int = 1, crop: bool = False):
    """A bundled MNI152 sagittal T1 slice and its corpus callosum reference mask.

    Parameters
    ----------
    x_mm : int
        Sagittal position, mm (0 is mid-sagittal); one of :func:`mni_slices`
        or its negative.
    resolution : {1, 2}
        Pixel size, mm. 2 gives the 2x2 block mean of the 1 mm slice (mask:
        block mean of the 1 mm mask >= 0.5).
    crop : bool
        Return the fixed CC window :data:`CC_CROP` (80 x 128 px at 1 mm,
        40 x 64 at 2 mm) instead of the whole slice (189 x 233, or 94 x 116).

    Returns
    -------
    image : (H, W) float32
        T1 intensity in [0, 1] (the template's 8-bit values / 255); the CC is a
        bright arch, genu at higher col.
    mask : (H, W) bool
        The CC reference (see the module docstring for the rule).
    info : dict
        ``x_mm``, ``resolution_mm``, ``index`` (voxel index on the template's
        first axis), ``crop`` (row0, row1, col0, col1 in 1 mm slice pixels, or
        None), ``pixel_to_mni`` (3x3: ``[y, z, 1] = A @ [row, col, 1]``, mm),
        ``orientation``, ``reference_rule``, ``source`` and ``notice``.

    Examples
    --------
    >>> from jaxmesh.data import load_mni_slice
    >>> image, mask, info = load_mni_slice(0, crop=True)
    >>> image.shape, mask.dtype
    ((80, 128), dtype('bool'))
    """
    res = _check_resolution(resolution)
    e = _entry(x_mm)
    img = _finish(_png(e["image"]).astype(np.float32) / np.float32(255.0), crop, res).astype(np.float32)
    m = _png(e["mask"]) > 0
    mask = _finish(m.astype(np.float64), crop, res) >= 0.5 if res == 2 else _finish(m, crop, res).copy()
    idx = _index()
    r0, c0 = (CC_CROP[0], CC_CROP[2]) if crop else (0, 0)
    # 1 mm slice pixel (row1, col1) is at y = col1 - 134, z = 116 - row1; 2 mm pixel (R, C) covers 2R..2R+1
    f, off = (2.0, 0.5) if res == 2 else (1.0, 0.0)
    a = np.array([[0.0, f, c0 + off - 134.0], [-f, 0.0, 116.0 - r0 - off], [0.0, 0.0, 1.0]])
    info = {
        "x_mm": int(x_mm),
        "resolution_mm": res,
        "index": int(e["index"]) if int(x_mm) >= 0 else 196 - int(e["index"]),
        "crop": tuple(CC_CROP) if crop else None,
        "pixel_to_mni": a,
        "orientation": idx["orientation"],
        "reference_rule": idx["reference_rule"],
        "source": idx["source"],
        "notice": MNI_NOTICE,
    }
    return img, mask, info


def load_mni_wm(x_mm: int = 0, *, resolution: int = 1, crop: bool = False) -> np.ndarray:
    """The template's white-matter probability at slice x, (H, W) float32 in [0, 1] (as :func:`load_mni_slice`)."""
    res = _check_resolution(resolution)
    e = _entry(x_mm)
    return _finish(_png(e["wm"]).astype(np.float32) / np.float32(255.0), crop, res).astype(np.float32)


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
    from .meshing import _arclength, _check_n_medial, _interp, _left_normal, _resample, _unit
    from .templates import from_medial

    n = _check_n_medial(n_medial)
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
    nrm = _left_normal(t)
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
    path = _resample(np.concatenate([tips[:1], c, tips[1:]]), 0.25)
    s = _arclength(path)
    arc = np.linspace(0.0, s[-1], n)
    med = _interp(path, s, arc)
    med[0], med[-1] = tips[0], tips[1]
    ray_s = arc.copy()
    ray_s[0], ray_s[-1] = 0.5 * (arc[0] + arc[1]), 0.5 * (arc[-2] + arc[-1])
    hh = min(2.0, 0.5 * (arc[1] - arc[0]))
    origins = _interp(path, s, ray_s)
    tan = _unit(_interp(path, s, np.clip(ray_s + hh, 0, s[-1])) - _interp(path, s, np.clip(ray_s - hh, 0, s[-1])))
    nr = _left_normal(tan)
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
