"""How far to trust a fit: its evidence from the image and its shape, and a calibrated confidence.

:func:`fit_evidence` reads what a fitted outline says about itself, with no reference:

Intensities are read on the image smoothed by a Gaussian of 1 mm, in units of its range (the 99th minus
the 1st percentile, within 10 mm of the outline's box), so that any contrast or bit depth reads alike.

- ``edge_contrast``: along the outline, resampled every mm, the image 1.5 mm inside minus 1.5 mm
  outside; the median over the outline, clipped to [-1, 1]. A corpus callosum is bright on dark (T1):
  a fit on its edge has a high contrast all round.
- ``edge_support``: the fraction of the outline where that contrast is at least :data:`MIN_CONTRAST`.
  A leak into the fornix or the septum, or a boundary that stopped inside the splenium, lowers it.
- ``inside_spread``: the standard deviation of the image inside the outline, clipped to [0, 1] (a leak
  takes in darker tissue).
- ``thickness_excess``: ``log(1 + x)`` of how far, in mm, the thickest station exceeds
  :data:`jaxmesh.morphometry.measures.MAX_THICKNESS_MM` (0 when it does not).
- ``shape_deviation``: the squared log-ratios of the area, the straight length and the mean thickness to
  a typical adult corpus callosum's (:data:`TYPICAL`), summed.

The last two are reported, not read by the confidence: a fit at a wrongly given pixel size can match its
object well and still be far from every typical size (the QC flag "area unusual" says so), and on the dev
fits neither told good fits from bad (AUROC 0.51 and 0.53 alone) while their fitted coefficients came out with
the wrong sign.

:func:`confidence` maps the evidence of :data:`FEATURES` to a probability that the fit's Dice against a
reference is at least 0.90, by a logistic model whose coefficients (``jaxmesh/data/confidence.json``,
:func:`load_model`) ``experiments/confidence.py`` fits on dev data with induced failures (bad starts,
noise, bias, blur, a wrong pixel size, a cropped field of view) and validates there by cross-validation;
its AUROC and reliability are in docs/guide/morphometry.md.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from .measures import MAX_THICKNESS_MM

__all__ = ["FEATURES", "MIN_CONTRAST", "TYPICAL", "confidence", "fit_evidence", "load_model"]

#: The evidence the confidence reads, in the model's order.
FEATURES = ("edge_contrast", "edge_support", "inside_spread")
#: An outline point is supported by the image where the contrast across it is at least this (of the range).
MIN_CONTRAST = 0.1
#: A typical adult corpus callosum: mid-sagittal area, straight length and mean thickness (mm^2, mm, mm), the
#: centre of the published ranges (area 450-900 mm^2, length 65-80 mm, thickness 5-8 mm).
TYPICAL = {"area_mm2": 650.0, "straight_length_mm": 72.0, "thickness_mean_mm": 6.5}
_PROBE_MM = 1.5
_SMOOTH_MM = 1.0
_MARGIN_MM = 10.0
_MODEL_PATH = Path(__file__).resolve().parents[1] / "data" / "confidence.json"


def _sample(img, pts):
    from scipy import ndimage as ndi

    return ndi.map_coordinates(img, np.asarray(pts, np.float64).T, order=1, mode="nearest")


def fit_evidence(image, measures, *, pixel_mm: float) -> dict:
    """The evidence of a fitted outline (see the module text): ``{name: float}``, :data:`FEATURES` and
    ``shape_deviation``.

    Parameters
    ----------
    image : (H, W) array-like
        The image the fit ran on (any intensity scale).
    measures : jaxmesh.Measures
        The fit's measures (:func:`jaxmesh.measure` of its mesh or mask, on ``image``'s pixels).
    pixel_mm : float
        Pixel size, mm (square pixels).
    """
    from scipy import ndimage as ndi

    from .geometry import arclength, point_at, polygon_area

    img = np.asarray(image, np.float64)
    if img.ndim != 2 or not np.all(np.isfinite(img)):
        raise ValueError(f"image has shape {img.shape} or non-finite values; pass the 2-D image the fit ran on")
    px = float(pixel_mm)
    smooth = ndi.gaussian_filter(img, _SMOOTH_MM / px)
    mask = np.asarray(measures.geometry.mask, bool)
    if mask.shape != img.shape:
        raise ValueError(f"the measures' mask has shape {mask.shape} but the image {img.shape}; measure the fit on "
                         "this image's pixels (shape=image.shape)")
    ring = np.asarray(measures.geometry.outline, np.float64)  # (row, col) px
    lo = np.maximum(np.floor(ring.min(axis=0) - _MARGIN_MM / px), 0).astype(int)
    hi = np.minimum(np.ceil(ring.max(axis=0) + _MARGIN_MM / px) + 1, img.shape).astype(int)
    window = smooth[lo[0]:hi[0], lo[1]:hi[1]]
    p1, p99 = np.percentile(window if window.size else smooth, [1.0, 99.0])
    scale = max(float(p99 - p1), 1e-12)
    inside = smooth[mask]
    closed = np.concatenate([ring, ring[:1]])
    s = arclength(closed)
    n = max(int(s[-1] * px), 16)
    q = point_at(closed, s, np.arange(n) * (s[-1] / n))
    t = np.roll(q, -1, axis=0) - np.roll(q, 1, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    normal = np.stack([t[:, 1], -t[:, 0]], axis=1)  # (row, col): to the right of the walk, as displayed
    if polygon_area(np.stack([q[:, 1], -q[:, 0]], axis=1)) > 0:  # counterclockwise as displayed: right is outward
        normal = -normal
    d = _PROBE_MM / px
    contrast = (_sample(smooth, q + d * normal) - _sample(smooth, q - d * normal)) / scale  # inward minus outward
    m = measures
    deviation = sum(float(np.log(getattr(m, k) / v)) ** 2 for k, v in TYPICAL.items())
    return {
        "edge_contrast": float(np.clip(np.median(contrast), -1.0, 1.0)),
        "edge_support": float(np.mean(contrast >= MIN_CONTRAST)),
        "inside_spread": float(np.clip(np.std(inside) / scale, 0.0, 1.0)) if inside.size else 1.0,
        "thickness_excess": float(np.log1p(max(0.0, float(m.thickness_max_mm) - MAX_THICKNESS_MM))),
        "shape_deviation": deviation,
    }


@functools.cache
def load_model(path=None) -> dict:
    """The confidence model: ``{"features", "mean", "scale", "coef", "intercept", "fitted_on", ...}``."""
    p = Path(path) if path is not None else _MODEL_PATH
    try:
        model = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read the confidence model {str(p)!r}: {e}; reinstall jaxmesh, or rerun "
                         "experiments/confidence.py") from None
    if tuple(model.get("features", ())) != FEATURES:
        raise ValueError(f"the confidence model {str(p)!r} reads {model.get('features')}, not {FEATURES}; rerun "
                         "experiments/confidence.py")
    return model


def confidence(evidence: dict, model: dict | None = None) -> float:
    """The probability, in [0, 1], that the fit's Dice against a reference is at least 0.90 (see the module text).

    ``evidence``: :func:`fit_evidence`'s dict; ``model``: None for the bundled :func:`load_model`.
    """
    mdl = load_model() if model is None else model
    x = np.array([float(evidence[k]) for k in FEATURES])
    if not np.all(np.isfinite(x)):
        return 0.0
    z = (x - np.asarray(mdl["mean"], np.float64)) / np.asarray(mdl["scale"], np.float64)
    logit = float(np.dot(np.asarray(mdl["coef"], np.float64), z) + float(mdl["intercept"]))
    return float(1.0 / (1.0 + np.exp(-np.clip(logit, -60.0, 60.0))))
