"""The mid-sagittal plane of a head volume, found by maximising its mirror symmetry.

A candidate plane has unit normal ``n(yaw, roll) = (cos yaw cos roll, sin yaw cos roll,
sin roll)`` (world RAS+, so ``n`` points to the Right at yaw = roll = 0) and passes at
signed distance ``d`` mm from the head's centre ``c``. Reflecting a world point about it is
``p' = p - 2 ((p - c) . n - d) n``. The symmetry score is the normalised correlation
(Pearson r) between the head's intensity at points ``p`` of the head and at their mirror
images ``p'``. It is maximised coarse to fine over ``(yaw, roll, d)``: an exhaustive grid on
a 6 mm resampling of the head, then Nelder-Mead from the best grid points on 4 mm and 2 mm
resamplings (each Gaussian-smoothed to its spacing, so the score is smooth).

Symmetry alone is biased by the brain's own asymmetry (petalia: one frontal and the other
occipital lobe larger), mostly in yaw, by a degree or two in a real head. The anatomical
mid-sagittal plane is the one through the interhemispheric fissure, a dark (CSF) line in T1,
so a last stage fits it: along the plane's normal, through a 3 mm grid of points of the
plane's upper half (above the head's centre, where the fissure separates the hemispheres),
the darkest point of the intensity profile within +-8 mm, kept where it is a clear dip; then a
plane fitted to those points by least squares with outliers (3 MAD) trimmed. The fit is kept
only if it is supported by enough points and stays within 4 deg and 4 mm of the symmetry plane.
All of this is numpy/scipy on concrete arrays, outside jit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .nifti import Volume

__all__ = ["MIN_HEAD_MM", "Plane", "detect_midsagittal_plane", "plane_angle_deg", "plane_offset_mm", "slice_axes"]

#: A head volume must span at least this many mm along each axis (a brain is about 140 x 170 x 120 mm).
MIN_HEAD_MM = 100.0
#: Coarse grid of the search: yaw and roll (deg) and offset (mm). +-24 deg covers a head posed by up to
#: 15 deg about every axis (the normal then tilts by up to ~21 deg); +-16 mm covers a head whose centre of
#: intensity is off the plane (asymmetric crop, neck).
_GRID_ANGLES = np.arange(-24.0, 24.1, 6.0)
_GRID_OFFSETS = np.arange(-16.0, 16.1, 4.0)
#: Work spacings, mm: the grid level, then the refinement levels.
_LEVELS = (6.0, 4.0, 2.0)
#: Sample points per level (a fixed, seeded subset of the head's voxels).
_SAMPLES = {6.0: 6000, 4.0: 15000, 2.0: 40000}


@dataclasses.dataclass(frozen=True, eq=False)
class Plane:
    """A plane in world mm: ``{p : (p - point) . normal = 0}``.

    Attributes
    ----------
    normal : (3,) float64
        Unit normal, world RAS+; the mid-sagittal plane's points to the Right (``normal[0] > 0``).
    point : (3,) float64
        A point of the plane, world mm (for a detected plane: the one nearest the head's centre).
    score : float
        Symmetry score (normalised correlation of the head with its mirror image, <= 1), or nan.
    """

    normal: np.ndarray
    point: np.ndarray
    score: float = float("nan")

    def __post_init__(self):
        n = np.asarray(self.normal, np.float64).reshape(-1)
        p = np.asarray(self.point, np.float64).reshape(-1)
        if n.shape != (3,) or p.shape != (3,) or not (np.all(np.isfinite(n)) and np.all(np.isfinite(p))):
            raise ValueError(f"Plane needs a finite (3,) normal and point, got {n.shape} and {p.shape}")
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            raise ValueError("Plane normal has zero length; pass a nonzero normal")
        n = n / norm
        if n[0] < 0:
            n = -n
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "point", p)
        object.__setattr__(self, "score", float(self.score))

    def distance(self, xyz) -> np.ndarray:
        """Signed distance (mm) of world points ``(..., 3)`` from the plane (positive on the Right)."""
        return (np.asarray(xyz, np.float64) - self.point) @ self.normal

    def reflect(self, xyz) -> np.ndarray:
        """Mirror images of world points ``(..., 3)`` about the plane."""
        xyz = np.asarray(xyz, np.float64)
        return xyz - 2.0 * self.distance(xyz)[..., None] * self.normal

    def project(self, xyz) -> np.ndarray:
        """The points of the plane nearest to ``xyz`` ``(..., 3)``."""
        xyz = np.asarray(xyz, np.float64)
        return xyz - self.distance(xyz)[..., None] * self.normal

    def transformed(self, world_transform) -> Plane:
        """This plane carried by a 4x4 rigid (or similarity) world transform."""
        t = np.asarray(world_transform, np.float64)
        n = np.linalg.inv(t[:3, :3]).T @ self.normal
        return Plane(n, t[:3, :3] @ self.point + t[:3, 3], self.score)

    def to_dict(self) -> dict:
        """``{"normal": [x, y, z], "point": [x, y, z], "symmetry": score}`` (world mm), JSON-ready."""
        return {"normal": [round(float(v), 6) for v in self.normal],
                "point": [round(float(v), 3) for v in self.point],
                "symmetry": None if not np.isfinite(self.score) else round(self.score, 4)}


def slice_axes(plane: Plane) -> tuple[np.ndarray, np.ndarray]:
    """The in-plane unit axes ``(anterior, superior)`` (3,) each, world RAS+, for ``plane``."""
    n = plane.normal
    ant = np.array([0.0, 1.0, 0.0]) - n[1] * n
    if np.linalg.norm(ant) < 1e-6:
        raise ValueError(f"plane normal {n.round(3).tolist()} points anterior; a sagittal plane's normal points "
                         "Right (x)")
    ant /= np.linalg.norm(ant)
    sup = np.cross(n, ant)
    return ant, sup / np.linalg.norm(sup)


def plane_angle_deg(a: Plane, b: Plane) -> float:
    """Angle between two planes' normals, degrees (0..90)."""
    c = abs(float(np.dot(a.normal, b.normal)))
    return float(np.degrees(np.arccos(min(c, 1.0))))


def plane_offset_mm(estimate: Plane, truth: Plane, at_mm) -> float:
    """Distance from ``truth`` of the point of ``estimate`` nearest to ``at_mm`` (e.g. the brain centre), mm."""
    return float(abs(truth.distance(estimate.project(at_mm))))


def _normal(yaw_deg, roll_deg):
    y, r = np.deg2rad(yaw_deg), np.deg2rad(roll_deg)
    return np.array([np.cos(y) * np.cos(r), np.sin(y) * np.cos(r), np.sin(r)])


class _Level:
    """The head resampled on an isotropic grid of spacing ``h`` mm around ``c``, and its sample points."""

    def __init__(self, vol: Volume, norm_scale, lo, hi, c, h, n_samples, thr, rng):
        from scipy import ndimage as ndi

        self.h, self.c = h, c
        shape = np.maximum(np.ceil((hi - lo) / h).astype(int) + 1, 2)
        self.origin = lo
        axes = [lo[i] + h * np.arange(shape[i]) for i in range(3)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        # anti-aliasing: smooth the source to about the work spacing before sampling it
        sig = np.maximum(0.5 * h / vol.voxel_mm - 0.3, 0.0)
        src = ndi.gaussian_filter(vol.data, sig) if np.any(sig > 0) else vol.data
        ijk = vol.to_voxel(g)
        w = ndi.map_coordinates(src, ijk.T, order=1, mode="constant", cval=0.0).reshape(shape)
        self.work = (w / norm_scale).astype(np.float32)
        idx = np.flatnonzero(self.work.reshape(-1) > thr)
        if len(idx) > n_samples:
            idx = np.sort(rng.choice(idx, n_samples, replace=False))
        self.p = g[idx]
        self.a = self.work.reshape(-1)[idx].astype(np.float64)
        self.a0 = self.a - self.a.mean()
        self.a_norm = float(np.sqrt(np.sum(self.a0 * self.a0)))

    def score(self, yaw, roll, d):
        from scipy import ndimage as ndi

        n = _normal(yaw, roll)
        s = (self.p - self.c) @ n - d
        q = self.p - 2.0 * s[:, None] * n
        b = ndi.map_coordinates(self.work, ((q - self.origin) / self.h).T, order=1, mode="constant", cval=0.0)
        b0 = b - b.mean()
        den = self.a_norm * float(np.sqrt(np.sum(b0 * b0)))
        return float(np.dot(self.a0, b0) / den) if den > 0 else -1.0


def _head_stats(vol: Volume):
    """Intensity scale, foreground threshold (fraction of it), head centre and bounding box (world mm)."""
    from skimage.filters import threshold_otsu

    d = vol.data
    step = max(1, int(round((d.size / 2e5) ** (1 / 3))))
    sub = d[::step, ::step, ::step]
    scale = float(np.percentile(sub, 99.5))
    if not scale > 0:
        scale = float(sub.max()) or 1.0
    thr = float(threshold_otsu(np.clip(sub / scale, 0, 1.5)))
    fg = np.argwhere(d[::step, ::step, ::step] / scale > thr) * step
    if len(fg) < 100:
        raise ValueError(f"{vol.source or 'volume'} has almost no foreground ({len(fg)} voxels above the "
                         "intensity threshold); pass a T1 head volume")
    world = vol.to_world(fg)
    lo, hi = np.percentile(world, 0.5, axis=0), np.percentile(world, 99.5, axis=0)
    return scale, thr, world.mean(axis=0), lo, hi


def detect_midsagittal_plane(volume: Volume, *, seed: int = 0) -> Plane:
    """Find the mid-sagittal plane of a head volume by maximising its mirror symmetry.

    Parameters
    ----------
    volume : Volume
        A T1 head volume (with or without skull); any voxel size, RAS+ (as from :func:`load_volume`).
    seed : int
        Seed of the fixed random subset of head voxels the score is computed on.

    Returns
    -------
    Plane
        Normal (toward the Right) and the plane's point nearest the head's centre, world mm,
        with the symmetry score at the finest level.

    Raises
    ------
    ValueError
        If the field of view is smaller than a head (:data:`MIN_HEAD_MM` along some axis) or the volume
        has almost no foreground.
    """
    from scipy.optimize import minimize

    ext = volume.extent_mm
    if np.any(ext < MIN_HEAD_MM):
        raise ValueError(f"{volume.source or 'volume'} spans {ext[0]:.0f} x {ext[1]:.0f} x {ext[2]:.0f} mm, smaller "
                         f"than a head (at least {MIN_HEAD_MM:.0f} mm along each axis is needed); pass the whole "
                         "head, not a slab or a crop")
    scale, thr, c, lo, hi = _head_stats(volume)
    rng = np.random.default_rng(seed)
    levels = [_Level(volume, scale, lo - 4.0, hi + 4.0, c, h, _SAMPLES[h], thr, rng) for h in _LEVELS]

    coarse = levels[0]
    grid = [(coarse.score(y, r, d), y, r, d) for y in _GRID_ANGLES for r in _GRID_ANGLES for d in _GRID_OFFSETS]
    grid.sort(key=lambda t: -t[0])
    starts = []
    for _s, y, r, d in grid:  # the best few grid points that are not neighbours of a better one
        if all(abs(y - y2) > 6.5 or abs(r - r2) > 6.5 or abs(d - d2) > 4.5 for y2, r2, d2 in starts):
            starts.append((y, r, d))
        if len(starts) == 4:
            break

    def refine(level, x0, step):
        simplex = np.array([x0, x0 + [step, 0, 0], x0 + [0, step, 0], x0 + [0, 0, step]], np.float64)
        res = minimize(lambda x: -level.score(*x), x0, method="Nelder-Mead",
                       options=dict(initial_simplex=simplex, xatol=0.05, fatol=1e-5, maxiter=200))
        return res.x, -res.fun

    cands = [refine(levels[1], np.array(s, np.float64), 3.0) for s in starts]
    x, _ = max(cands, key=lambda t: t[1])
    x, score = refine(levels[2], x, 1.0)
    n = _normal(x[0], x[1])
    sym = Plane(n, c + x[2] * n, score)
    fis = _fissure_plane(volume, sym, scale, c)
    if fis is None:
        return sym
    y, r = np.degrees(np.arctan2(fis.normal[1], fis.normal[0])), np.degrees(np.arcsin(np.clip(fis.normal[2], -1, 1)))
    d = float(np.dot(fis.point - c, fis.normal))
    return Plane(fis.normal, c + d * fis.normal, levels[2].score(y, r, d))


#: Fissure stage: profile half-length (mm), in-plane grid step (mm), minimum dip depth (fraction of the
#: head's 99.5th percentile intensity), minimum number of supporting points, and how far (deg, mm) the fissure
#: plane may move from the symmetry plane. Chosen on the MNI152 template (dev) and the anatomy (a fissure is
#: 1-3 mm of CSF); the real subject is not used for them.
_FIS_HALF, _FIS_STEP, _FIS_DIP, _FIS_MIN_POINTS, _FIS_MAX_DEG, _FIS_MAX_MM = 8.0, 3.0, 0.08, 150, 4.0, 4.0


def _fissure_plane(vol: Volume, sym: Plane, scale: float, c) -> Plane | None:
    """The plane through the interhemispheric fissure near ``sym`` (see the module docstring), or None."""
    from scipy import ndimage as ndi

    ant, sup = slice_axes(sym)
    rel = vol.world_corners() - sym.point
    a_lo, a_hi = (rel @ ant).min(), (rel @ ant).max()
    s_hi = (rel @ sup).max()
    s0 = float((c - sym.point) @ sup)
    uu, vv = np.meshgrid(np.arange(a_lo, a_hi, _FIS_STEP), np.arange(s0, s_hi, _FIS_STEP), indexing="ij")
    base = sym.point + uu.reshape(-1, 1) * ant + vv.reshape(-1, 1) * sup
    t = np.arange(-_FIS_HALF, _FIS_HALF + 1e-9, 0.5)
    pts = base[:, None, :] + t[None, :, None] * sym.normal
    sig = np.maximum(0.6 / vol.voxel_mm, 0.0)
    src = ndi.gaussian_filter(vol.data, sig)
    prof = ndi.map_coordinates(src, vol.to_voxel(pts.reshape(-1, 3)).T, order=1, mode="constant",
                               cval=0.0).reshape(pts.shape[:2]) / scale
    k = np.argmin(prof[:, 2:-2], axis=1) + 2
    lo = prof[np.arange(len(k)), k]
    left = prof[:, : len(t) // 4].mean(axis=1)
    right = prof[:, -(len(t) // 4):].mean(axis=1)
    ok = (np.minimum(left, right) - lo > _FIS_DIP) & (np.minimum(left, right) > 0.15)
    if ok.sum() < _FIS_MIN_POINTS:
        return None
    kk = k[ok]
    a, b, cc = prof[ok, kk - 1], prof[ok, kk], prof[ok, kk + 1]
    den = a - 2 * b + cc
    off = np.where(den > 1e-9, 0.5 * (a - cc) / np.where(den > 1e-9, den, 1.0), 0.0)
    q = base[ok] + ((t[kk] + 0.5 * np.clip(off, -1, 1))[:, None]) * sym.normal
    keep = np.ones(len(q), bool)
    for _ in range(5):
        m = q[keep].mean(axis=0)
        n = np.linalg.svd(q[keep] - m, full_matrices=False)[2][2]
        r = (q - m) @ n
        mad = float(np.median(np.abs(r[keep] - np.median(r[keep]))))
        keep = np.abs(r - np.median(r[keep])) <= 3.0 * 1.4826 * mad + 0.25
    if keep.sum() < _FIS_MIN_POINTS:
        return None
    fis = Plane(n, q[keep].mean(axis=0))
    if plane_angle_deg(fis, sym) > _FIS_MAX_DEG or abs(fis.distance(sym.project(c))) > _FIS_MAX_MM:
        return None
    return fis
