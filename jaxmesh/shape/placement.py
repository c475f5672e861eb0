"""Placing a shape model on an image: the mean shape, its pose, and meshes with the model's topology.

:func:`procrustes_mean` is the mean node positions of the training meshes (generalised
Procrustes, rotation only, unit medial length); :func:`place_mean_shape` fits the least-squares
similarity (Umeyama, :func:`jaxmesh.geometry.similarity_fit`) from it to a target mesh or mask
(:meth:`jaxmesh.ShapeModel.place`); :func:`ladder_mesh` builds a mesh with a model's template.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ..geometry import default_float, similarity_fit
from ..mesh import Ladder, Mesh, ladder_table
from ..meshing import mesh_from_mask
from .modes import medial_length_np
from .pca import FULL_KINDS

__all__ = ["Placement", "ladder_mesh", "place_mean_shape", "procrustes_mean"]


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



def procrustes_mean(positions, n_medial: int) -> np.ndarray:
    """Generalised Procrustes mean (rotation only) of node positions scaled to unit medial length.

    Parameters
    ----------
    positions : sequence of (3M, 2) float
        Node positions of corresponding ladder meshes, (row, col).
    n_medial : int

    Returns
    -------
    (3M, 2) float
        Centred at the origin, unit medial length, rotated onto the first sample.
    """
    m = int(n_medial)
    shapes = []
    for x in positions:
        x = np.asarray(x, np.float64)
        shapes.append((x - x.mean(axis=0)) / medial_length_np(x, m))
    ref = shapes[0]
    mean = ref
    for _ in range(20):
        aligned = [(similarity_fit(x, mean, scale=False)[1] @ x.T).T for x in shapes]
        new = np.mean(aligned, axis=0)
        new = new - new.mean(axis=0)
        new = new / medial_length_np(new, m)
        rot = similarity_fit(new, ref, scale=False)[1]
        new = (rot @ new.T).T
        if np.max(np.abs(new - mean)) < 1e-13:
            return new
        mean = new
    return mean


def place_mean_shape(model, target, *, at_rest: bool = False, dtype=None) -> Placement:
    """The model's mean shape on ``target`` (a mesh of its template, or a mask); see :meth:`ShapeModel.place`."""
    if not isinstance(target, Mesh):
        target = mesh_from_mask(target, **model.mesh_options(), dtype=dtype)
    model.check_mesh(target)
    dtype = jnp.dtype(dtype) if dtype is not None else target.x.dtype
    tx = np.asarray(target.x, np.float64)
    s, rot, t, angle = similarity_fit(model.mean_shape, tx)
    rms = float(np.sqrt(np.mean(np.sum((s * model.mean_shape @ rot.T + t - tx) ** 2, axis=1))))
    x_rest = s * model.rest_shape @ rot.T + t
    sp = ladder_table(model.n_medial, FULL_KINDS)[0]
    rest = np.linalg.norm(x_rest[sp[:, 0]] - x_rest[sp[:, 1]], axis=1)  # = s * implied(rbar)
    x = x_rest if at_rest else s * model.mean_shape @ rot.T + t
    mesh = ladder_mesh(model.template, model.n_medial, x, rest, dtype=dtype)
    return Placement(mesh=mesh, scale=s, log_scale=math.log(s), angle=angle, translation=t, rms=rms)


def ladder_mesh(template: dict, n_medial: int, x, rest, *, dtype=None) -> Mesh:
    """A full ladder mesh with a model's constants (``template``: ks, kd, mass) at ``x`` (3M, 2) with ``rest`` (S,)."""
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    m = int(n_medial)
    springs, kind = ladder_table(m, FULL_KINDS)
    return Mesh(
        x=jnp.asarray(x, dtype), v=jnp.zeros((3 * m, 2), dtype),
        mass=jnp.asarray(template["mass"], dtype), springs=jnp.asarray(springs),
        rest=jnp.asarray(rest, dtype), ks=jnp.asarray(template["ks"], dtype),
        kd=jnp.asarray(template["kd"], dtype), kind=jnp.asarray(kind),
        medial=jnp.arange(0, m, dtype=jnp.int32), left=jnp.arange(m, 2 * m, dtype=jnp.int32),
        right=jnp.arange(2 * m, 3 * m, dtype=jnp.int32), layout=Ladder(m, FULL_KINDS))
