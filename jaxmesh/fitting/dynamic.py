"""Segmentation by dynamics (paper sec. 2, 3.1 and 3.3): ``segment(..., method="dynamic")``.

The paper's physics end to end:

1. **Start.** The init mask is meshed (:func:`jaxmesh.mesh_from_mask`) and used
   as a rough location, size and shape only.
2. **Pose search** (:func:`jaxmesh.fitting.common.pose_search`). A coarse grid over
   translation, rotation and scale of the starting mesh keeps the pose with the lowest
   boundary energy at the coarsest smoothing (``sigmas[0]``), then a finer grid around it.
   This gives the capture range for starts that are several px off, rotated or 10% too
   small; image forces alone reach only a few sigma.
3. **Pose dynamics** (sec. 3.3). The mesh moves as a rigid body under the net
   translation force and torque of the image forces (the rotation and
   translation forces of Fig. 10), and scales by global rest-length actuation
   (``r = S r_old``) driven by their net dilation. Generalised coordinates
   ``q = (t_row, t_col, angle, log S)``, masses ``sum m``, ``sum m |x - c|^2``,
   integrated with paper eq. 4 and damping.
4. **Deformation** (sec. 2, eq. 1-4). Full mesh dynamics, internal springs at the
   posed rest lengths plus image forces, with sigma running coarse to fine
   (``sigmas[1:]``), each stage until max |v| < ``speed_tol``.
5. **Relaxation.** Rest lengths are relaxed to the current lengths and the
   springs softened (``relax_ks``), so that the boundary can follow the image
   where the subject's shape differs from the init (thickness, arch height),
   while the bend and shear springs keep it smooth: a weak or missing edge does
   not let it leak.

The output mask is ``rasterize(fitted mesh)``: the model is the product.
The image force is the polarity-aware edge force by default
(:class:`jaxmesh.image.PolarityEdgeForce`); ``image_term="potential"`` uses paper
eq. 3 sampled along the boundary polygon and ``"nodes"`` eq. 3 at the nodes only.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import pose_transform
from ..meshing import mesh_from_mask, rasterize
from ..simulate import simulate
from ..stability import NonFiniteError, Status, max_stable_dt
from ..transforms import transform_mesh
from .common import (
    FieldCache,
    FitConfig,
    SegmentInfo,
    Stage,
    boundary_energy_fn,
    check_inputs,
    polarity_candidates,
    pose_search,
    samples_per_edge,
)

__all__ = ["SETTLE_RETRIES", "DeformContext", "DynamicConfig", "pose_dynamics", "segment_dynamic", "settle"]


@dataclasses.dataclass(frozen=True)
class DynamicConfig(FitConfig):
    """Options of the dynamic segmentation (``segment(..., method="dynamic")``).

    Attributes
    ----------
    n_medial, sigmas, image_term, polarity, k_ext, k_reg, spacing, shift, shift_step, angles, scales
        The mesh, the image energy and the pose grid (:class:`jaxmesh.fitting.common.FitConfig`).
    model_levels, model_modes, mode_bound
        The shape model's active modes, when a model is given (:func:`jaxmesh.segment_with_model`).
    dt, kv, steps
        Time step (the largest used: each stage takes at most 90% of its
        scene's stability bound), drag, and the maximum steps per stage.
    speed_tol : float
        A stage has converged when the largest node speed falls below this, px per time unit.
    integrator : str
        Integrator of the deformation stages (``"euler"``, paper eq. 4, by default).
    pose_steps : int
        Steps of pose dynamics after the grid.
    relax_ks : float or None
        Spring softening factor of the relaxation stage (None: no relaxation).
    relax_rounds : int
        Relaxation rounds; each resets the rest lengths to the current lengths
        (plastic creep), so the shape can drift further from the init's.
    tol : float or None
        Deprecated name of ``speed_tol``.
    """

    dt: float = 0.1
    integrator: str = "euler"
    kv: float = 1.0
    steps: int = 400
    speed_tol: float = 0.02
    pose_steps: int = 300
    relax_ks: float | None = 0.3
    relax_rounds: int = 3
    tol: float | None = None

    def __post_init__(self):
        super().__post_init__()
        self.alias("tol", "speed_tol")
        self.check_positive("dt", "kv", "speed_tol", zero_ok=("kv",))
        if self.relax_ks is not None and not 0 < self.relax_ks <= 1:
            raise ValueError(f"relax_ks={self.relax_ks!r} must be in (0, 1] or None")


@jax.jit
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


#: How often :func:`settle` halves dt after a run the guard caught before it gives up.
SETTLE_RETRIES = 4


def settle(mesh, term, cfg, *, name, sigma, steps=None):
    """Dynamics (eq. 4 by default) to equilibrium under the internal and image forces.

    dt is at most ``cfg.dt`` and at most 90% of the scene's stability bound
    (strong image forces lower it). The bound is linear: a run that the guard
    still catches (non-finite, diverged, or an energy gain in a conservative,
    damped scene, i.e. a step overshooting the nonlinear image force) is rerun
    from the same start at half the dt, up to :data:`SETTLE_RETRIES` times, and
    the stage records the dt it used.

    Returns
    -------
    mesh : Mesh
    stage : Stage
        Its ``energy`` is the boundary energy at the end.

    Raises
    ------
    jaxmesh.NonFiniteError
        When every try fails.
    """
    steps = cfg.steps if steps is None else int(steps)
    dt = min(cfg.dt, 0.9 * max_stable_dt(mesh, integrator=cfg.integrator, kv=cfg.kv, forces=(term,)))
    bad = (Status.NONFINITE, Status.DIVERGED, Status.ENERGY_GAIN)
    for attempt in range(SETTLE_RETRIES + 1):
        out, info = simulate(mesh, dt=dt, steps=steps, kv=cfg.kv, forces=(term,), tol=cfg.speed_tol,
                             integrator=cfg.integrator, return_info=True, raise_on_nonfinite=False)
        code = int(info.status)
        if code not in bad and np.all(np.isfinite(np.asarray(out.x))):
            break
        if attempt == SETTLE_RETRIES:
            raise NonFiniteError(f"{name} stage (sigma {sigma}): the dynamics ended {Status(code).name} even at "
                                 f"dt={dt:.4g} ({SETTLE_RETRIES} halvings); lower k_ext (now {cfg.k_ext}) or raise "
                                 f"kv (now {cfg.kv})")
        dt = dt / 2
    e = float(boundary_energy_fn(term)(out.x))
    status = Status(code).name + (f" (dt halved {attempt}x after the guard caught a step)" if attempt else "")
    return out, Stage(name=name, sigma=float(sigma), steps=int(info.steps_taken), status=status, energy=e, dt=dt)


@dataclasses.dataclass(frozen=True)
class DeformContext:
    """What a deformation stage needs besides the posed mesh: the fields, the polarity and the sampling."""

    fields: FieldCache
    polarity: float
    per_edge: int
    energy: float

    def term(self, sigma, mesh):
        """The image term at ``sigma`` for ``mesh``."""
        return self.fields.terms(sigma, mesh, polarity=self.polarity, per_edge=self.per_edge)


#: A deformation stage: ``deform(mesh, ctx) -> (mesh, energy, stages)``.
Deform = Callable[[Any, DeformContext], tuple]


def deform_by_dynamics(mesh, cfg: DynamicConfig, ctx: DeformContext):
    """Step 4: full mesh dynamics at each deformation sigma, coarse to fine. Returns (mesh, energy, stages)."""
    stages, energy = [], ctx.energy
    for sigma in cfg.stage_sigmas:
        mesh, st = settle(mesh, ctx.term(sigma, mesh), cfg, name="deform", sigma=sigma)
        stages.append(st)
        energy = st.energy
    return mesh, energy, stages


def relax(mesh, cfg: DynamicConfig, ctx: DeformContext):
    """Step 5: rest lengths reset to the current lengths and springs softened, ``relax_rounds`` times.

    Returns ``(mesh, stages)``; the mesh keeps its relaxed rest lengths and its original ks.
    """
    stages = []
    if cfg.relax_ks is None:
        return mesh, stages
    ks0 = mesh.ks
    sigma = cfg.sigmas[-1]
    for _ in range(cfg.relax_rounds):
        mesh = dataclasses.replace(mesh, rest=mesh.lengths(), ks=ks0 * cfg.relax_ks, v=jnp.zeros_like(mesh.v))
        mesh, st = settle(mesh, ctx.term(sigma, mesh), cfg, name="relax", sigma=sigma)
        stages.append(st)
    return dataclasses.replace(mesh, ks=ks0), stages


def segment_dynamic(image, init_mask, cfg: DynamicConfig, *, init_mesh=None, dtype=None, deform: Deform | None = None,
                    method: str = "dynamic"):
    """The dynamic fit (see the module docstring); ``deform`` replaces step 4 (the model-driven stage).

    Returns ``(mask, mesh, info)`` as :func:`jaxmesh.segment`.
    """
    img, m = check_inputs(image, init_mask)
    mesh0 = init_mesh if init_mesh is not None else mesh_from_mask(m, n_medial=cfg.n_medial, dtype=dtype)
    t0 = time.perf_counter()
    per_edge = samples_per_edge(mesh0, cfg.spacing)
    dt_ = mesh0.x.dtype
    fields = FieldCache(cfg, img, m, dt_)
    x0 = mesh0.x
    c0 = jnp.mean(x0, axis=0)

    # 2. pose search: a coarse grid (over both polarities unless given), then a fine one around the best
    best = pose_search(fields, cfg, mesh0, c0, polarity_candidates(cfg, img, m), per_edge=per_edge, refine=True)
    q, energy = best.pose, best.energy
    stages = [Stage(name="pose grid", sigma=cfg.sigmas[0], steps=best.evaluated, status="OK", energy=energy)]

    # 3. pose dynamics: translation and rotation forces plus global scale actuation
    if cfg.pose_steps:
        q_dyn = np.asarray(pose_dynamics(best.term, x0, c0, mesh0.mass, jnp.asarray(q, dt_), jnp.asarray(0.5, dt_),
                                         jnp.asarray(0.5, dt_), jnp.zeros(cfg.pose_steps)), np.float64)
        e = float(boundary_energy_fn(best.term)(pose_transform(x0, c0, jnp.asarray(q_dyn, dt_))))
        # the pose dynamics must not undo the grid: a non-finite or higher-energy pose (very strong image
        # forces make the rigid-body dynamics unstable) is reported and the grid's pose kept
        ok = bool(np.all(np.isfinite(q_dyn))) and np.isfinite(e) and e <= energy
        if ok:
            q, energy = q_dyn, e
        stages.append(Stage(name="pose dynamics", sigma=cfg.sigmas[0], steps=cfg.pose_steps,
                            status="OK" if ok else "REVERTED to the grid pose", energy=energy))
    mesh = transform_mesh(mesh0, angle=float(q[2]), scale=float(np.exp(q[3])), translation=tuple(q[:2]),
                          center=tuple(np.asarray(c0)))

    # 4. deformation, coarse to fine (or the replacement stage), 5. relaxation
    ctx = DeformContext(fields=fields, polarity=best.polarity, per_edge=per_edge, energy=energy)
    if deform is not None:
        mesh, energy, more = deform(mesh, ctx)
    else:
        mesh, energy, more = deform_by_dynamics(mesh, cfg, ctx)
    stages += more
    mesh, more = relax(mesh, cfg, ctx)
    stages += more
    if more:
        energy = more[-1].energy
    mesh = dataclasses.replace(mesh, v=jnp.zeros_like(mesh.v))
    seconds = time.perf_counter() - t0
    info = SegmentInfo(method=method, polarity=best.polarity,
                       pose=dict(translation=(float(q[0]), float(q[1])), angle=float(q[2]), scale=float(np.exp(q[3]))),
                       stages=stages, seconds=seconds, energy=energy, init_mesh=mesh0)
    return rasterize(mesh, img.shape), mesh, info
