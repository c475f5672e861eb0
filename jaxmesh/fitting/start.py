"""The start of a fit: the init's medial axis with a standard thickness (a deviation from the paper).

The paper starts from a model placed by hand and keeps its rest lengths: every fit inherits the
start's shape. An init mask is a reliable guess of where the object lies, how long it is and how its
axis curves, but not of its thickness: a start 2 px too thin, or a thin arc drawn along the axis,
made the pose grid (which scales every spring alike) shrink the mesh onto part of the object, and a
start 2 px too thick made it grow onto the tissue around it; the bounded creep of the closing
relaxation could not undo either (on the MNI dev slices, areas from six reasonable starts spread by
44-195 %, ``experiments/measure_stability.py``). So by default (``ModelConfig.start_thickness =
"standard"``) the start keeps only the init's medial chain, and its boundary nodes are placed at the
standard half-thickness (:func:`standard_profile`) along the chain's normals, as fractions of the
chain's length (so that the profile scales with the object). The image then decides the thickness,
and the ends, as it does for a start of the right thickness. ``start_thickness="init"`` keeps the
init's own boundary (the fit before this change).

The standard profile is the corpus callosum's of the bundled MNI152 mid-sagittal slice (x = 0 mm; dev
data, ``experiments/splits.py``): its reference meshed with ``n_medial = 30`` nodes, the half-thickness
on each side over the medial chain's length at each node, sampled at the nodes' arc-length fractions
from the anterior end (``medial[0]``, the genu).
"""

from __future__ import annotations

import functools

import numpy as np

from ..mesh import Mesh
from ..templates import from_medial

__all__ = ["START_THICKNESS", "profile_of", "standard_profile", "with_standard_thickness"]

#: The values of ``ModelConfig.start_thickness``.
START_THICKNESS = ("standard", "init")

#: Nodes of the mesh the standard profile was measured on.
_PROFILE_NODES = 30


def _chain(mesh):
    """Positions, the medial chain, its cumulative arc length and its thickness origins (as
    :func:`jaxmesh.mesh_from_mask` casts its boundary rays: from each medial node, the end ones half-way to
    their neighbour)."""
    x = np.asarray(mesh.x, np.float64)
    med = x[np.asarray(mesh.medial)]
    if len(med) < 3:
        raise ValueError(f"the start has {len(med)} medial nodes; it needs at least 3")
    seg = np.linalg.norm(np.diff(med, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0.0:
        raise ValueError("the start's medial chain has zero length; pass an init mask of an elongated object")
    origins = med.copy()
    origins[0], origins[-1] = 0.5 * (med[0] + med[1]), 0.5 * (med[-2] + med[-1])
    return x, med, s, origins


def profile_of(mesh: Mesh):
    """``(s, left, right)``: the medial nodes' arc-length fractions and the half-thickness of each side (from the
    node's thickness origin, :func:`_chain`) over the chain's length, (M,) each."""
    x, _, s, origins = _chain(mesh)
    left = np.linalg.norm(x[np.asarray(mesh.left)] - origins, axis=1) / s[-1]
    right = np.linalg.norm(x[np.asarray(mesh.right)] - origins, axis=1) / s[-1]
    return s / s[-1], left, right


@functools.cache
def standard_profile():
    """The standard half-thickness profile, measured once: ``(s, left, right)`` (see the module text)."""
    from ..data import load_mni_slice
    from ..meshing import mesh_from_mask

    _, ref, _ = load_mni_slice(0)
    return profile_of(mesh_from_mask(ref, n_medial=_PROFILE_NODES, start="max_col"))


def with_standard_thickness(mesh: Mesh, profile=None) -> Mesh:
    """A new mesh on ``mesh``'s medial chain with the standard thickness (rest lengths: its own lengths).

    Parameters
    ----------
    mesh : Mesh
        A ladder mesh whose ``medial[0]`` is the anterior end.
    profile : (s, left, right) or None
        Half-thickness per side over the chain's length at arc fractions ``s``; None:
        :func:`standard_profile`.

    Returns
    -------
    Mesh
        The same medial nodes; each boundary node at ``origin +- h * length`` along the chain's normal (central
        differences; the origin is the node, the end ones half-way to their neighbour), ``h`` the profile
        interpolated at the node's arc fraction; springs, stiffness and masses of :func:`jaxmesh.templates.from_medial`
        (those of :func:`jaxmesh.mesh_from_mask`).
    """
    s0, left0, right0 = standard_profile() if profile is None else (np.asarray(p, np.float64) for p in profile)
    _, med, s, origins = _chain(mesh)
    frac = s / s[-1]
    t = np.gradient(med, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)  # "left" of the chain (jaxmesh's convention)
    hl = np.interp(frac, s0, left0) * s[-1]
    hr = np.interp(frac, s0, right0) * s[-1]
    return from_medial(med, origins + hl[:, None] * n, origins - hr[:, None] * n, dtype=mesh.x.dtype)
