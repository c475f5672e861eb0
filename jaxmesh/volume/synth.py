"""Known perturbations of a volume, for tests and the pose study: rigid poses, scaling, voxel size,
cropping, bias fields and noise. Each returns a new :class:`~jaxmesh.volume.nifti.Volume` and, where
the world moves, the 4x4 transform from the old world to the new one (mm), so that the true plane
and the reference mask can be carried along.
"""

from __future__ import annotations

import numpy as np

from .nifti import Volume

__all__ = ["add_bias_field", "add_noise", "crop_volume", "random_pose", "resample_grid", "rigid_matrix",
           "transform_volume"]


def rigid_matrix(angles_deg=(0.0, 0.0, 0.0), shift_mm=(0.0, 0.0, 0.0), center_mm=(0.0, 0.0, 0.0),
                 scale: float = 1.0) -> np.ndarray:
    """4x4 world transform: rotate by ``angles_deg`` about x, then y, then z (right-handed, degrees),
    scale by ``scale``, both about ``center_mm``, then shift by ``shift_mm``.

    Rotation about x is a pitch in the sagittal plane (nose up for positive angles, RAS+).
    """
    ax, ay, az = np.deg2rad(np.asarray(angles_deg, np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    r = float(scale) * (rz @ ry @ rx)
    c = np.asarray(center_mm, np.float64)
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = c - r @ c + np.asarray(shift_mm, np.float64)
    return t


def random_pose(rng, *, max_angle_deg=15.0, max_shift_mm=20.0, center_mm=(0.0, 0.0, 0.0)):
    """A uniformly drawn rigid pose: angles in +-max_angle_deg about each axis, shifts in +-max_shift_mm.

    Returns ``(matrix, angles_deg, shift_mm)``.
    """
    angles = rng.uniform(-max_angle_deg, max_angle_deg, 3)
    shift = rng.uniform(-max_shift_mm, max_shift_mm, 3)
    return rigid_matrix(angles, shift, center_mm), angles, shift


def transform_volume(vol: Volume, world_transform, *, grid: Volume | None = None, order: int = 1) -> Volume:
    """Move the head by ``world_transform`` (4x4, old world mm -> new world mm), resampled onto ``grid``'s
    voxels (default: the input's own grid, so the field of view stays where it was and may crop).

    The new volume at world point p holds the old one at ``inv(world_transform) @ p``.
    """
    grid = grid if grid is not None else vol
    ii, jj, kk = np.meshgrid(*[np.arange(n, dtype=np.float64) for n in grid.shape], indexing="ij")
    pts = grid.to_world(np.stack([ii, jj, kk], axis=-1).reshape(-1, 3))
    inv = np.linalg.inv(np.asarray(world_transform, np.float64))
    src = pts @ inv[:3, :3].T + inv[:3, 3]
    data = vol.sample(src, order=order).reshape(grid.shape)
    return Volume(data, grid.affine, vol.source)


def resample_grid(vol: Volume, voxel_mm) -> Volume:
    """An empty grid (zeros) covering ``vol``'s field of view with voxels of ``voxel_mm`` (3,) mm, RAS+ axes."""
    voxel_mm = np.broadcast_to(np.asarray(voxel_mm, np.float64), (3,))
    corners = vol.world_corners()
    lo, hi = corners.min(0), corners.max(0)
    shape = np.maximum(np.floor((hi - lo) / voxel_mm).astype(int), 2)
    aff = np.eye(4)
    aff[:3, :3] = np.diag(voxel_mm)
    aff[:3, 3] = lo + 0.5 * voxel_mm + 0.5 * ((hi - lo) - shape * voxel_mm)
    return Volume(np.zeros(tuple(shape), np.float32), aff, vol.source)


def crop_volume(vol: Volume, *, axis: int, keep: float, side: str) -> Volume:
    """Keep the fraction ``keep`` of voxel ``axis`` (0 R, 1 A, 2 S), cutting the ``side`` ("low"/"high") end.

    The world does not move: the affine is shifted with the voxels.
    """
    n = vol.shape[axis]
    m = max(int(round(n * keep)), 2)
    start = 0 if side == "high" else n - m
    sl = [slice(None)] * 3
    sl[axis] = slice(start, start + m)
    aff = vol.affine.copy()
    off = np.zeros(3)
    off[axis] = start
    aff[:3, 3] = vol.to_world(off)
    return Volume(np.ascontiguousarray(vol.data[tuple(sl)]), aff, vol.source)


def add_bias_field(vol: Volume, *, amplitude: float = 0.3, seed: int = 0) -> Volume:
    """Multiply by a smooth field ``exp(b)``, b linear-plus-quadratic in world mm with max |b| = ``amplitude``."""
    rng = np.random.default_rng(seed)
    ii, jj, kk = np.meshgrid(*[np.linspace(-1, 1, n) for n in vol.shape], indexing="ij")
    terms = [ii, jj, kk, ii * jj, jj * kk, ii * kk, ii * ii - 0.33, jj * jj - 0.33, kk * kk - 0.33]
    b = sum(c * t for c, t in zip(rng.normal(size=len(terms)), terms))
    b = amplitude * b / max(float(np.abs(b).max()), 1e-9)
    return Volume(vol.data * np.exp(b).astype(np.float32), vol.affine, vol.source)


def add_noise(vol: Volume, *, sigma: float = 0.04, seed: int = 0, rician: bool = True) -> Volume:
    """Add noise of standard deviation ``sigma`` x the 99th intensity percentile (Rician by default, as in MRI)."""
    rng = np.random.default_rng(seed)
    s = sigma * float(np.percentile(vol.data, 99))
    a = vol.data.astype(np.float64)
    if rician:
        out = np.hypot(a + rng.normal(0, s, a.shape), rng.normal(0, s, a.shape))
    else:
        out = a + rng.normal(0, s, a.shape)
    return Volume(out.astype(np.float32), vol.affine, vol.source)
