"""The pose stage every fit starts with: the pose grid, then pose dynamics (paper sec. 3.3).

:func:`find_pose` runs :func:`jaxmesh.fitting.common.pose_search` (a coarse grid over translation,
rotation and scale at the grid's own, wider sigma, for the polarity :func:`~jaxmesh.fitting.common.choose_polarity`
picks, then a finer grid around the best pose) and then :func:`pose_dynamics`: the mesh moves as a
rigid body with scale under the net translation force, torque and dilation of its image forces (the
rotation and translation forces of Fig. 10 and global rest-length actuation, ``r = S r_old``), in the
generalised coordinates ``q = (t_row, t_col, angle, log S)``, integrated with paper eq. 4 and drag.

The grid also tries axial stretches of the starting mesh (``stretches``, :func:`stretched`): a
similarity transform cannot make a short template as long as a long subject without making it too
thick, and its ends then sit inside the subject's (a genu hook inside a larger genu).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..cache import program
from ..equilibrium import equilibrium
from ..geometry import pose_transform, to_device
from ..mesh import SpringKind
from .common import Stage, boundary_energy, boundary_energy_fn, lower, pose_search

__all__ = ["AXIAL_KINDS", "POSE_TRUST", "find_pose", "pose_dynamics", "stretched"]

#: The springs an axial stretch actuates: those along the medial axis (stretch, bend hinges, boundary).
AXIAL_KINDS = (SpringKind.STRETCH, SpringKind.BEND, SpringKind.BOUNDARY)
#: The pose dynamics refine the grid's pose, within this trust region of it: a translation of at most the grid's
#: ``shift`` (px), a turn of at most 15 degrees and a scale by at most 1.25 (either way). The boundary energy of
#: a mesh grown over the bright tissue around a CC keeps falling as it grows (on a start 18 mm off, the pose
#: dynamics once scaled the mesh 36x): past the region, the pose is the grid's.
POSE_TRUST = dict(angle_deg=15.0, scale=1.25)


def _trusted(q, q_grid, shift):
    d = np.asarray(q, np.float64) - np.asarray(q_grid, np.float64)
    return bool(np.hypot(d[0], d[1]) <= max(float(shift), 1.0) and abs(np.degrees(d[2])) <= POSE_TRUST["angle_deg"]
                and abs(d[3]) <= np.log(POSE_TRUST["scale"]))


@program
def _settled(mesh, rest):
    return equilibrium(mesh, rest=rest, iters=30, tol=1e-4)


def stretched(mesh, factor: float):
    """``mesh`` stretched along its medial axis by ``factor``, by spring actuation (paper sec. 3.2).

    The rest lengths of the springs along the axis (:data:`AXIAL_KINDS`) are multiplied by ``factor``
    (thickness and shear springs keep theirs), the mesh is moved to the static equilibrium of its
    springs (:func:`jaxmesh.equilibrium`, tethered to where it was), and its rest lengths are then set
    to its new lengths, so it is at rest as the shape a fit starts from. ``factor == 1``: ``mesh``.
    Returns None when the equilibrium is not finite.
    """
    if float(factor) == 1.0:
        return mesh
    dt_ = mesh.x.dtype
    axial = np.isin(np.asarray(mesh.kind), np.asarray(AXIAL_KINDS, np.int32))
    rest = to_device(np.asarray(mesh.rest, np.float64) * np.where(axial, float(factor), 1.0), dt_)
    x = _settled(mesh, rest)
    if not bool(jnp.all(jnp.isfinite(x))):
        return None
    out = dataclasses.replace(mesh, x=x, v=jnp.zeros_like(x), rest=rest)
    return dataclasses.replace(out, rest=out.lengths())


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


def find_pose(fields, cfg, mesh, c0, candidates, *, per_edge, stretches=(1.0,)):
    """The pose grid (coarse at ``grid_sigma``, then fine) for each axial stretch of ``mesh``, and
    ``cfg.pose.pose_steps`` steps of :func:`pose_dynamics` for the best, at ``sigmas[0]``.

    Each factor of ``stretches`` gives a starting mesh (:func:`stretched`, about its own centroid;
    1.0: ``mesh`` about ``c0``) and its own grid; the stretch and pose of lowest boundary energy at
    ``sigmas[0]`` are kept (the same energy, sampling and sigma for every stretch).

    Returns
    -------
    best : GridResult
        The grid's result (its polarity and its image term at ``per_edge``).
    q : (4,) float64
        The pose ``(t_row, t_col, angle, log S)`` about the returned centre.
    energy : float
        The boundary energy at ``q``.
    stages : list of Stage
        ``"pose grid"`` (its ``details``: the chosen ``stretch`` and each stretch's energy) and
        ``"pose dynamics"`` (reverted to the grid's pose, and said so, when the dynamics end non-finite,
        higher, or outside :data:`POSE_TRUST` of the grid's pose: very strong image forces make the rigid
        body unstable, and a mesh grown over the tissue around the object keeps lowering its energy).
    mesh, c0
        The starting mesh of the chosen stretch and its pose centre.
    """
    tried = []
    for factor in stretches:
        m = stretched(mesh, factor)
        if m is None:
            continue
        c = c0 if m is mesh else to_device(np.mean(np.asarray(m.x, np.float64), axis=0), mesh.x.dtype)
        tried.append((float(factor), m, c, pose_search(fields, cfg, m, c, candidates, per_edge=per_edge, refine=True)))
    if not tried:  # no stretch settled: the mesh as given
        tried.append((1.0, mesh, c0, pose_search(fields, cfg, mesh, c0, candidates, per_edge=per_edge, refine=True)))
    chosen = tried[0]  # the first stretch (1.0 first by default) unless another is lower beyond a tie
    for t in tried[1:]:
        if lower(t[3].energy, chosen[3].energy):
            chosen = t
    factor, mesh, c0, best = chosen
    q, energy = np.asarray(best.pose, np.float64), best.energy
    stages = [Stage(name="pose grid", sigma=cfg.energy.sigmas[0], steps=sum(t[3].evaluated for t in tried), status="OK",
                    energy=energy, details=dict(grid_sigma=cfg.coarse_grid_sigma, stretch=factor,
                                                stretch_energies=[(t[0], t[3].energy) for t in tried]))]
    if cfg.pose.pose_steps:
        dt_ = mesh.x.dtype
        q_dyn = np.asarray(pose_dynamics(best.term, mesh.x, c0, mesh.mass, to_device(q, dt_), to_device(0.5, dt_),
                                         to_device(0.5, dt_), to_device(np.zeros(cfg.pose.pose_steps))), np.float64)
        e = float(boundary_energy(best.term, pose_transform(mesh.x, c0, to_device(q_dyn, dt_))))
        finite = bool(np.all(np.isfinite(q_dyn))) and np.isfinite(e)
        trusted = finite and _trusted(q_dyn, q, cfg.pose.shift)
        ok = trusted and not lower(energy, e)  # not higher than the grid's pose, beyond the tie tolerance
        if ok:
            q, energy = q_dyn, e
        status = ("OK" if ok else "REVERTED to the grid pose" if not finite or trusted
                  else "REVERTED to the grid pose: the dynamics left its trust region")
        stages.append(Stage(name="pose dynamics", sigma=cfg.energy.sigmas[0], steps=cfg.pose.pose_steps, status=status,
                            energy=energy))
    return best, q, energy, stages, mesh, c0
