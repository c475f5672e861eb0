"""Direct similarity transforms of meshes and masks (no dynamics), built on :func:`jaxmesh.geometry.transform_points`.

For fitting a pose (:func:`transform_mesh` is differentiable) and for making perturbed starts
(:func:`transform_mask`). The transform through forces, as the paper does it, is :mod:`jaxmesh.pose`.
Coordinates are ``(row, col)`` pixels; angles radians, counterclockwise as displayed.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .forces import center_of_mass
from .geometry import concrete, rotation_matrix, to_device, transform_points
from .image.preprocess import binarize
from .mesh import Mesh

__all__ = ["transform_mask", "transform_mesh"]


def transform_mesh(mesh: Mesh, *, angle=0.0, scale=1.0, translation=(0.0, 0.0), center=None) -> Mesh:
    """Apply a similarity transform directly to a mesh's pose (no dynamics).

    Positions are transformed by :func:`transform_points` (about the centre
    of mass when ``center`` is None), velocities are rotated and scaled, and
    rest lengths are multiplied by ``|scale|``, so a mesh at rest stays at rest.
    Differentiable in every argument; for fitting a pose.

    Parameters
    ----------
    mesh : Mesh
    angle : float, radians, counterclockwise as displayed
    scale : float
    translation : (2,) float, (row, col) pixels
    center : (2,) float or None
        Fixed point; the mass-weighted centre of mass when None.

    Returns
    -------
    Mesh
    """
    if not isinstance(mesh, Mesh):
        raise ValueError(f"transform_mesh expects a jm.Mesh, got {type(mesh).__name__}")
    dtype = mesh.x.dtype
    if concrete(mesh, angle, scale, translation, center):  # numpy (no compiled program per operation)
        xn, mass = np.asarray(mesh.x, np.float64), np.asarray(mesh.mass, np.float64)
        if center is None:
            center = (mass @ xn) / np.sum(mass)
        x = transform_points(mesh.x, angle=angle, scale=scale, translation=translation, center=center)
        v = transform_points(mesh.v, angle=angle, scale=scale, center=(0.0, 0.0))  # s R v
        rest = to_device(abs(float(np.asarray(scale))) * np.asarray(mesh.rest, np.float64), dtype)
        return dataclasses.replace(mesh, x=x, v=v, rest=rest)
    if center is None:
        center = center_of_mass(mesh.x.T, mesh.mass)[:, 0]
    x = transform_points(mesh.x, angle=angle, scale=scale, translation=translation, center=center)
    rot = rotation_matrix(jnp.asarray(angle, dtype)).astype(dtype)
    s = jnp.asarray(scale, dtype)
    v = s * mesh.v @ rot.T
    return dataclasses.replace(mesh, x=x, v=v, rest=jnp.abs(s) * mesh.rest)



def transform_mask(mask, *, angle=0.0, scale=1.0, translation=(0.0, 0.0), center=None) -> np.ndarray:
    """A mask moved by a similarity transform about its centroid (or ``center``), nearest-neighbour.

    The same transform as :func:`jaxmesh.geometry.transform_points` (``p' = c + scale R(angle) (p - c) +
    translation``) applied to the mask's pixels: each output pixel takes the value at the inverse
    transform of its centre. ``angle`` radians counterclockwise as displayed, ``translation``
    (row, col) px. Used to make perturbed initialisations; the input is not modified.

    Returns
    -------
    (H, W) bool
    """
    from skimage.transform import warp

    m = binarize(mask)
    if center is None:
        rr, cc = np.nonzero(m)
        center = (rr.mean(), cc.mean())
    c = np.array([float(center[0]), float(center[1])])
    t = np.asarray(translation, float)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"transform_mask: scale={scale!r} must be a finite number > 0")

    def inverse(xy):
        # warp passes output (col, row) coordinates and wants input (col, row) back
        src = transform_points(xy[:, ::-1] - t, angle=-angle, scale=1.0 / scale, center=c)
        return np.asarray(src, np.float64)[:, ::-1]

    return warp(m.astype(float), inverse, order=0, mode="constant", cval=0.0, preserve_range=True) > 0.5
