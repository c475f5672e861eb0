"""The guarded dynamics every fitting method ends with: :func:`settle` and the bounded relaxation.

* :func:`run_guarded` is the one stability guard of the fits: dt is at most ``cfg.dynamics.dt`` and at most
  90% of the scene's stability bound (:func:`jaxmesh.max_stable_dt`, strong image forces lower it),
  and a run that the guard still catches (non-finite, diverged, or an energy gain in a
  conservative, damped scene, i.e. a step overshooting the nonlinear image force) is rerun from
  the same start at half the dt, up to :data:`SETTLE_RETRIES` times. The dynamic fit's stages
  (:func:`settle`) and the model-driven stage (:mod:`jaxmesh.fitting.model_dynamic`) both use it.
* :func:`settle` runs the dynamics (paper eq. 1-4) to equilibrium, in chunks of
  :data:`CHUNK` steps that stop once the largest node speed is below ``cfg.dynamics.speed_tol``.
* :func:`relax` is the closing relaxation of every method: rest lengths reset to the current
  lengths (plastic creep) and the springs softened by ``relax_ks``, ``relax_rounds`` times, each
  reset clipped to within a factor ``1 + relax_bound`` of the rest lengths the fit arrived with,
  so that the boundary can reach edges the starting shape (or the shape model) does not span
  while the bend and boundary springs keep the outline smooth and the bound keeps it a CC (the
  shear springs are softened more, ``relax_shear_ks``, so the boundary can slide along the axis).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from ..geometry import to_device
from ..mesh import SpringKind
from ..simulate import simulate
from ..stability import NonFiniteError, Status, max_stable_dt
from .common import FieldCache, Stage, boundary_energy

__all__ = ["CHUNK", "SETTLE_RETRIES", "DeformContext", "guard_dt", "relax", "run_guarded", "settle"]

#: How often :func:`run_guarded` halves dt after a run the guard caught before it gives up.
SETTLE_RETRIES = 4

#: Steps per compiled chunk of :func:`settle`: a stage stops at the first chunk that converges.
CHUNK = 100

_BAD = (Status.NONFINITE, Status.DIVERGED, Status.ENERGY_GAIN)


@dataclasses.dataclass(frozen=True)
class DeformContext:
    """What a deformation stage needs besides the posed mesh: the fields, the polarity and the sampling."""

    fields: FieldCache
    polarity: float
    per_edge: int
    energy: float

    def term(self, sigma, mesh, *, k_reg=None):
        """The image term at ``sigma`` for ``mesh`` (``k_reg``: the region term's strength, None: the fit's).

        Its field carries its per-cell derivative maxima (:meth:`FieldCache.get`): every stage that
        takes this term runs under the guard, whose stability bound is then a masked max.
        """
        return self.fields.terms(sigma, mesh, polarity=self.polarity, per_edge=self.per_edge, k_reg=k_reg,
                                 cell_bounds=True)


def guard_dt(mesh, term, cfg) -> float:
    """The time step of a guarded stage: ``min(cfg.dynamics.dt, 0.9 * max_stable_dt(scene))``."""
    dyn = cfg.dynamics
    return min(float(dyn.dt), 0.9 * max_stable_dt(mesh, integrator=dyn.integrator, kv=dyn.kv, forces=(term,)))


def run_guarded(run: Callable[[float], tuple], mesh, term, cfg, *, name: str, sigma, dt: float | None = None):
    """Run ``run(dt) -> (mesh, status, steps)`` under the stability guard, halving dt on a caught step.

    ``status`` is the :class:`jaxmesh.stability.Status` code of the run (the worst of its parts). ``dt``: the
    first try's time step when the caller knows the scene's bound (default :func:`guard_dt`).
    Returns ``(mesh, dt, status name, steps)``; the name says how often dt was halved. An energy gain
    that persists through every halving, in a run that stays finite and bounded, is not a
    time-step instability (those vanish as dt shrinks) but an image energy that is not smooth
    where the mesh is (e.g. a very short polygon edge turning its normal): the run at the
    smallest dt is kept and its status says so.

    Raises
    ------
    jaxmesh.NonFiniteError
        When every try ends non-finite or diverged.
    """
    dt = guard_dt(mesh, term, cfg) if dt is None else float(dt)
    for attempt in range(SETTLE_RETRIES + 1):
        out, code, steps = run(dt)
        finite = bool(np.all(np.isfinite(np.asarray(out.x))))
        if int(code) not in _BAD and finite:
            break
        if attempt == SETTLE_RETRIES:
            if int(code) == Status.ENERGY_GAIN and finite:
                return out, dt, (f"ENERGY_GAIN at every dt down to {dt:.4g} ({SETTLE_RETRIES} halvings): not a "
                                 "time-step instability; the image energy is not smooth here"), int(steps)
            raise NonFiniteError(f"{name} stage (sigma {sigma}): the dynamics ended {Status(int(code)).name} even at "
                                 f"dt={dt:.4g} ({SETTLE_RETRIES} halvings); lower k_ext (now {cfg.energy.k_ext}) or "
                                 f"raise kv (now {cfg.dynamics.kv})")
        dt = dt / 2
    status = Status(int(code)).name + (f" (dt halved {attempt}x after the guard caught a step)" if attempt else "")
    return out, dt, status, int(steps)


def settle(mesh, term, cfg, *, name, sigma, steps=None, dt=None):
    """Dynamics (eq. 4 by default) to equilibrium under the internal and image forces, guarded.

    At most ``steps`` (default ``cfg.dynamics.steps``) steps, in chunks of :data:`CHUNK` that stop at the
    first one whose largest node speed falls below ``cfg.dynamics.speed_tol``; each chunk is checked by
    the guard (:func:`run_guarded`; ``dt`` as there).

    Returns
    -------
    mesh : Mesh
    stage : Stage
        Its ``energy`` is the boundary energy at the end; ``details["max_speed"]`` the largest
        node speed there (px per time unit: the equilibrium's residual).
    """
    total = cfg.dynamics.steps if steps is None else int(steps)
    speed = {}

    def run(dt):
        cur, taken, code = mesh, 0, Status.OK
        while taken < total:
            n = min(CHUNK, total - taken)
            cur, info = simulate(cur, dt=dt, steps=n, kv=cfg.dynamics.kv, forces=(term,), tol=cfg.dynamics.speed_tol,
                                 integrator=cfg.dynamics.integrator, return_info=True, raise_on_nonfinite=False,
                                 check_stability=False)
            code = int(info.status)
            taken += int(info.steps_taken)
            speed["max"] = float(info.max_speed)
            if code in _BAD or code == Status.CONVERGED:
                break
        return cur, code, taken

    out, dt, status, taken = run_guarded(run, mesh, term, cfg, name=name, sigma=sigma, dt=dt)
    e = float(boundary_energy(term, out.x))
    return out, Stage(name=name, sigma=float(sigma), steps=taken, status=status, energy=e, dt=dt,
                      details=dict(max_speed=speed.get("max", float("nan"))))


def relax(mesh, cfg, ctx: Any, *, name: str = "relax"):
    """The closing relaxation: ``relax_rounds`` rounds of creep under the image forces, bounded.

    Each round resets the rest lengths to the current lengths, clipped to within a factor
    ``1 + cfg.relax.bound`` of the rest lengths at the start of the relaxation (the fit's own:
    the init's, or the shape model's), softens the springs to ``relax_ks`` times their
    stiffness (the shear springs to ``relax_shear_ks`` times, when given) and settles
    (:func:`settle`) at the finest sigma, with the region term at ``cfg.relax.k_reg`` when given.
    ``ctx`` has ``term(sigma, mesh, k_reg=...)`` (:class:`DeformContext`).
    The rounds share one scene (the same springs, softening and image term), so the stability
    bound is computed for the first and reused (the guard still checks every run).

    Returns ``(mesh, stages)``; the mesh keeps its relaxed rest lengths and its original ks. A round
    that the guard cannot stabilise (:func:`run_guarded` gives up) is not kept: the relaxation stops
    with the mesh of the round before, and its stage says so.
    """
    stages = []
    if cfg.relax.ks is None or not cfg.relax.rounds:
        return mesh, stages
    # numpy on the concrete mesh (the preparation of each round; the settle itself is compiled)
    dtype = mesh.x.dtype
    ks0, rest0 = mesh.ks, np.asarray(mesh.rest, np.float64)
    soft = np.full(np.shape(ks0), float(cfg.relax.ks))
    if cfg.relax.shear_ks is not None:
        soft[np.asarray(mesh.kind) == SpringKind.SHEAR] = float(cfg.relax.shear_ks)
    ks_soft = to_device(np.asarray(ks0, np.float64) * soft, dtype)
    sigma = cfg.energy.sigmas[-1]
    if cfg.relax.bound is None:
        lo = hi = None
    else:
        lo, hi = rest0 / (1.0 + cfg.relax.bound), rest0 * (1.0 + cfg.relax.bound)
    dt = None
    for _ in range(cfg.relax.rounds):
        rest = np.asarray(mesh.lengths(), np.float64)
        rest = to_device(rest if lo is None else np.clip(rest, lo, hi), dtype)
        start = dataclasses.replace(mesh, rest=rest, ks=ks_soft, v=to_device(np.zeros(mesh.v.shape), dtype))
        term = ctx.term(sigma, start, k_reg=cfg.relax.k_reg)
        dt = guard_dt(start, term, cfg) if dt is None else dt
        try:
            mesh, st = settle(start, term, cfg, name=name, sigma=sigma, dt=dt)
        except NonFiniteError as e:
            stages.append(Stage(name=name, sigma=float(sigma), steps=0, status=f"REVERTED to the round before: {e}",
                                energy=float(boundary_energy(term, mesh.x))))
            break
        stages.append(st)
    return dataclasses.replace(mesh, ks=ks0), stages
