"""Affine transformations through forces (paper sec. 3.3, Figs. 10-11).

Through forces, as in the paper: a rotation is driven by rotation forces on all
nodes, normal to the line from each node to the centre of mass, all in one
sense (Fig. 10a); a translation by forces on all nodes along the desired
translation (Fig. 10b); scaling by actuating every spring, ``r = S r_old``
(:func:`jaxmesh.scale`). To *reach* a requested offset or angle and stop
there, the magnitudes follow a pulse that starts and ends at rest. A
translation uses one period of a sine, ``a(t) = a0 sin(2 pi t / T)``; for
paper eq. 4 the amplitude a0 is calibrated on the discrete update itself
(``x_N - x_0 = dt^2 sum_k (N - k) a_k``), so the centre of mass lands on the
requested offset to rounding (internal forces sum to zero). A rotation uses
the same field shape as the paper with its angular acceleration steered
(:class:`RotationDrive`): the feed-forward of a rigid turn plus a feedback on
the angle reached, which corrects what an elastic mesh loses as it stretches
under the centripetal load. No viscous drag is used (drag would resist the
rigid motion); the springs' own damping ``kd`` settles the vibrations.

Direct pose transforms (no dynamics) are :func:`jaxmesh.geometry.transform_points` and
:func:`jaxmesh.transforms.transform_mesh` (:mod:`jaxmesh.geometry`, :mod:`jaxmesh.transforms`).

Coordinates are ``(row, col)`` pixels; angles are radians, positive
counterclockwise as displayed (from +col toward -row).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .forces import RotationForce, TranslationForce, center_of_mass
from .geometry import rotation_matrix
from .integrators import get_integrator
from .mesh import Mesh, is_concrete
from .simulate import RestRamp, simulate

__all__ = [
    "DeformationDrag",
    "RotationDrive",
    "TranslationPulse",
    "auto_duration",
    "lowest_mode",
    "pulse_amplitude",
    "rotate_by_forces",
    "transform_by_forces",
    "translate_by_forces",
]


# -----------------------------------------------------------------------------------------
# Pulsed force terms
# -----------------------------------------------------------------------------------------
def _profile(t, period, t_end):
    """One period of ``sin(2 pi t / T)`` on ``[0, t_end)``, zero after."""
    return jnp.where((t >= 0) & (t < t_end), jnp.sin(2.0 * jnp.pi * t / period), 0.0)


def _cross(a, b):
    """(row, col) cross product ``a_r b_c - a_c b_r`` of (2, ...) arrays: +sin for a counterclockwise turn."""
    return a[0] * b[1] - a[1] * b[0]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RotationDrive:
    """Rotation force (paper sec. 3.3, Fig. 10a) whose magnitude is steered to reach an angle.

    The force field is the paper's: on every node, normal to the line from the
    centre of mass c to the node, all in one sense, ``f_i = m_i alpha(t)
    |x_i - c| n_i`` (as :class:`jaxmesh.RotationForce`). Only the angular
    acceleration ``alpha(t)`` is chosen, to follow the reference rotation
    ``phi(t) = angle (u - sin(2 pi u) / (2 pi))``, ``u = t / period`` (held at
    ``angle`` for ``t >= period``), which starts and ends at rest::

        alpha = phi''(t) - gain^2 e - 2 gain (omega - phi'(t))

    where ``e`` is the angle from the reference pose (``ref`` rotated by
    ``phi(t)``) to the mesh's current pose (mass-weighted Procrustes angle
    about the centre of mass) and ``omega = sum m (r x v) / sum m |r|^2`` the
    mesh's angular velocity. The feed-forward term ``phi''`` alone would turn a
    rigid body by ``angle``; the feedback (a critically damped loop of rate
    ``gain``) corrects what an elastic mesh loses as it stretches under the
    centripetal load, so the angle reached is the one requested, in the
    requested sense, even past pi.

    Attributes
    ----------
    ref : (2, N) float
        Reference node offsets from the centre of mass at t = 0 (row, col pixels;
        structure-of-arrays layout).
    angle : float
        Requested rotation, radians, counterclockwise as displayed (either sign).
    period : float
        Duration of the reference turn.
    gain : float
        Feedback rate, 1 / time (``2 pi / period`` is a good default).
    """

    ref: Any
    angle: Any
    period: Any
    gain: Any

    def reference(self, t):
        """Reference angle and angular velocity at time t."""
        u = jnp.clip(t / self.period, 0.0, 1.0)
        two_pi = 2.0 * jnp.pi
        phi = self.angle * (u - jnp.sin(two_pi * u) / two_pi)
        dphi = jnp.where(t < self.period, self.angle / self.period * (1.0 - jnp.cos(two_pi * u)), 0.0)
        ddphi = jnp.where(t < self.period, self.angle * two_pi / self.period**2 * jnp.sin(two_pi * u), 0.0)
        return phi, dphi, ddphi

    def __call__(self, x, v, t, mesh):
        m = mesh.mass
        c = center_of_mass(x, m)
        r = x - c
        vc = v - jnp.sum(v * m[None, :], axis=1, keepdims=True) / jnp.sum(m)
        phi, dphi, ddphi = self.reference(t)
        target = rotation_matrix(phi).astype(x.dtype) @ self.ref
        err = jnp.arctan2(jnp.sum(m * _cross(target, r)), jnp.sum(m * jnp.sum(target * r, axis=0)))
        inertia = jnp.sum(m * jnp.sum(r * r, axis=0))
        omega = jnp.sum(m * _cross(r, vc)) / jnp.where(inertia > 0, inertia, 1.0)
        alpha = ddphi - self.gain**2 * err - 2.0 * self.gain * (omega - dphi)
        return RotationForce(alpha.astype(x.dtype))(x, v, t, mesh)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TranslationPulse:
    """Translation force (paper sec. 3.3, Fig. 10b) with a pulsed acceleration.

    ``f_i = m_i a(t)`` on every node with ``a(t) = a0 sin(2 pi t / period)``
    for ``0 <= t < t_end`` and 0 after.

    Attributes
    ----------
    accel0 : (2,) float
        Peak acceleration, (row, col) pixels per unit time squared.
    period : float
        Pulse duration T.
    t_end : float
        Time after which the force is off (``T - dt/2`` for a pulse of N steps of dt).
    """

    accel0: Any
    period: Any
    t_end: Any

    def __call__(self, x, v, t, mesh):
        g = _profile(t, self.period, self.t_end)
        return TranslationForce(self.accel0 * g)(x, v, t, mesh)


def pulse_amplitude(target, *, n_steps: int, dt: float, integrator="euler"):
    """Peak acceleration of a sine pulse of ``n_steps`` steps that moves a free body by ``target``.

    For paper eq. 4 (``integrator="euler"``) the discrete displacement is
    ``dt^2 sum_{k<N} (N - k) a(k dt)``, so the amplitude is calibrated on that
    sum (exact for a translation); for other integrators the continuous value
    ``2 pi target / T^2`` (T = N dt) is used.

    Parameters
    ----------
    target : float or (2,) float
        Requested angle (radians) or offset (pixels).
    n_steps : int
        Steps in the pulse (>= 2).
    dt : float
        Time step.

    Returns
    -------
    float or (2,) float, the peak acceleration.
    """
    n = int(n_steps)
    if n < 2:
        raise ValueError(f"pulse_amplitude: n_steps={n_steps!r} must be >= 2")
    dtf = float(dt)
    if get_integrator(integrator).name == "euler":
        k = np.arange(n)
        gain = dtf * dtf * float(np.sum((n - k) * np.sin(2.0 * np.pi * k / n)))
    else:
        gain = (n * dtf) ** 2 / (2.0 * np.pi)
    return jnp.asarray(target) / gain


# -----------------------------------------------------------------------------------------
# Transforms through forces
# -----------------------------------------------------------------------------------------
def _finite_float(value, name, op, *, positive=False):
    if not is_concrete(value):
        raise ValueError(f"{op}: {name} must be a concrete number (it sets the static step count); got a tracer")
    a = np.asarray(value, np.float64)
    if a.ndim != 0 or not math.isfinite(float(a)):
        raise ValueError(f"{op}: {name}={value!r} must be a finite scalar")
    if positive and float(a) <= 0:
        raise ValueError(f"{op}: {name}={float(a)!r} must be > 0")
    return float(a)


def lowest_mode(mesh: Mesh, *, dense_max: int = 1500) -> float:
    """Angular frequency of the mesh's slowest elastic mode, 1 / time (rigid motions excluded).

    The fourth-smallest eigenvalue w^2 of the mass-normalised stiffness
    ``M^-1/2 K M^-1/2`` with ``K = sum_s ks (u_s u_s^T)`` at the current
    geometry (the first three, the rigid motions of the plane, are zero).
    Numpy/scipy, outside jit: dense for up to ``dense_max`` degrees of
    freedom (2 per node), sparse shift-invert (``scipy.sparse.linalg.eigsh``) above.
    """
    x = np.asarray(mesh.x, np.float64)
    sp = np.asarray(mesh.springs)
    ks = np.asarray(mesh.ks, np.float64)
    n = x.shape[0]
    d = x[sp[:, 0]] - x[sp[:, 1]]
    length = np.linalg.norm(d, axis=1)
    u = np.where(length[:, None] > 0, d / np.where(length > 0, length, 1.0)[:, None], 0.0)
    blocks = ks[:, None, None] * u[:, :, None] * u[:, None, :]  # (S, 2, 2)
    rows, cols, vals = [], [], []
    for a, b, sign in ((0, 0, 1.0), (1, 1, 1.0), (0, 1, -1.0), (1, 0, -1.0)):
        for p in range(2):
            for q in range(2):
                rows.append(2 * sp[:, a] + p)
                cols.append(2 * sp[:, b] + q)
                vals.append(sign * blocks[:, p, q])
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    scale = np.repeat(1.0 / np.sqrt(np.asarray(mesh.mass, np.float64)), 2)
    vals = vals * scale[rows] * scale[cols]
    dof = 2 * n
    if dof <= 3:
        return 0.0
    if dof <= dense_max:
        mat = np.zeros((dof, dof))
        np.add.at(mat, (rows, cols), vals)
        ev = np.linalg.eigvalsh(mat)
    else:
        import scipy.sparse as sparse
        from scipy.sparse.linalg import eigsh

        mat = sparse.csc_matrix((vals, (rows, cols)), shape=(dof, dof))
        shift = 1e-6 * float(np.max(np.abs(mat.diagonal())))
        ev = np.sort(eigsh(mat, k=4, sigma=-shift, which="LM", return_eigenvectors=False))
    return float(np.sqrt(max(ev[3], 0.0)))


def auto_duration(mesh: Mesh, *, angle=np.pi, scale=1.0, strain=0.01, minimum=10.0) -> float:
    """A gentle duration for :func:`transform_by_forces`, from the mesh's slowest elastic mode.

    Spinning at angular velocity omega loads the mesh with the centrifugal
    acceleration ``omega^2 r``; its slowest mode (frequency w, :func:`lowest_mode`)
    yields by a relative amount of about ``(omega / w)^2``. The reference turn
    peaks at ``omega = 2 |angle| / T``, so ``T = 2 |angle| / (sqrt(strain) w)``
    keeps that below ``strain``; a scaling ``S`` counts like an angle of
    ``|S - 1|``; and the pulse lasts at least two periods of the slowest mode
    (``4 pi / w``) and ``minimum``.

    Parameters
    ----------
    mesh : Mesh
    angle : float
        Rotation (radians); a traced angle counts as pi.
    scale : float
        Scale factor; a traced one counts as 2.
    strain : float
        Tolerated relative deformation during the turn.
    minimum : float
        Shortest duration returned (time units).

    Returns
    -------
    float, time units.
    """
    w = lowest_mode(mesh)
    if not w > 0:
        return float(minimum)
    ang = abs(float(angle)) if is_concrete(angle) else np.pi
    s = abs(float(scale) - 1.0) if is_concrete(scale) else 1.0
    return float(max(minimum, 4.0 * np.pi / w, 2.0 * max(ang, s) / (np.sqrt(strain) * w)))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DeformationDrag:
    """Viscous drag on the non-rigid part of the motion only: ``f_i = -rate m_i (v_i - V - omega x r_i)``.

    ``V`` is the centre-of-mass velocity and ``omega = sum m (r x v) / sum m
    |r|^2`` the angular velocity about the centre of mass, so the term exerts
    no net force and no net torque: it damps vibrations (a rate of ``rate``
    per unit time) without resisting a translation or rotation. Not a term of
    the paper; :func:`transform_by_forces` uses it so the mesh settles promptly
    after a turn (its springs' own damping ``kd`` barely damps bending).

    Attributes
    ----------
    rate : float
        Damping rate, 1 / time (>= 0).
    """

    rate: Any

    def __call__(self, x, v, t, mesh):
        m = mesh.mass
        mt = jnp.sum(m)
        c = center_of_mass(x, m)
        r = x - c
        vc = jnp.sum(v * m[None, :], axis=1, keepdims=True) / mt
        rel = v - vc
        inertia = jnp.sum(m * jnp.sum(r * r, axis=0))
        omega = jnp.sum(m * _cross(r, rel)) / jnp.where(inertia > 0, inertia, 1.0)
        rigid = vc + omega * jnp.stack([-r[1], r[0]])
        return -self.rate * m[None, :] * (v - rigid)


def transform_by_forces(
    mesh: Mesh,
    *,
    angle=0.0,
    translation=(0.0, 0.0),
    scale=1.0,
    duration=None,
    settle=None,
    dt=0.05,
    damping=0.5,
    integrator="euler",
    record_every: int | None = None,
    return_info: bool = False,
    **simulate_kwargs,
):
    """Rotate, translate and scale a mesh through its dynamics (paper sec. 3.3, Fig. 11).

    Over ``[0, duration)`` the mesh is driven by rotation forces
    (:class:`RotationDrive`, normal to the lines to the moving centre of mass)
    that turn it by ``angle``, translation forces (:class:`TranslationPulse`)
    that move its centre of mass by ``translation``, and a rest-length ramp to
    ``scale * rest`` (spring actuation, :func:`jaxmesh.scale`); then it settles
    for ``settle`` time units, the rotation drive holding the angle. Vibrations
    are damped by the springs' ``kd`` and by :class:`DeformationDrag` (rate
    ``damping``), which exerts no net force or torque; plain viscous drag
    (``kv``) is refused, since it would resist the rigid motion. A motion that
    is not requested (angle 0, translation 0, scale 1) compiles no term.

    Accuracy. The translation of the centre of mass is exact (internal forces
    sum to zero). The rotation is held on the requested angle by the feedback
    of :class:`RotationDrive`, also while scaling (which changes the moment of
    inertia during the spin): on the templates the angle reached is within
    1e-3 rad of the request. Too short a ``duration`` (a fast spin) stretches
    the mesh under the centrifugal load; the default (:func:`auto_duration`)
    keeps that below about 1 %. ``fixed`` and ``actuation`` are refused too.

    Parameters
    ----------
    mesh : Mesh
    angle : float
        Rotation, radians, counterclockwise as displayed; either sign.
    translation : (2,) float
        Offset of the centre of mass, (row, col) pixels.
    scale : float
        S > 0: rest lengths go to ``S * rest`` over the pulse.
    duration : float or None
        Pulse length T (time units); longer is gentler. None: :func:`auto_duration`.
    settle : float or None
        Time to settle after the pulse; ``duration`` when None.
    dt : float
        Time step (``duration / dt`` steps in the pulse).
    damping : float
        Rate of the :class:`DeformationDrag` (1 / time); 0 leaves only the
        springs' own damping (the paper's physics, slow to settle).
    integrator : str
        As in :func:`jaxmesh.simulate`; the translation pulse is calibrated for ``"euler"``.
    record_every : int or None
        Record the trajectory (``info.trajectory``) every so many steps.
    return_info : bool
        Also return the :class:`jaxmesh.simulate.SimulationInfo`.
    **simulate_kwargs
        Passed to :func:`jaxmesh.simulate`.

    Returns
    -------
    Mesh, or (Mesh, SimulationInfo)
        The mesh at the end, with ``rest = scale * mesh.rest``.

    Examples
    --------
    >>> import numpy as np, jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=11, length=100.0, width=20.0)
    >>> turned = jm.pose.transform_by_forces(mesh, angle=np.pi / 4, scale=1.2)
    """
    op = "transform_by_forces"
    if not isinstance(mesh, Mesh):
        raise ValueError(f"{op} expects a jm.Mesh, got {type(mesh).__name__}")
    for key in ("kv", "actuation", "fixed"):
        if key in simulate_kwargs:
            raise ValueError(
                f"{op}: {key}= is not allowed (drag, fixed nodes or another actuation would resist or "
                "replace the transform); use jm.simulate for other scenes"
            )
    dtype = mesh.x.dtype
    dtv = _finite_float(dt, "dt", op, positive=True)
    if duration is None:
        duration = auto_duration(mesh, angle=angle, scale=scale)
    dur = _finite_float(duration, "duration", op, positive=True)
    settle_t = dur if settle is None else _finite_float(settle, "settle", op)
    if settle_t < 0:
        raise ValueError(f"{op}: settle={settle_t!r} must be >= 0")
    ang = jnp.asarray(angle, dtype)
    off = jnp.asarray(translation, dtype)
    s = jnp.asarray(scale, dtype)
    if ang.shape != ():
        raise ValueError(f"{op}: angle must be a scalar (radians), got shape {ang.shape}")
    if off.shape != (2,):
        raise ValueError(f"{op}: translation must be a (row, col) offset of shape (2,), got shape {off.shape}")
    if s.shape != ():
        raise ValueError(f"{op}: scale must be a scalar, got shape {s.shape}")
    # A requested motion that is concretely zero compiles no term; traced values always do.
    use_rot = use_off = use_scale = True
    if is_concrete(ang):
        _finite_float(float(ang), "angle", op)
        use_rot = float(ang) != 0.0
    if is_concrete(off):
        if not bool(np.all(np.isfinite(np.asarray(off)))):
            raise ValueError(f"{op}: translation={np.asarray(off).tolist()} must be finite (row, col) pixels")
        use_off = bool(np.any(np.asarray(off) != 0.0))
    if is_concrete(s):
        _finite_float(float(s), "scale", op, positive=True)
        use_scale = float(s) != 1.0
    n_pulse = int(round(dur / dtv))
    if n_pulse < 8:
        raise ValueError(f"{op}: duration={dur} is only {n_pulse} steps of dt={dtv}; use duration >= 8 dt")
    n_total = n_pulse + int(round(settle_t / dtv))
    period = jnp.asarray(n_pulse * dtv, dtype)
    t_end = jnp.asarray((n_pulse - 0.5) * dtv, dtype)
    forces = list(simulate_kwargs.pop("forces", ()))
    if use_rot:
        ref = mesh.x.T - center_of_mass(mesh.x.T, mesh.mass)
        forces.append(RotationDrive(ref, ang, period, jnp.asarray(2.0 * np.pi, dtype) / period))
    if use_off:
        a0 = pulse_amplitude(off, n_steps=n_pulse, dt=dtv, integrator=integrator)
        forces.append(TranslationPulse(jnp.asarray(a0, dtype), period, t_end))
    damp = _finite_float(damping, "damping", op)
    if damp < 0:
        raise ValueError(f"{op}: damping={damp!r} must be >= 0")
    if damp > 0:
        forces.append(DeformationDrag(jnp.asarray(damp, dtype)))
    actuation = None
    new_rest = mesh.rest
    if use_scale:
        new_rest = s * mesh.rest
        actuation = RestRamp(mesh.rest, new_rest, jnp.asarray(0.0, dtype), period)
    out, info = simulate(
        mesh,
        dt=dtv,
        steps=max(n_total, 1),
        integrator=integrator,
        forces=tuple(forces),
        actuation=actuation,
        record_every=record_every,
        return_info=True,
        **simulate_kwargs,
    )
    out = dataclasses.replace(out, rest=new_rest)
    return (out, info) if return_info else out


def rotate_by_forces(mesh: Mesh, angle, **kwargs):
    """Rotate a mesh about its centre of mass by ``angle`` with rotation forces (paper sec. 3.3, Fig. 10a).

    ``angle`` in radians, counterclockwise as displayed for ``angle > 0``,
    clockwise for ``angle < 0``. Keyword arguments as in
    :func:`transform_by_forces` (``duration``, ``settle``, ``dt``, ``scale``,
    ``record_every``, ``return_info``, ...).

    Examples
    --------
    >>> import numpy as np, jaxmesh as jm
    >>> turned = jm.pose.rotate_by_forces(jm.ribbon(n_medial=11, length=100.0, width=20.0), np.pi / 3)
    """
    return transform_by_forces(mesh, angle=angle, **kwargs)


def translate_by_forces(mesh: Mesh, offset, **kwargs):
    """Translate a mesh by ``offset`` (row, col) pixels with translation forces (paper sec. 3.3, Fig. 10b).

    The centre of mass moves by exactly ``offset`` (to rounding, for paper eq. 4).
    Keyword arguments as in :func:`transform_by_forces`.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> moved = jm.pose.translate_by_forces(jm.ribbon(n_medial=11), (20.0, -35.0))
    """
    return transform_by_forces(mesh, translation=offset, **kwargs)
