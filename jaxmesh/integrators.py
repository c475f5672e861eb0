"""Time integrators of the mesh dynamics (paper eq. 4 and four others).

Integrators are small frozen dataclasses with ``init`` and ``step``; the physics
(an ``accel(x, v, t)`` function) is passed in, never closed over. ``"euler"`` is
paper eq. 4 exactly as written::

    a_i = f_i / m_i ;  v_i = v_i_old + a_i dt ;  x_i = x_i_old + v_i dt

with the NEW velocity in the position update. The paper calls it explicit
Euler; numerically it is semi-implicit (symplectic) Euler, and it is the
reference that every other path is checked against. The textbook forward Euler
(position from the OLD velocity) is the separate ``"forward_euler"``.

Each explicit integrator also gives the one-step amplification matrix of the damped linear
oscillator, from which :mod:`jaxmesh.stability` computes its time-step bound. To add an
integrator, subclass :class:`Integrator` (``step`` and ``amplification``) and pass an instance
as ``simulate(..., integrator=MyIntegrator())``, or register it in :data:`INTEGRATORS`.
Positions and velocities are ``(2, N)`` here.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["INTEGRATORS", "RK4", "Euler", "ForwardEuler", "ImplicitEuler", "Integrator", "State", "Verlet",
           "get_integrator"]


class State(NamedTuple):
    """Integrator state: positions and velocities ``(2, N)``, and ``a`` for integrators that carry it."""

    x: Any
    v: Any
    a: Any = None


Accel = Callable[[Any, Any, Any], Any]


# -----------------------------------------------------------------------------------------
# Integrators
# -----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Integrator(abc.ABC):
    """Abstract base class. Subclasses define ``step`` and the linear ``amplification`` matrix.

    The amplification matrix of the scalar damped oscillator
    ``x'' = -w2 x - g x'`` over one step gives each explicit integrator's
    stability bound (:func:`stability_bound`). A subclass that lacks either
    cannot be instantiated (``TypeError``).
    """

    name: ClassVar[str] = ""
    order: ClassVar[int] = 1
    explicit: ClassVar[bool] = True
    force_evals: ClassVar[int] = 1

    def init(self, accel: Accel, x, v, t) -> State:
        return State(x, v)

    @abc.abstractmethod
    def step(self, accel: Accel, state: State, t, dt) -> State:
        """One step from ``state`` at time ``t``; ``accel(x, v, t)`` gives f/m."""

    @abc.abstractmethod
    def amplification(self, w2, g, dt):
        """The 2x2 matrix mapping ``(x, v)`` over one step of ``x'' = -w2 x - g x'``."""

    def energy_offset(self, f, v, inv_mass, dt):
        """Correction that turns the energy into the quantity a stable step keeps.

        ``f`` (2, N) is the conservative force. The total energy plus this is conserved
        exactly on linear forces by the symplectic integrators (Euler, Verlet), so that an
        energy check is not fooled by their O(dt) oscillation of the plain energy. 0 for
        the others (on linear forces their energy does not grow when they are stable).
        """
        return jnp.zeros((), f.dtype)


@dataclasses.dataclass(frozen=True)
class Euler(Integrator):
    """Paper eq. 4, exactly as written (semi-implicit / symplectic Euler). The reference.

    ``a = f(x, v, t) / m ; v_new = v + a dt ; x_new = x + v_new dt``.
    First order; stable for ``dt < (sqrt(g^2 + 4 w^2) - g) / w^2`` (about ``2/w``
    with little damping), where ``w^2 = ks mu / m`` and ``g = (kd mu + kv) / m``.
    """

    name: ClassVar[str] = "euler"

    def step(self, accel, state, t, dt):
        a = accel(state.x, state.v, t)
        v = state.v + a * dt
        return State(state.x + v * dt, v)

    def amplification(self, w2, g, dt):
        return jnp.array([[1 - w2 * dt * dt, dt * (1 - g * dt)], [-w2 * dt, 1 - g * dt]])

    def energy_offset(self, f, v, inv_mass, dt):
        # eq. 4 keeps v^2 + w^2 x^2 - dt w^2 x v, i.e. E + (dt/2) f . v
        return 0.5 * dt * jnp.sum(f * v)


@dataclasses.dataclass(frozen=True)
class ForwardEuler(Integrator):
    """Textbook forward Euler: ``x_new = x + v dt ; v_new = v + a dt`` (old velocity).

    First order. Unstable without damping for every dt; with damping it needs
    ``dt < g / w^2 = kd/ks + kv/(ks mu)`` (underdamped modes).
    """

    name: ClassVar[str] = "forward_euler"

    def step(self, accel, state, t, dt):
        a = accel(state.x, state.v, t)
        return State(state.x + state.v * dt, state.v + a * dt)

    def amplification(self, w2, g, dt):
        return jnp.array([[1.0, dt], [-w2 * dt, 1 - g * dt]])


@dataclasses.dataclass(frozen=True)
class Verlet(Integrator):
    """Velocity Verlet, second order, one force evaluation per step.

    ``x_new = x + v dt + a dt^2/2``; the new acceleration is evaluated at
    ``(x_new, v + a dt)`` (a first-order velocity predictor, which keeps the
    scheme second order with velocity-dependent damping); ``v_new = v + (a +
    a_new) dt / 2``. ``a_new`` is carried to the next step. Its stability bound
    is close to eq. 4's (``2/w`` undamped).
    """

    name: ClassVar[str] = "verlet"
    order: ClassVar[int] = 2

    def init(self, accel, x, v, t):
        return State(x, v, accel(x, v, t))

    def step(self, accel, state, t, dt):
        x, v, a = state
        x1 = x + v * dt + (0.5 * dt * dt) * a
        a1 = accel(x1, v + a * dt, t + dt)
        return State(x1, v + (0.5 * dt) * (a + a1), a1)

    def energy_offset(self, f, v, inv_mass, dt):
        # velocity Verlet keeps v^2 + w^2 x^2 (1 - w^2 dt^2 / 4), i.e. E - (dt^2/8) sum |f|^2 / m
        return -0.125 * dt * dt * jnp.sum(f * f * inv_mass[None, :])

    def amplification(self, w2, g, dt):
        h = dt
        ax = [-w2, -w2 * h - g, -w2 * h * h / 2 - g * h]
        return jnp.array(
            [
                [1.0, h, h * h / 2],
                [h / 2 * ax[0], 1 + h / 2 * ax[1], h / 2 * (1 + ax[2])],
                ax,
            ]
        )


@dataclasses.dataclass(frozen=True)
class RK4(Integrator):
    """Classical fourth-order Runge-Kutta on ``(x, v)``; four force evaluations per step.

    Stable up to about ``2.8/w`` undamped.
    """

    name: ClassVar[str] = "rk4"
    order: ClassVar[int] = 4
    force_evals: ClassVar[int] = 4

    def step(self, accel, state, t, dt):
        x, v = state.x, state.v
        h = dt
        k1x, k1v = v, accel(x, v, t)
        k2x, k2v = v + 0.5 * h * k1v, accel(x + 0.5 * h * k1x, v + 0.5 * h * k1v, t + 0.5 * h)
        k3x, k3v = v + 0.5 * h * k2v, accel(x + 0.5 * h * k2x, v + 0.5 * h * k2v, t + 0.5 * h)
        k4x, k4v = v + h * k3v, accel(x + h * k3x, v + h * k3v, t + h)
        x1 = x + (h / 6) * (k1x + 2 * k2x + 2 * k3x + k4x)
        v1 = v + (h / 6) * (k1v + 2 * k2v + 2 * k3v + k4v)
        return State(x1, v1)

    def amplification(self, w2, g, dt):
        a = jnp.array([[0.0, 1.0], [-w2, -g]]) * dt
        a2 = a @ a
        a3 = a2 @ a
        return jnp.eye(2) + a + a2 / 2 + a3 / 6 + a3 @ a / 24


@dataclasses.dataclass(frozen=True)
class ImplicitEuler(Integrator):
    """Linearly implicit (backward) Euler: stable on stiff scenes at any dt.

    Solves ``dv = dt a(x + dt (v + dv), v + dv)`` by ``newton_iters`` Newton
    steps from ``dv = 0``. Each is the linear system
    ``(I - dt Jv - dt^2 Jx) dv = rhs`` with the force Jacobians applied
    matrix-free (``jax.linearize``) and solved by BiCGSTAB (``solver="cg"``;
    Krylov, matrix-free, no symmetry needed so rotation and user forces are
    fine), or densely (``solver="dense"``, small meshes only: O(N^3)).

    Cost: one linearisation plus ``maxiter`` Jacobian-vector products per step
    (about 2-3 force evaluations each), so 10-50x an eq. 4 step. Accuracy:
    first order, and numerically damped: it loses energy at large dt, so it is
    for reaching equilibria quickly, not for accurate transients. It has no
    time-step bound on linear forces, but one linearised step can overshoot a
    strongly nonlinear force (a steep image edge, a huge strain) and gain
    energy; :func:`simulate` checks the energy after the scan
    (``Status.ENERGY_GAIN``).
    """

    name: ClassVar[str] = "implicit_euler"
    explicit: ClassVar[bool] = False
    solver: str = "cg"
    maxiter: int = 40
    newton_iters: int = 1

    def __post_init__(self):
        if self.solver not in ("cg", "dense"):
            raise ValueError(f"ImplicitEuler solver={self.solver!r} is unknown; use 'cg' or 'dense'")
        if self.maxiter < 1 or self.newton_iters < 1:
            raise ValueError(
                f"ImplicitEuler maxiter={self.maxiter}, newton_iters={self.newton_iters} must be >= 1"
            )

    def step(self, accel, state, t, dt):
        x, v = state.x, state.v
        dv = jnp.zeros_like(v)
        for _ in range(self.newton_iters):

            def resid_acc(u):
                return accel(x + dt * (v + u), v + u, t + dt)

            a0, jvp = jax.linearize(resid_acc, dv)
            rhs = dt * a0 - dv

            def op(u):
                return u - dt * jvp(u)

            if self.solver == "dense":
                flat = jax.jacfwd(lambda u: op(u.reshape(rhs.shape)).reshape(-1))(jnp.zeros(rhs.size, rhs.dtype))
                sol = jnp.linalg.solve(flat, rhs.reshape(-1)).reshape(rhs.shape)
            else:
                sol, _ = jax.scipy.sparse.linalg.bicgstab(op, rhs, maxiter=self.maxiter, tol=1e-7)
            dv = dv + sol
        v1 = v + dv
        return State(x + dt * v1, v1)

    def amplification(self, w2, g, dt):
        return None


INTEGRATORS: dict[str, type[Integrator]] = {
    cls.name: cls for cls in (Euler, ForwardEuler, Verlet, RK4, ImplicitEuler)
}


def get_integrator(integrator) -> Integrator:
    """Resolve a name (``"euler"``, ``"forward_euler"``, ``"verlet"``, ``"rk4"``,
    ``"implicit_euler"``) or an :class:`Integrator` instance."""
    if isinstance(integrator, Integrator):
        return integrator
    if isinstance(integrator, str) and integrator in INTEGRATORS:
        return INTEGRATORS[integrator]()
    raise ValueError(f"integrator={integrator!r} is unknown; choose one of {sorted(INTEGRATORS)}")

