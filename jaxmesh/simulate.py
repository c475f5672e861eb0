"""The compiled dynamics: :func:`simulate` (paper eq. 1, 2 and 4), internal forces, spring actuation.

:func:`simulate` is one ``jax.jit`` around one ``lax.scan`` (two nested scans when recording a
trajectory or checkpointing). Inside it positions are ``(2, N)``. It checks ``dt`` against the
integrator's stability bound (:mod:`jaxmesh.stability`) before the scan and reports NaN,
divergence and energy gain after it (:class:`~jaxmesh.stability.Status`). :class:`RestRamp` is
spring actuation (paper sec. 3.2): rest lengths that change while the dynamics run.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .cache import program
from .forces import Drag, spring_forces, spring_pair_force
from .geometry import safe_norm, to_device
from .integrators import get_integrator
from .mesh import Ladder, Mesh, is_concrete, ladder_groups
from .stability import (
    DIVERGENCE_FACTOR,
    ENERGY_GAIN_RTOL,
    NonFiniteError,
    Status,
    dt_bound,
    is_conservative,
    scene_energy,
    stability_bound,
    stiffness_mode,
    terms_stiffness,
    with_terms,
)

__all__ = ["LADDER_MIN_MEDIAL", "RestRamp", "SimulationInfo", "internal_forces", "simulate"]


# -----------------------------------------------------------------------------------------
# Internal forces: general scatter path and the ladder slice path
# -----------------------------------------------------------------------------------------
def _ladder_spring_forces(x, v, rest, ks, kd, layout: Ladder):
    m = layout.n_medial
    xb, vb = x.reshape(2, 3, m), v.reshape(2, 3, m)
    f = jnp.zeros_like(xb)
    off = 0
    for _, bi, si, bj, sj, count in ladder_groups(m, layout.kinds):
        sl = slice(off, off + count)
        fi = spring_pair_force(
            xb[:, bi, si : si + count],
            xb[:, bj, sj : sj + count],
            vb[:, bi, si : si + count],
            vb[:, bj, sj : sj + count],
            rest[sl],
            ks[sl],
            kd[sl],
        )
        f = f.at[:, bi, si : si + count].add(fi).at[:, bj, sj : sj + count].add(-fi)
        off += count
    return f.reshape(2, 3 * m)


#: Smallest ladder (medial nodes) for which ``structured=None`` picks the slice path.
#: Measured on a 2-core x86-64 CPU (``jaxmesh bench``): XLA's gather/scatter is faster
#: below about 1000 medial nodes (fewer, larger kernels), the slice path above, where
#: the scatter's working set leaves the cache.
LADDER_MIN_MEDIAL = 1000


def internal_forces(mesh: Mesh, x, v, *, structured: bool | None = None):
    """Spring forces (paper eq. 2) on ``(2, N)`` positions/velocities of ``mesh``.

    ``structured=True`` uses contiguous slices of the regular ladder (needs a
    :class:`~jaxmesh.mesh.Ladder` layout); ``False`` the general gather/scatter;
    ``None`` (default) picks the slice path for ladders of at least
    :data:`LADDER_MIN_MEDIAL` medial nodes, the faster choice measured on CPU.
    Both paths give the same forces (to rounding).
    """
    if structured is None:
        use_ladder = mesh.layout is not None and mesh.layout.n_medial >= LADDER_MIN_MEDIAL
    else:
        use_ladder = bool(structured)
    if use_ladder:
        if mesh.layout is None:
            raise ValueError("structured=True needs a mesh with a Ladder layout; pass structured=None")
        return _ladder_spring_forces(x, v, mesh.rest, mesh.ks, mesh.kd, mesh.layout)
    return spring_forces(x, v, mesh.springs, mesh.rest, mesh.ks, mesh.kd)


# -----------------------------------------------------------------------------------------
# simulate
# -----------------------------------------------------------------------------------------
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SimulationInfo:
    """What :func:`simulate` reports with ``return_info=True``.

    Attributes
    ----------
    trajectory : (T, N, 2) float or None
        Positions at t = 0 and every ``record_every`` steps (None if not recorded).
    times : (T,) float or None
        Times of the recorded frames.
    status : int
        A :class:`Status` value.
    steps_taken : int
        Steps actually integrated (fewer than ``steps`` when converged early).
    first_nonfinite_step : int
        1-based step at which the state first became non-finite, or -1.
    max_speed : float
        Largest node speed ``|v_i|`` at the end.
    dt_bound : float
        The integrator's stability bound for this mesh (inf for implicit ones).
    energy : (2,) float or None
        Total energy (springs + kinetic + external potentials + the integrator's
        ``energy_offset``) at the start and at the end, when it was checked (scenes of
        conservative and damping forces, no actuation), else None.
    """

    trajectory: Any
    times: Any
    status: Any
    steps_taken: Any
    first_nonfinite_step: Any
    max_speed: Any
    dt_bound: Any
    energy: Any = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RestRamp:
    """Spring actuation (paper sec. 3.2): rest lengths that change while the dynamics run.

    ``rest(t) = start + s(t) (end - start)`` with ``s`` ramping smoothly
    (smoothstep, C1) from 0 at ``t0`` to 1 at ``t1``, held at the ends. With
    ``t1 <= t0`` the change is a step at ``t0``. Pass it as
    ``simulate(..., actuation=RestRamp(...))``; the mesh's own ``rest`` is then
    ignored.

    Parameters
    ----------
    start, end : (S,) float
        Rest lengths before and after, pixels.
    t0, t1 : float
        Start and end times of the ramp.
    """

    start: Any
    end: Any
    t0: Any = 0.0
    t1: Any = 0.0

    def rest(self, t):
        span = self.t1 - self.t0
        s = jnp.where(span > 0, (t - self.t0) / jnp.where(span > 0, span, 1.0), jnp.where(t >= self.t0, 1.0, 0.0))
        s = jnp.clip(s, 0.0, 1.0)
        s = s * s * (3.0 - 2.0 * s)
        return self.start + s.astype(self.start.dtype) * (self.end - self.start)


def _max_speed(v):
    return jnp.sqrt(jnp.max(v[0] * v[0] + v[1] * v[1]))


@program(
    static_argnames=("integ", "steps", "record_every", "checkpoint", "use_tol", "want_bound", "structured",
                     "check_energy"),
)
def _simulate_core(mesh, dt, terms, inv_mass, tol, kv_bound, actuation, *, integ, steps, record_every,
                   checkpoint, use_tol, want_bound, structured, check_energy=False):
    dtype = mesh.x.dtype
    dt = jnp.asarray(dt, dtype)

    def accel(x, v, t):
        m = mesh if actuation is None else dataclasses.replace(mesh, rest=actuation.rest(t))
        f = internal_forces(m, x, v, structured=structured)
        for term in terms:
            f = f + term(x, v, t, mesh)
        return f * inv_mass[None, :]

    x0, v0 = mesh.x.T, mesh.v.T
    state0 = integ.init(accel, x0, v0, jnp.zeros((), dtype))

    def one(carry, _):
        state, k, done, bad = carry
        t = k.astype(dtype) * dt
        new = integ.step(accel, state, t, dt)
        active = k < steps
        if use_tol:
            active = active & ~done
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, state)
        finite = jnp.all(jnp.isfinite(new.x)) & jnp.all(jnp.isfinite(new.v))
        bad = jnp.where((bad < 0) & ~finite & active, k + 1, bad)
        k = k + active.astype(k.dtype)
        if use_tol:
            done = done | (_max_speed(new.v) < tol)
        return (new, k, done, bad), None

    carry0 = (state0, jnp.zeros((), jnp.int32), jnp.zeros((), bool), -jnp.ones((), jnp.int32))
    if record_every is None and not checkpoint:
        carry, _ = jax.lax.scan(one, carry0, None, length=steps)
        traj = times = None
    else:
        chunk = record_every if record_every is not None else max(1, math.isqrt(steps - 1) + 1)
        n_chunks = -(-steps // chunk)

        def inner(carry):
            carry, _ = jax.lax.scan(one, carry, None, length=chunk)
            return carry

        if checkpoint:
            inner = jax.checkpoint(inner)

        def outer(carry, _):
            carry = inner(carry)
            out = (carry[0].x, carry[1].astype(dtype) * dt) if record_every is not None else None
            return carry, out

        carry, outs = jax.lax.scan(outer, carry0, None, length=n_chunks)
        if record_every is not None:
            traj = jnp.concatenate([x0[None], outs[0]], axis=0).transpose(0, 2, 1)
            times = jnp.concatenate([jnp.zeros((1,), dtype), outs[1]])
        else:
            traj = times = None

    state, k, done, bad = carry
    rest_end = mesh.rest if actuation is None else actuation.rest(k.astype(dtype) * dt)
    d_end = state.x[:, mesh.springs[:, 0]] - state.x[:, mesh.springs[:, 1]]
    strain = jnp.max(jnp.abs(safe_norm(d_end, axis=0) - rest_end)) if mesh.springs.shape[0] else jnp.zeros((), dtype)
    # the mesh's own scale: its longest rest or starting length (a mesh that starts far from
    # its rest lengths, e.g. after jm.scale(mesh, factor=0.01), has not diverged at step 1)
    size = jnp.maximum(jnp.max(rest_end, initial=0.0), jnp.max(mesh.lengths(), initial=0.0))
    diverged = strain > DIVERGENCE_FACTOR * jnp.maximum(size, 1.0)
    if want_bound:
        frozen = jax.lax.stop_gradient((mesh, kv_bound, inv_mass, terms))
        w2, g = stiffness_mode(frozen[0], kv=frozen[1], inv_mass=frozen[2])
        w2 = with_terms(w2, terms_stiffness(frozen[3], frozen[0]), frozen[2])
        bound = jax.lax.stop_gradient(stability_bound(integ, w2, g))
    else:
        bound = jnp.asarray(jnp.nan, dtype)
    gained = jnp.zeros((), bool)
    energy = None
    if check_energy:
        frozen = jax.lax.stop_gradient((mesh, terms, x0, v0, state.x, state.v, inv_mass, dt))
        m0, tt, xa, va, xb, vb, im, h = frozen
        (e0, scale), (e1, _) = (scene_energy(integ, m0, tt, x_, v_, im, h) for x_, v_ in ((xa, va), (xb, vb)))
        # plus a floor at the energies' rounding noise: a spring's length is known to about
        # eps * |x|, so near rest the energies differ by noise of order sum ks (eps |x|)^2
        big = jnp.max(jnp.abs(xa)) + jnp.max(m0.rest, initial=0.0) + 1.0
        noise = jnp.sum(m0.ks) * (jnp.finfo(dtype).eps * big) ** 2
        gained = e1 - e0 > ENERGY_GAIN_RTOL * scale + 1e3 * noise
        if integ.explicit:
            drag = kv_bound if kv_bound is not None else jnp.zeros((), dtype)
            gained = gained & ((jnp.max(mesh.kd, initial=0.0) > 0) | (drag > 0))
        energy = jnp.stack([e0, e1])
    status = jnp.where(
        bad >= 0,
        Status.NONFINITE,
        jnp.where(
            diverged,
            Status.DIVERGED,
            jnp.where(
                gained,
                Status.ENERGY_GAIN,
                jnp.where(want_bound & (dt > bound), Status.UNSTABLE_DT,
                          jnp.where(done, Status.CONVERGED, Status.OK)),
            ),
        ),
    ).astype(jnp.int32)
    out = dataclasses.replace(mesh, x=state.x.T, v=state.v.T)
    info = SimulationInfo(
        trajectory=traj,
        times=times,
        status=status,
        steps_taken=k,
        first_nonfinite_step=bad,
        max_speed=_max_speed(state.v),
        dt_bound=bound,
        energy=energy,
    )
    return out, info


def _is_number_like(a) -> bool:
    return isinstance(a, (int, float, np.number, np.ndarray, jax.Array)) and not isinstance(a, bool)


def simulate(
    mesh: Mesh,
    *,
    dt,
    steps: int,
    integrator="euler",
    kv=None,
    forces=(),
    fixed=None,
    actuation=None,
    tol=None,
    record_every: int | None = None,
    checkpoint: bool = False,
    return_info: bool = False,
    check_stability: bool = True,
    raise_on_nonfinite: bool = True,
    structured: bool | None = None,
):
    """Simulate the mesh dynamics (paper eq. 1, 2 and 4) for ``steps`` steps of ``dt``.

    The total force on node i is the Hooke-plus-damping spring force (eq. 2),
    plus viscous drag ``-kv v_i`` when ``kv`` is given, plus every term in
    ``forces`` (user, translation, rotation or image forces; eq. 1). One
    ``jax.jit``-compiled ``lax.scan``.

    Parameters
    ----------
    mesh : Mesh
        Initial positions ``x`` and velocities ``v``, (N, 2), (row, col) pixels.
    dt : float
        Time step. Traced: a new value does not recompile.
    steps : int
        Number of steps (static).
    integrator : str or Integrator
        ``"euler"`` (paper eq. 4, the reference; default), ``"forward_euler"``,
        ``"verlet"``, ``"rk4"`` or ``"implicit_euler"`` (stable on stiff scenes).
    kv : float or None
        Viscous drag constant. ``None`` compiles no drag term; any float (0.0
        included) is traced.
    forces : tuple of force terms
        Extra terms, e.g. ``(jm.UserForce(...), jm.RotationForce(alpha))``. A term
        not given is neither computed nor compiled.
    fixed : int array-like or None
        Indices of nodes held fixed (infinite mass).
    actuation : RestRamp or None
        Time-varying rest lengths (spring actuation, paper sec. 3.2); an object
        with ``rest(t) -> (S,)``. None keeps ``mesh.rest``.
    tol : float or None
        Stop early once the largest node speed falls below ``tol`` (a masked
        scan, so ``grad`` still works). ``None`` compiles no test.
    record_every : int or None
        Record positions every ``record_every`` steps (returned in the info).
    checkpoint : bool
        Rematerialise the scan body in chunks (``jax.checkpoint``), so that
        ``grad`` over a long rollout stores O(sqrt(steps)) states, not O(steps).
    return_info : bool
        Also return a :class:`SimulationInfo` (trajectory, status, ...).
    check_stability : bool
        With concrete inputs, raise a ValueError when ``dt`` exceeds the explicit
        integrator's stability bound; under a caller's jit/vmap/grad, compute
        the bound in the graph and report ``Status.UNSTABLE_DT`` in the info.
        The bound is that of the stiffest spring mode plus the stiffness the
        force terms declare (``max_stiffness``: image forces, ``k_ext`` times the
        field's curvature near the mesh; user forces, their spring constant; see
        :func:`terms_stiffness`). ``False`` is the explicit override.
    raise_on_nonfinite : bool
        With concrete inputs, raise :class:`NonFiniteError` (naming the first bad
        step) if the state becomes NaN or inf, diverges while finite
        (``Status.DIVERGED``), or, on a damped scene whose forces all have an
        energy, gains energy (``Status.ENERGY_GAIN``, see :data:`ENERGY_GAIN_RTOL`).
        ``False`` reports it only in the info's status (requires ``return_info=True``).
    structured : bool or None
        Force the ladder slice path (True) or the general scatter path (False);
        None picks the faster one for the mesh (see :func:`internal_forces`).

    Returns
    -------
    Mesh, or (Mesh, SimulationInfo) with ``return_info=True``
        The mesh with the new ``x`` and ``v``.

    Raises
    ------
    ValueError
        On bad options, or (concrete inputs) a dt past the stability bound.
    NonFiniteError
        (concrete inputs) if the state became non-finite.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=11)
    >>> out = jm.simulate(jm.bulge(mesh, center=(128.0, 128.0), radius=40.0, amplitude=1.5),
    ...                   dt=0.05, steps=200, kv=0.5)
    """
    if not isinstance(mesh, Mesh):
        raise ValueError(f"simulate expects a jm.Mesh, got {type(mesh).__name__}")
    integ = get_integrator(integrator)
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps={steps!r} must be a positive int")
    steps = int(steps)
    if record_every is not None:
        if isinstance(record_every, bool) or not isinstance(record_every, (int, np.integer)) or record_every < 1:
            raise ValueError(f"record_every={record_every!r} must be a positive int or None")
        record_every = int(min(record_every, steps))
    if not isinstance(forces, (tuple, list)):
        forces = (forces,)
    for term in forces:
        if not callable(term):
            raise ValueError(f"forces entry {term!r} is not a force term; pass objects like jm.UserForce(...)")
    if return_info is False and raise_on_nonfinite is False:
        raise ValueError("raise_on_nonfinite=False needs return_info=True, or a NaN state would pass silently")
    if mesh.x.ndim != 2:
        raise ValueError(
            f"simulate takes one mesh, got x of shape {mesh.x.shape}; use jax.vmap(simulate) for a batch"
        )
    dtype = mesh.x.dtype
    if actuation is not None and not callable(getattr(actuation, "rest", None)):
        raise ValueError(f"actuation={actuation!r} must have a rest(t) method, e.g. "
                         "jaxmesh.simulate.RestRamp(start, end, t0, t1)")
    concrete = is_concrete(mesh, dt, kv, tuple(forces), fixed, tol, actuation)
    for name, val in (("dt", dt), ("kv", kv), ("tol", tol)):
        if val is None:
            continue
        if not _is_number_like(val) and not isinstance(val, jax.core.Tracer):
            raise ValueError(f"{name}={val!r} must be a number")
        if concrete:
            fv = float(np.asarray(val))
            if not np.isfinite(fv) or fv < 0 or (name == "dt" and fv == 0):
                raise ValueError(f"{name}={fv!r} must be finite and " + ("> 0" if name == "dt" else ">= 0"))

    # concrete scalars and inv_mass stay numpy: the compiled call transfers its leaves in one batch
    inv_mass = (1.0 / np.asarray(mesh.mass)).astype(mesh.mass.dtype) if concrete else 1.0 / mesh.mass
    if fixed is not None:
        inv_mass = to_device(inv_mass) if concrete else inv_mass
        idx = jnp.asarray(fixed, jnp.int32).reshape(-1)
        if concrete and idx.size and (int(idx.min()) < 0 or int(idx.max()) >= mesh.n_nodes):
            raise ValueError(f"fixed node indices must be in [0, {mesh.n_nodes - 1}]; got {np.asarray(idx)}")
        inv_mass = inv_mass.at[idx].set(0.0)
        mesh = dataclasses.replace(mesh, v=mesh.v.at[idx].set(0.0))
    terms = tuple(forces)
    as_array = (lambda a, d: np.asarray(a, d)) if concrete else jnp.asarray
    kv_b = None if kv is None else as_array(kv, dtype)
    if kv is not None:
        terms = (Drag(kv_b),) + terms

    bound = None
    if check_stability and concrete and integ.explicit:
        bound, w2, g, k_terms = dt_bound(integ, mesh, kv_b, inv_mass, terms)
        bound = float(bound)
        dtv = float(np.asarray(dt))
        if dtv > bound:
            w = math.sqrt(max(float(w2), 0.0))
            extra = f"; the force terms add stiffness {float(k_terms):.3g}/px" if float(k_terms) else ""
            raise ValueError(
                f"dt={dtv:.4g} exceeds the stability bound {bound:.4g} of integrator '{integ.name}' "
                f"for this mesh (stiffest mode w={w:.4g}/time, damping {float(g):.3g}/time{extra}); "
                f"lower dt below {bound:.4g}, choose integrator='implicit_euler', "
                "or pass check_stability=False to override"
            )
    want_bound = bool(check_stability and not concrete and return_info and integ.explicit)
    out, info = _simulate_core(
        mesh,
        dt,
        terms,
        inv_mass,
        None if tol is None else as_array(tol, dtype),
        kv_b,
        actuation,
        integ=integ,
        steps=steps,
        record_every=record_every,
        checkpoint=bool(checkpoint),
        use_tol=tol is not None,
        want_bound=want_bound,
        structured=structured,
        check_energy=bool(actuation is None and is_conservative(terms)),
    )
    if bound is not None:
        info = dataclasses.replace(info, dt_bound=jnp.asarray(bound, dtype))
    elif concrete and not integ.explicit:
        info = dataclasses.replace(info, dt_bound=jnp.asarray(jnp.inf, dtype))
    if concrete and raise_on_nonfinite:
        bad = int(info.first_nonfinite_step)
        if bad >= 0:
            b = "" if bound is None else f" (stability bound {bound:.4g})"
            raise NonFiniteError(
                f"simulate: the state became NaN/inf at step {bad} of {steps} "
                f"(t={bad * float(np.asarray(dt)):.4g}) with integrator '{integ.name}', "
                f"dt={float(np.asarray(dt)):.4g}{b}; lower dt, add damping (kv), "
                "or weaken the external forces"
            )
        if int(info.status) == Status.DIVERGED:
            raise NonFiniteError(
                f"simulate: the mesh diverged (a spring ended more than {DIVERGENCE_FACTOR:g}x the mesh's size away "
                f"from its rest length) with integrator '{integ.name}', dt={float(np.asarray(dt)):.4g}; "
                "lower dt, add damping (kv), or weaken the external forces (k_ext)"
            )
        if int(info.status) == Status.ENERGY_GAIN:
            e0, e1 = (float(e) for e in np.asarray(info.energy))
            raise NonFiniteError(
                f"simulate: the total energy grew from {e0:.4g} to {e1:.4g} although every force in the scene is "
                f"conservative or damping, with integrator '{integ.name}', dt={float(np.asarray(dt)):.4g}: the "
                "steps overshoot a nonlinear force; lower dt, or weaken the external forces (k_ext)"
            )
    return (out, info) if return_info else out

