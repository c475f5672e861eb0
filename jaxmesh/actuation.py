"""Spring actuation (paper sec. 3.2): change rest lengths while simulating, to equilibrium.

The operators (:mod:`jaxmesh.operators`) and the shape model's modes only compute new rest
lengths; :func:`actuate` runs the dynamics (:func:`jaxmesh.simulate`) while the rest lengths
move from the old to the new ones (a step or a smooth :class:`~jaxmesh.simulate.RestRamp`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax.numpy as jnp
import numpy as np

from .mesh import Mesh, is_concrete
from .simulate import RestRamp, simulate

__all__ = ["actuate"]


def actuate(
    mesh: Mesh,
    target,
    *,
    dt=0.05,
    steps: int = 3000,
    kv=0.5,
    ramp=0.0,
    start=0.0,
    tol=1e-3,
    forces=(),
    fixed=None,
    integrator="euler",
    record_every: int | None = None,
    return_info: bool = False,
    **simulate_kwargs,
):
    """Spring actuation (paper sec. 3.2): change rest lengths while simulating, to equilibrium.

    The rest lengths go from ``mesh.rest`` to the target's while the dynamics
    (eq. 1, 2, 4) keep running: a step change at ``start`` when ``ramp == 0``,
    or a smooth (smoothstep, C1) ramp from ``start`` to ``start + ramp``, for
    smooth, interactive-looking deformation. The simulation runs ``steps``
    steps of ``dt`` with viscous drag ``kv``; the mesh at the end is returned
    with the target rest lengths.

    Parameters
    ----------
    mesh : Mesh
        Initial state (positions, velocities, rest lengths).
    target : Mesh, (S,) array, or callable
        The new rest lengths: a mesh returned by an operator, the lengths
        themselves, or an operator ``Mesh -> Mesh`` (applied to ``mesh``), e.g.
        ``lambda m: jm.bulge(m, center=c, radius=40.0, amplitude=1.5)``.
    dt, steps, kv, forces, fixed, integrator
        As in :func:`jaxmesh.simulate`. Defaults (``dt=0.05``, ``kv=0.5``,
        3000 steps) settle a template ribbon (ks = 10, m = 1).
    ramp : float
        Duration of the change (time units); 0 for a step change.
    start : float
        Time at which the change begins.
    tol : float or None
        Equilibrium check: with concrete inputs, a RuntimeWarning is issued if the
        largest node speed at the end exceeds ``tol`` (pixels per unit time),
        naming the speed and the fix. None skips the check.
    record_every : int or None
        Record positions every ``record_every`` steps: the trajectory is
        ``info.trajectory`` (T, N, 2) at ``info.times``.
    return_info : bool
        Also return the :class:`jaxmesh.simulate.SimulationInfo`.
    **simulate_kwargs
        Passed to :func:`jaxmesh.simulate` (``check_stability``, ``checkpoint``, ...).

    Returns
    -------
    Mesh, or (Mesh, SimulationInfo)
        The equilibrium mesh (``rest`` = the target rest lengths).

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=21)
    >>> fat = jm.actuate(mesh, jm.bulge(mesh, center=(128.0, 128.0), radius=40.0, amplitude=1.5), ramp=20.0)
    """
    if not isinstance(mesh, Mesh):
        raise ValueError(f"actuate expects a jm.Mesh, got {type(mesh).__name__}")
    if isinstance(target, Mesh):
        new_rest = target.rest
    elif callable(target):
        out = target(mesh)
        if not isinstance(out, Mesh):
            raise ValueError(f"actuate: the operator returned {type(out).__name__}, expected a jm.Mesh")
        new_rest = out.rest
    else:
        new_rest = jnp.asarray(target, mesh.rest.dtype)
    new_rest = jnp.asarray(new_rest, mesh.rest.dtype)
    if new_rest.shape != mesh.rest.shape:
        raise ValueError(
            f"actuate: target rest lengths have shape {new_rest.shape}; expected {mesh.rest.shape} "
            "(one per spring of the mesh)"
        )
    if is_concrete(new_rest):
        host = np.asarray(new_rest)
        if not np.all(np.isfinite(host)) or (host.size and host.min() < 0):
            raise ValueError("actuate: target rest lengths must be finite and >= 0")
    for name, val in (("ramp", ramp), ("start", start)):
        if is_concrete(val) and not (math.isfinite(float(val)) and float(val) >= 0):
            raise ValueError(f"actuate: {name}={float(val)!r} must be finite and >= 0 (time units)")
    dtype = mesh.rest.dtype
    t0 = jnp.asarray(start, dtype)
    act = RestRamp(start=mesh.rest, end=new_rest, t0=t0, t1=t0 + jnp.asarray(ramp, dtype))
    res = simulate(
        mesh,
        dt=dt,
        steps=steps,
        kv=kv,
        forces=forces,
        fixed=fixed,
        integrator=integrator,
        actuation=act,
        record_every=record_every,
        return_info=True,
        **simulate_kwargs,
    )
    out, info = res
    out = dataclasses.replace(out, rest=new_rest)
    t_end = steps * float(np.asarray(dt)) if is_concrete(dt) else None
    if t_end is not None and is_concrete(ramp, start) and float(start) + float(ramp) > t_end:
        warnings.warn(
            f"actuate: the ramp ends at t={float(start) + float(ramp):.4g}, after the simulation "
            f"(t={t_end:.4g}), so the rest lengths never reached the target; raise steps",
            RuntimeWarning,
            stacklevel=2,
        )
    elif tol is not None and is_concrete(info.max_speed, tol):
        speed = float(info.max_speed)
        if not speed <= float(tol):
            warnings.warn(
                f"actuate: not at equilibrium after {steps} steps: largest node speed {speed:.3g} > "
                f"tol={float(tol):.3g} px/time; raise steps, adjust kv, or pass tol=None",
                RuntimeWarning,
                stacklevel=2,
            )
    return (out, info) if return_info else out
