"""Image force terms for :func:`jaxmesh.simulate` (paper eq. 3 and the polarity, medial and region terms).

Each term is a pytree with ``__call__(x, v, t, mesh) -> (2, N)`` force and, where it is
conservative, ``energy((2, N) x)`` (so that ``-grad E`` is the force and the fits can use ``E``),
plus ``max_stiffness(mesh)`` for the stability bound. Polygon terms sample the boundary polygon
(:meth:`jaxmesh.Mesh.outline_index`) at a fixed count per edge, so meshes of one topology share a
compiled program.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import concrete as is_concrete
from ..geometry import perp, to_device, to_device_many
from .field import ImageField, image_force

__all__ = ["EdgeForce", "MedialRidgeForce", "OutlineSamples", "PolarityEdgeForce", "PolygonEdgeForce", "RegionForce",
           "boundary_nodes", "polygon_samples"]


# ------------------------------------------------------------------------------------------
# force terms
# ------------------------------------------------------------------------------------------
def boundary_nodes(mesh) -> np.ndarray:
    """Default nodes that feel image forces: left and right boundary nodes plus both tips."""
    return np.unique(np.concatenate([np.asarray(mesh.left), np.asarray(mesh.right),
                                     np.asarray(mesh.medial)[[0, -1]]])).astype(np.int32)


def polygon_samples(mesh, *, spacing: float = 1.0, min_per_edge: int = 1, per_edge: int | None = None):
    """Fixed sampling of the boundary polygon at about ``spacing`` px of arc length.

    The polygon is ``medial[0], left..., medial[-1], right reversed...`` (closed).
    Returns ``(a, b, tau, w)``: sample ``s`` lies at ``(1 - tau_s) x[a_s] + tau_s
    x[b_s]`` on the edge from node ``a_s`` to ``b_s``; ``w_s = 1/n_edge`` so each
    edge carries the weight of one node. Counts come from the mesh's current
    edge lengths (numpy, outside jit), or are ``per_edge`` on every edge (a
    fixed sample count, so that meshes of one topology share one compiled
    program); the parametric positions then move with the nodes.
    """
    idx = np.asarray(mesh.outline_index()).astype(np.int32)
    a, b = idx, np.roll(idx, -1)
    if per_edge is not None:  # the positions are not read (no wait for a mesh still being computed)
        counts = np.full(len(a), max(1, int(per_edge)))
    else:
        x = np.asarray(mesh.x, np.float64)
        lengths = np.linalg.norm(x[b] - x[a], axis=1)
        counts = np.maximum(min_per_edge, np.ceil(lengths / float(spacing)).astype(int))
    aa = np.repeat(a, counts)
    bb = np.repeat(b, counts)
    n = np.repeat(counts, counts)
    k = np.arange(len(n)) - np.repeat(np.cumsum(counts) - counts, counts)  # each sample's index on its edge
    tau = (k + 0.5) / n
    w = 1.0 / n
    return aa, bb, tau, w


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EdgeForce:
    """Paper eq. 3 at nodes: ``f_i = k_ext grad P(x_i)`` for ``i`` in ``nodes``.

    Build with :meth:`create`; by default ``nodes`` are the boundary nodes and
    both tips (:func:`boundary_nodes`).
    """

    field: ImageField
    k_ext: Any
    nodes: Any

    @classmethod
    def create(cls, field, mesh, *, k_ext=1.0, nodes=None):
        nodes = boundary_nodes(mesh) if nodes is None else np.asarray(nodes, np.int32)
        return cls(field=field, k_ext=jnp.asarray(k_ext, mesh.x.dtype), nodes=jnp.asarray(nodes))

    def __call__(self, x, v, t, mesh):
        pts = x[:, self.nodes].T
        f = image_force(self.field, pts, self.k_ext).astype(x.dtype)
        return jnp.zeros_like(x).at[:, self.nodes].add(f.T)

    def energy(self, x):
        """The potential of the force, ``E = -k_ext sum_i P(x_i)`` over ``nodes``, for (2, N) positions."""
        return -self.k_ext * jnp.sum(self.field.value(x[:, self.nodes].T))

    def max_stiffness(self, mesh):
        """Bound of the force's Jacobian norm, ``|k_ext| max ||Hessian P||`` (force per px).

        The max is taken within :data:`STIFFNESS_REACH` px of the mesh's bounding box.
        :func:`jaxmesh.simulate` adds it to the stiffest spring mode in its stability bound.
        """
        return jnp.abs(self.k_ext) * self.field.reach_bounds(mesh)[1][0]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class OutlineSamples:
    """Fixed sample points on the boundary polygon (:func:`polygon_samples`), shared by the polygon terms.

    Sample ``s`` lies at ``(1 - tau_s) x[a_s] + tau_s x[b_s]`` on the edge from node ``a_s`` to
    ``b_s`` and carries weight ``w_s``; the parametric positions move with the nodes.
    """

    a: Any
    b: Any
    tau: Any
    w: Any

    @classmethod
    def create(cls, mesh, *, spacing=1.0, per_edge=None):
        a, b, tau, w = polygon_samples(mesh, spacing=spacing, per_edge=per_edge)
        dt = mesh.x.dtype
        if is_concrete(a, b, tau, w):
            a, b, tau, w = to_device_many((a, None), (b, None), (tau, dt), (w, dt))
            return cls(a=a, b=b, tau=tau, w=w)
        return cls(a=jnp.asarray(a), b=jnp.asarray(b), tau=jnp.asarray(tau, dt), w=jnp.asarray(w, dt))

    def points(self, x):
        """(2, N) positions -> (P, 2) sample points on the polygon edges."""
        xa, xb = x[:, self.a], x[:, self.b]
        return (xa * (1 - self.tau)[None, :] + xb * self.tau[None, :]).T

    def edges(self, x):
        """(2, P) edge vectors ``x_b - x_a`` of the samples' edges."""
        return x[:, self.b] - x[:, self.a]

    def node_load(self, mesh):
        """Largest ``sum_s w_s c_i(s)`` over nodes i, c = 1 - tau at node a_s and tau at b_s.

        With the per-sample Hessians bounded by ``h``, the Jacobian of a polygon
        term ``sum_s w_s F(p_s)`` is bounded by ``h`` times this (block Gershgorin,
        since the two coefficients of a sample sum to 1).
        """
        n = mesh.x.shape[-2]
        load = jnp.zeros((n,), self.w.dtype).at[self.a].add(self.w * (1 - self.tau)).at[self.b].add(self.w * self.tau)
        return jnp.max(load)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PolygonEdgeForce:
    """Eq. 3 sampled densely along the boundary polygon: ``-grad`` of ``-k_ext sum_s w_s P(p_s)``.

    Each sample ``p_s`` on the edge ``(a_s, b_s)`` passes ``k_ext w_s grad P(p_s)``
    to its two nodes with weights ``1 - tau_s`` and ``tau_s``. Build with
    :meth:`create` (sampling from :func:`polygon_samples`).
    """

    field: ImageField
    k_ext: Any
    samples: OutlineSamples

    @classmethod
    def create(cls, field, mesh, *, k_ext=1.0, spacing=1.0, per_edge=None):
        return cls(field=field, k_ext=jnp.asarray(k_ext, mesh.x.dtype),
                   samples=OutlineSamples.create(mesh, spacing=spacing, per_edge=per_edge))

    def energy(self, x):
        """``E = -k_ext sum_s w_s P(p_s)`` for (2, N) positions."""
        return -self.k_ext * jnp.sum(self.samples.w * self.field.value(self.samples.points(x)))

    def __call__(self, x, v, t, mesh):
        return -jax.grad(self.energy)(x).astype(x.dtype)

    def max_stiffness(self, mesh):
        """Bound of the force's Jacobian norm, ``|k_ext| max ||Hessian P|| max_i load_i`` (force per px).

        The max is taken within :data:`STIFFNESS_REACH` px of the mesh's bounding box.
        """
        return jnp.abs(self.k_ext) * self.field.reach_bounds(mesh)[1][0] * self.samples.node_load(mesh)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PolarityEdgeForce:
    """Polarity-aware edge force: ``-grad`` of ``E = k_ext sum_s w_s polarity (grad I_s(p_s) . n_out,s)``.

    ``n_out`` is the outward unit normal of the polygon edge carrying sample
    ``s`` (``perp`` of the edge direction: the polygon ``medial[0], left...,
    medial[-1], right reversed`` runs counterclockwise around the left side's
    normal). With ``polarity = +1`` (bright object) ``E`` is lowest where the
    intensity falls most steeply outward, so a node near the band's *inner*
    ridge of ``||grad I_s||`` is not trapped there. ``field`` is an
    :func:`intensity_field` (channels ``I_s, dI/drow, dI/dcol``).
    """

    field: ImageField
    k_ext: Any
    polarity: Any
    samples: OutlineSamples

    @classmethod
    def create(cls, field, mesh, *, polarity=1.0, k_ext=1.0, spacing=1.0, per_edge=None):
        dt = mesh.x.dtype
        if is_concrete(k_ext, polarity):
            k_ext, polarity = to_device_many((k_ext, dt), (polarity, dt))
        else:
            k_ext, polarity = jnp.asarray(k_ext, dt), jnp.asarray(polarity, dt)
        return cls(field=field, k_ext=k_ext, polarity=polarity,
                   samples=OutlineSamples.create(mesh, spacing=spacing, per_edge=per_edge))

    def energy(self, x):
        g = self.field.sample(self.samples.points(x), slice(1, 3))  # (2, P): the gradient channels
        e = self.samples.edges(x)
        sq = jnp.sum(e * e, axis=0)
        ok = sq > 1e-20
        inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
        n_out = perp(e, axis=0) * inv[None, :]
        dn = jnp.sum(g * n_out, axis=0)
        return self.k_ext * self.polarity * jnp.sum(self.samples.w * dn)

    def __call__(self, x, v, t, mesh):
        return -jax.grad(self.energy)(x).astype(x.dtype)

    def max_stiffness(self, mesh):
        """The field part of the force's Jacobian norm: ``|k_ext| max ||Hessian (n . grad I_s)|| max_i load_i``.

        The max is taken within :data:`STIFFNESS_REACH` px of the mesh's bounding
        box. This is the part that grows with ``k_ext`` and as ``sigma`` shrinks.
        The part from turning the edge normals (about ``k_ext |grad I_s| /
        |edge|``) is left out: it is large on very short edges, yet bounded
        in force (normals are unit vectors), so it does not make the
        dynamics diverge, and counting it would reject time steps that work.
        """
        hess = self.field.reach_bounds(mesh)[1]
        load = self.samples.node_load(mesh)
        return jnp.abs(self.k_ext * self.polarity) * jnp.sqrt(hess[1] ** 2 + hess[2] ** 2) * load


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MedialRidgeForce:
    """Optional medial-feature force: ``f_i = k_med polarity grad I_s(x_i)`` on medial nodes.

    Pulls medial nodes up the intensity ridge of a bright band (polarity +1) or
    down a dark valley (-1); the tips are excluded by default because they sit
    on the boundary. ``field`` is an :func:`intensity_field`.
    """

    field: ImageField
    k_med: Any
    polarity: Any
    nodes: Any

    @classmethod
    def create(cls, field, mesh, *, k_med=0.5, polarity=1.0, include_tips=False):
        med = np.asarray(mesh.medial)
        nodes = med if include_tips else med[1:-1]
        dt = mesh.x.dtype
        return cls(field=field, k_med=jnp.asarray(k_med, dt), polarity=jnp.asarray(polarity, dt),
                   nodes=jnp.asarray(nodes.astype(np.int32)))

    def __call__(self, x, v, t, mesh):
        g = self.field.sample(x[:, self.nodes].T, slice(1, 3))  # (2, K): the gradient channels
        return jnp.zeros_like(x).at[:, self.nodes].add((self.k_med * self.polarity * g).astype(x.dtype))

    def max_stiffness(self, mesh):
        """Bound of the force's Jacobian norm, ``|k_med| max ||d(grad I_s)/dx||_F`` (force per px).

        The max is taken within :data:`STIFFNESS_REACH` px of the mesh's bounding box.
        """
        grad = self.field.reach_bounds(mesh)[0]
        return jnp.abs(self.k_med * self.polarity) * jnp.sqrt(grad[1] ** 2 + grad[2] ** 2)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RegionForce:
    """Region term: ``-grad`` of ``E = -k_reg integral_mesh f dA`` (see :func:`region_field`).

    The area integral is evaluated as ``sum_s G(p_s) (-e_col,s) w_s`` over the
    polygon samples: the divergence theorem with the outward normal
    ``perp(e)`` of each edge ``e`` (the polygon runs counterclockwise as
    displayed). With ``f = 1`` it is the polygon's area.
    """

    field: ImageField
    k_reg: Any
    samples: OutlineSamples

    @classmethod
    def create(cls, field, mesh, *, k_reg=1.0, spacing=1.0, per_edge=None):
        xp = to_device if is_concrete(k_reg) else jnp.asarray
        return cls(field=field, k_reg=xp(k_reg, mesh.x.dtype),
                   samples=OutlineSamples.create(mesh, spacing=spacing, per_edge=per_edge))

    def integral(self, x):
        """``integral over the polygon of f dA`` for (2, N) positions."""
        g = self.field.value(self.samples.points(x))
        return jnp.sum(self.samples.w * g * (-self.samples.edges(x)[1]))

    def energy(self, x):
        return -self.k_reg * self.integral(x)

    def __call__(self, x, v, t, mesh):
        return -jax.grad(self.energy)(x).astype(x.dtype)

