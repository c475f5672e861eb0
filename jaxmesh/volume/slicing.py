"""An oblique slice of a volume on a plane, with the affine from its pixels to world mm.

Orientation: the slice's columns run toward Anterior and its rows toward Inferior, so it is
displayed superior up, anterior toward +col (the orientation jaxmesh's fitting assumes, and that
of the bundled MNI slices). With plane normal ``n`` (toward the Right), the in-plane axes are
``a`` = the world's anterior direction ``(0, 1, 0)`` projected onto the plane, and
``s = n x a`` (superior). Pixel ``(row, col)`` is at the world point
``origin + col * pixel_mm * a - row * pixel_mm * s``, which is :attr:`Slice.affine` applied to
``(row, col, 0, 1)``; its third column ``pixel_mm * n`` makes it the affine of a one-slice 3-D
NIfTI (voxel ``(row, col, 0)``). Pixels are square whatever the volume's voxels are.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .nifti import Volume
from .plane import Plane
from .plane import slice_axes as slice_axes

__all__ = ["Slice", "extract_slice", "resample_mask", "slice_axes"]


@dataclasses.dataclass(frozen=True, eq=False)
class Slice:
    """A 2-D slice of a volume on a plane.

    Attributes
    ----------
    image : (H, W) float32
        Intensities (superior up, anterior toward +col); 0 outside the volume.
    affine : (4, 4) float64
        ``[x, y, z, 1] = affine @ [row, col, 0, 1]``: pixel to world mm (the input's world).
    pixel_mm : float
        Pixel size, mm (square pixels).
    plane : Plane
        The plane the slice lies on.
    inside : (H, W) bool
        Pixels whose world point lies inside the volume's grid.
    """

    image: np.ndarray
    affine: np.ndarray
    pixel_mm: float
    plane: Plane
    inside: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(s) for s in self.image.shape)

    def to_world(self, rc) -> np.ndarray:
        """Pixel ``(row, col)`` points ``(..., 2)`` to world mm ``(..., 3)``."""
        rc = np.asarray(rc, np.float64)
        return rc[..., 0:1] * self.affine[:3, 0] + rc[..., 1:2] * self.affine[:3, 1] + self.affine[:3, 3]

    def to_pixel(self, xyz) -> np.ndarray:
        """World points ``(..., 3)`` (projected onto the plane) to pixel ``(row, col)`` ``(..., 2)``."""
        inv = np.linalg.inv(self.affine)
        xyz = np.asarray(xyz, np.float64)
        return (xyz @ inv[:3, :3].T + inv[:3, 3])[..., :2]

    def pixel_points(self) -> np.ndarray:
        """(H, W, 3) world mm of every pixel centre."""
        rr, cc = np.meshgrid(np.arange(self.shape[0], dtype=np.float64), np.arange(self.shape[1], dtype=np.float64),
                             indexing="ij")
        return self.to_world(np.stack([rr, cc], axis=-1))


def extract_slice(volume: Volume, plane: Plane, pixel_mm: float = 1.0, *, order: int = 1) -> Slice:
    """Resample ``volume`` on ``plane`` with square ``pixel_mm`` pixels (trilinear by default).

    Parameters
    ----------
    volume : Volume
    plane : Plane
        Its normal must not point anterior (a sagittal-ish plane).
    pixel_mm : float
        Pixel size, mm (default 1).
    order : int
        Spline order of the interpolation (1: trilinear).

    Returns
    -------
    Slice
        Covering the footprint of the volume's grid on the plane.
    """
    from scipy import ndimage as ndi

    pixel_mm = float(pixel_mm)
    if not (np.isfinite(pixel_mm) and 0.1 <= pixel_mm <= 5.0):
        raise ValueError(f"pixel_mm={pixel_mm!r} must be a pixel size in mm between 0.1 and 5")
    ant, sup = slice_axes(plane)
    # pixel centres on the lattice u = p . ant, v = p . sup in multiples of pixel_mm (world-anchored: a plane
    # along voxel axes samples voxel centres exactly, and slices of one head on nearby planes share a lattice)
    corners = volume.world_corners()
    u_lo = np.floor((corners @ ant).min() / pixel_mm) * pixel_mm
    u_hi = (corners @ ant).max()
    v_hi = np.ceil((corners @ sup).max() / pixel_mm) * pixel_mm
    v_lo = (corners @ sup).min()
    h = int(np.floor((v_hi - v_lo) / pixel_mm)) + 1
    w = int(np.floor((u_hi - u_lo) / pixel_mm)) + 1
    origin = plane.point + (u_lo - plane.point @ ant) * ant + (v_hi - plane.point @ sup) * sup
    aff = np.eye(4)
    aff[:3, 0] = -pixel_mm * sup
    aff[:3, 1] = pixel_mm * ant
    aff[:3, 2] = pixel_mm * plane.normal
    aff[:3, 3] = origin
    slc = Slice(np.zeros((h, w), np.float32), aff, pixel_mm, plane, np.zeros((h, w), bool))
    ijk = volume.to_voxel(slc.pixel_points().reshape(-1, 3))
    img = ndi.map_coordinates(volume.data, ijk.T, order=order, mode="constant", cval=0.0, prefilter=order > 1)
    hi = np.asarray(volume.shape) - 0.5
    inside = np.all((ijk >= -0.5) & (ijk <= hi), axis=1)
    return dataclasses.replace(slc, image=img.reshape(h, w).astype(np.float32), inside=inside.reshape(h, w))


def resample_mask(mask, mask_affine, slc: Slice, *, world_transform=None) -> np.ndarray:
    """A 3-D mask resampled onto a slice: trilinear interpolation of the 0/1 mask, >= 0.5.

    Parameters
    ----------
    mask : (I, J, K) array-like
        The 3-D mask (nonzero = inside), in any voxel order.
    mask_affine : (4, 4)
        The mask's voxel index to world mm.
    slc : Slice
    world_transform : (4, 4) or None
        If the mask lives in another world than the slice's (e.g. a reference made before a known pose):
        the transform from the mask's world to the slice's; the mask is sampled at its inverse.

    Returns
    -------
    (H, W) bool
    """
    from scipy import ndimage as ndi

    m = (np.asarray(mask) > 0).astype(np.float32)
    if m.ndim != 3:
        raise ValueError(f"mask has shape {m.shape}; pass a 3-D mask (use the slice's grid for a 2-D one)")
    pts = slc.pixel_points().reshape(-1, 3)
    if world_transform is not None:
        inv = np.linalg.inv(np.asarray(world_transform, np.float64))
        pts = pts @ inv[:3, :3].T + inv[:3, 3]
    inv = np.linalg.inv(np.asarray(mask_affine, np.float64))
    ijk = pts @ inv[:3, :3].T + inv[:3, 3]
    v = ndi.map_coordinates(m, ijk.T, order=1, mode="constant", cval=0.0)
    return (v >= 0.5).reshape(slc.shape)
