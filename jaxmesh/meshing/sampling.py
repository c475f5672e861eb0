"""Sampling the medial path (paper sec. 4): uniform, curvature-weighted, critical points, Douglas-Peucker.

:func:`sample_positions` returns the arc positions of the ``n`` medial samples (both tips
included) and the positions a method pins. The methods are described in :mod:`jaxmesh.meshing`.
OpenCV's ``(x, y)`` is converted from and to ``(row, col)`` here only.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage as ndi

from ..geometry import arclength

__all__ = ["CRITICAL_ANGLE", "DP_TOLERANCE", "SAMPLING_METHODS", "sample_positions"]


#: The four medial sampling methods of paper sec. 4.
SAMPLING_METHODS = ("uniform", "curvature", "critical", "douglas_peucker")


#: Smallest turning angle (radians) over one sample spacing on each side for a
#: curvature maximum to count as a critical point (``sampling="critical"``).
CRITICAL_ANGLE = np.deg2rad(20.0)


#: Initial Douglas-Peucker tolerance, pixels (``sampling="douglas_peucker"``).
DP_TOLERANCE = 1.0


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


def sample_positions(path, n, method):
    """Arc positions (n,) of the medial samples and the pinned positions (ends, critical points, DP vertices)."""
    s = arclength(path)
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

