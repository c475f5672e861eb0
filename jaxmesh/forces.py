"""Force terms of paper eq. 1-2 and sec. 3.3, one small pure function or term each.

Inside the compiled dynamics positions and velocities are held as ``(2, N)``
arrays (structure of arrays: row 0 holds the row coordinates, row 1 the column
coordinates); it keeps the spring kernel vectorised along the long axis. The
public :class:`~jaxmesh.Mesh` keeps ``(N, 2)``.

A *scene* is the internal springs (eq. 2) plus a tuple of force terms. Each term
is a pytree (its parameters are traced leaves, so they can be differentiated and
changed without recompiling) with one method::

    term(x, v, t, mesh) -> (2, N) force

where ``x, v`` are ``(2, N)``, ``t`` is the simulation time and ``mesh`` is the
:class:`~jaxmesh.Mesh` being simulated (for masses and node roles). New terms
(image forces, say) only need that method: :func:`jaxmesh.simulate` sums
whatever terms it is given, and a term it is not given is neither computed nor
compiled.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from .geometry import TINY, perp

__all__ = [
    "Drag",
    "RotationForce",
    "TranslationForce",
    "UserForce",
    "center_of_mass",
    "drag_force",
    "kinetic_energy",
    "spring_energy",
    "spring_forces",
    "spring_pair_force",
]

def spring_pair_force(xi, xj, vi, vj, rest, ks, kd):
    """Hooke plus damping force on node i of each spring s_ij (paper eq. 2).

    ``f_i = -ks (|x_i - x_j| - r_ij) u - kd ((v_i - v_j) . u) u`` with
    ``u = (x_i - x_j) / |x_i - x_j|``; node j receives ``-f_i``.
    A zero-length spring has no direction, and gives zero force (finite value
    and gradient).

    Parameters
    ----------
    xi, xj, vi, vj : (2, S) float
        Endpoint positions, (row, col) pixels, and velocities, structure-of-arrays layout.
    rest, ks, kd : (S,) float
        Rest length, Hooke constant and damping constant.

    Returns
    -------
    (2, S) float
        The force on node i.
    """
    d = xi - xj
    sq = d[0] * d[0] + d[1] * d[1]
    ok = sq > TINY
    length = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    inv = jnp.where(ok, 1.0 / jnp.where(ok, length, 1.0), 0.0)
    dv = vi - vj
    rel_speed = (dv[0] * d[0] + dv[1] * d[1]) * inv
    mag = -(ks * (length - rest) + kd * rel_speed) * inv
    return d * mag[None, :]


def spring_forces(x, v, springs, rest, ks, kd):
    """Total spring force on every node (paper eq. 2), general topology.

    Parameters
    ----------
    x, v : (2, N) float
        Positions (row, col pixels) and velocities, structure-of-arrays layout.
    springs : (S, 2) int
        Terminal node indices.
    rest, ks, kd : (S,) float

    Returns
    -------
    (2, N) float
        Forces; each spring adds ``f_i`` at ``i`` and ``-f_i`` at ``j``, so the
        internal forces sum to zero.
    """
    i, j = springs[:, 0], springs[:, 1]
    f = spring_pair_force(x[:, i], x[:, j], v[:, i], v[:, j], rest, ks, kd)
    out = jnp.zeros_like(x)
    return out.at[:, i].add(f).at[:, j].add(-f)


def drag_force(v, kv):
    """Viscous drag ``f_i = -k_v v_i`` (paper sec. 2, under eq. 2)."""
    return -kv * v


def center_of_mass(x, mass):
    """Mass-weighted centre ``c = sum m_i x_i / sum m_i`` of (2, N) positions -> (2, 1)."""
    return jnp.sum(x * mass[None, :], axis=1, keepdims=True) / jnp.sum(mass)


def spring_energy(mesh):
    """Elastic energy ``sum ks/2 (|x_i - x_j| - r_ij)^2`` of a mesh (the potential of eq. 2's Hooke term)."""
    return 0.5 * jnp.sum(mesh.ks * (mesh.lengths() - mesh.rest) ** 2)


def kinetic_energy(mesh):
    """Kinetic energy ``sum m_i |v_i|^2 / 2``."""
    return 0.5 * jnp.sum(mesh.mass[:, None] * mesh.v * mesh.v)


def _field(**kw):
    return dataclasses.field(**kw)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Drag:
    """Viscous drag term ``-k_v v`` (paper sec. 2). ``kv`` is traced (0.0 included)."""

    kv: Any

    def __call__(self, x, v, t, mesh):
        return drag_force(v, self.kv)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class UserForce:
    """A user's 'mouse' force (paper sec. 2 and Fig. 3).

    The dynamic force of a spring of stiffness ``stiffness`` and zero rest length
    from node ``node`` to the user's point of application ``p(t)``, which moves
    along a piecewise-linear trajectory: ``f = stiffness (p(t) - x_node) -
    damping v_node``.

    Parameters
    ----------
    node : int
        Index of the dragged node.
    points : (T, 2) float
        Trajectory of the point of application, (row, col) pixels.
    times : (T,) float
        Increasing times at which ``points`` are reached; ``p(t)`` is held at the
        ends. A single point (T = 1) is a fixed target.
    stiffness : float
        Spring constant of the mouse spring.
    damping : float
        Optional damping on the dragged node (default 0).
    """

    node: Any
    points: Any
    times: Any
    stiffness: Any
    damping: Any = 0.0

    def __post_init__(self):
        pts = self.points
        if isinstance(pts, (jax.Array,)) or hasattr(pts, "shape"):
            if pts.ndim < 2 or pts.shape[-1] != 2:
                raise ValueError(f"UserForce points has shape {pts.shape}; expected (T, 2) (row, col) points")
            if hasattr(self.times, "shape") and self.times.shape != pts.shape[:-1]:
                raise ValueError(
                    f"UserForce times has shape {self.times.shape}; expected {pts.shape[:-1]} to match points"
                )

    def target(self, t):
        """Point of application at time ``t`` -> (2,) (row, col)."""
        return jnp.stack(
            [jnp.interp(t, self.times, self.points[:, 0]), jnp.interp(t, self.times, self.points[:, 1])]
        )

    def __call__(self, x, v, t, mesh):
        p = self.target(t)
        f = self.stiffness * (p - x[:, self.node]) - self.damping * v[:, self.node]
        return jnp.zeros_like(x).at[:, self.node].add(f.astype(x.dtype))

    def max_stiffness(self, mesh):
        """The mouse spring's stiffness ``|stiffness|`` (force per px), for the stability bound."""
        return jnp.abs(self.stiffness)


def user_force(node, points, *, times=None, stiffness=1.0, damping=0.0, dtype=None) -> UserForce:
    """Build a :class:`UserForce` from array-likes; ``times`` default to 0, 1, 2, ..."""
    pts = jnp.atleast_2d(jnp.asarray(points, dtype))
    if times is None:
        times = jnp.arange(pts.shape[0], dtype=pts.dtype)
    return UserForce(
        node=jnp.asarray(node, jnp.int32),
        points=pts,
        times=jnp.asarray(times, pts.dtype),
        stiffness=jnp.asarray(stiffness, pts.dtype),
        damping=jnp.asarray(damping, pts.dtype),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TranslationForce:
    """Translation force ``f_i = m_i a`` on every node (paper sec. 3.3, Fig. 10b).

    A uniform acceleration ``a`` (2,) in (row, col) pixels per unit time squared:
    an unresisted mesh moves rigidly, and internal springs are not strained.
    """

    acceleration: Any

    def __call__(self, x, v, t, mesh):
        return mesh.mass[None, :] * jnp.reshape(self.acceleration, (2, 1)).astype(x.dtype)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RotationForce:
    """Rotation force about the centre of mass (paper sec. 3.3, Fig. 10a).

    ``f_i = m_i alpha |x_i - c| n_i`` where ``n_i`` is the unit normal to the
    line from the centre of mass ``c`` to ``x_i``, always in the same sense:
    counterclockwise as displayed for ``alpha > 0``, clockwise for ``alpha < 0``.
    This is an angular acceleration ``alpha`` (radians per unit time squared) of
    a rigid body; the springs supply the centripetal force.
    """

    alpha: Any

    def __call__(self, x, v, t, mesh):
        c = center_of_mass(x, mesh.mass)
        return (self.alpha * mesh.mass)[None, :] * perp(x - c, axis=0)
