"""The pose stage every fit starts with: the pose grid, then pose dynamics (paper sec. 3.3).

:func:`find_pose` runs :func:`jaxmesh.fitting.common.pose_search` (a coarse grid over translation,
rotation and scale at the grid's own, wider sigma, for the polarity :func:`~jaxmesh.fitting.common.choose_polarity`
picks, then a finer grid around the best pose) and then :func:`pose_dynamics`: the mesh moves as a
rigid body with scale under the net translation force, torque and dilation of its image forces (the
rotation and translation forces of Fig. 10 and global rest-length actuation, ``r = S r_old``), in the
generalised coordinates ``q = (t_row, t_col, angle, log S)``, integrated with paper eq. 4 and drag.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..cache import program
from ..geometry import pose_transform, to_device
from .common import Stage, boundary_energy, boundary_energy_fn, pose_search

__all__ = ["find_pose", "pose_dynamics"]


@program
def pose_dynamics(term, x0, c0, mass, q0, dt, gamma, steps_arr):
    """Rigid-body + scale dynamics of the mesh under its image forces (sec. 3.3), eq. 4 in ``q``.

    ``q = (t_row, t_col, angle, log S)`` with generalised masses ``sum m`` (translation) and
    ``S^2 sum m |x - c|^2`` (rotation, scale); the generalised force is ``J^T f``, the net force,
    torque and dilation of the image forces. Drag ``gamma``; ``steps_arr.shape[0]`` steps.
    """
    energy = boundary_energy_fn(term)
    d = x0 - jnp.reshape(c0, (1, 2))
    r2 = jnp.sum(mass[:, None] * d * d)
    msum = jnp.sum(mass)

    def gen_mass(q):
        s2 = jnp.exp(2 * q[3])
        return jnp.stack([msum, msum, s2 * r2, s2 * r2])

    def step(carry, _):
        q, p = carry
        force = -jax.grad(lambda qq: energy(pose_transform(x0, c0, qq)))(q)
        acc = force / gen_mass(q) - gamma * p
        p = p + acc * dt
        q = q + p * dt
        return (q, p), None

    (q, _), _ = jax.lax.scan(step, (q0, jnp.zeros_like(q0)), None, length=steps_arr.shape[0])
    return q


def find_pose(fields, cfg, mesh, c0, candidates, *, per_edge):
    """The pose grid (coarse at ``grid_sigma``, then fine) and ``cfg.pose_steps`` steps of :func:`pose_dynamics`,
    at ``sigmas[0]``.

    Returns
    -------
    best : GridResult
        The grid's result (its polarity and its image term at ``per_edge``).
    q : (4,) float64
        The pose ``(t_row, t_col, angle, log S)`` about ``c0``.
    energy : float
        The boundary energy at ``q``.
    stages : list of Stage
        ``"pose grid"`` and ``"pose dynamics"`` (reverted to the grid's pose, and said so, when the
        dynamics end non-finite or higher: very strong image forces make the rigid body unstable).
    """
    best = pose_search(fields, cfg, mesh, c0, candidates, per_edge=per_edge, refine=True)
    q, energy = np.asarray(best.pose, np.float64), best.energy
    stages = [Stage(name="pose grid", sigma=cfg.sigmas[0], steps=best.evaluated, status="OK", energy=energy,
                    details=dict(grid_sigma=cfg.coarse_grid_sigma))]
    if cfg.pose_steps:
        dt_ = mesh.x.dtype
        q_dyn = np.asarray(pose_dynamics(best.term, mesh.x, c0, mesh.mass, to_device(q, dt_), to_device(0.5, dt_),
                                         to_device(0.5, dt_), to_device(np.zeros(cfg.pose_steps))), np.float64)
        e = float(boundary_energy(best.term, pose_transform(mesh.x, c0, to_device(q_dyn, dt_))))
        ok = bool(np.all(np.isfinite(q_dyn))) and np.isfinite(e) and e <= energy
        if ok:
            q, energy = q_dyn, e
        stages.append(Stage(name="pose dynamics", sigma=cfg.sigmas[0], steps=cfg.pose_steps,
                            status="OK" if ok else "REVERTED to the grid pose", energy=energy))
    return best, q, energy, stages
