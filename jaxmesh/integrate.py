"""Time integration of the mesh dynamics (paper eq. 1 and eq. 4) and :func:`simulate`.

Integrators are small frozen dataclasses with ``init`` and ``step``; the physics
(an ``accel(x, v, t)`` function) is passed in, never closed over. ``"euler"`` is
paper eq. 4 exactly as written::

    a_i = f_i / m_i ;  v_i = v_i_old + a_i dt ;  x_i = x_i_old + v_i dt

with the NEW velocity in the position update. The paper calls it explicit
Euler; numerically it is semi-implicit (symplectic) Euler, and it is the
reference that every other path is checked against. The textbook forward Euler
(position from the OLD velocity) is the separate ``"forward_euler"``.

:func:`simulate` is one ``jax.jit`` around one ``lax.scan`` (two nested scans
when recording a trajectory or checkpointing). Inside it positions are ``(2, N)``.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import functools
import math
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .forces import Drag, kinetic_energy, safe_norm, spring_energy, spring_forces, spring_pair_force
from .mesh import Ladder, Mesh, is_concrete, ladder_groups

__all__ = [
    "DIVERGENCE_FACTOR",
    "ENERGY_GAIN_RTOL",
    "Euler",
    "ForwardEuler",
    "INTEGRATORS",
    "ImplicitEuler",
    "Integrator",
    "NonFiniteError",
    "RK4",
    "RestRamp",
    "SimulationInfo",
    "State",
    "Status",
    "Verlet",
    "get_integrator",
    "internal_forces",
    "max_stable_dt",
    "simulate",
    "stability_bound",
    "stiffness_mode",
    "terms_stiffness",
]


class Status(enum.IntEnum):
    """Outcome of a simulation, as returned in :class:`SimulationInfo`."""

    OK = 0  #: all steps taken, state finite
    CONVERGED = 1  #: stopped early: max |v| fell below ``tol``
    NONFINITE = 2  #: the state became NaN or inf (see ``first_nonfinite_step``)
    UNSTABLE_DT = 3  #: dt exceeds the stability bound (in-graph check under a transformation)
    DIVERGED = 4  #: finite, but a spring ended stretched past ``DIVERGENCE_FACTOR`` x the mesh's size
    ENERGY_GAIN = 5  #: finite, but the total energy grew in a scene of conservative and damping forces only


class NonFiniteError(FloatingPointError):
    """The simulated state became NaN or inf, or diverged (see :class:`Status`)."""


#: A run of a scene whose forces are all conservative (springs and terms with an ``energy``)
#: or damping reports ``Status.ENERGY_GAIN`` when its total energy (springs + kinetic +
#: potentials, plus the integrator's :meth:`Integrator.energy_offset`) ends higher than it
#: started by more than this fraction of the starting energies (``|spring| + |external| +
#: kinetic``). Such a scene cannot gain energy; a step past a stiffness the stability bound
#: does not see (the turning normals of an edge term, a huge strain), or a linearly implicit
#: step that overshoots a strongly nonlinear force, can. Explicit integrators are checked
#: when the scene is damped (some kd > 0 or kv > 0); implicit ones always. A floor of 1000x
#: the energies' rounding noise (``sum ks (eps |x|)^2``) keeps a mesh at rest from tripping it.
ENERGY_GAIN_RTOL = 1e-3

#: A final state with some ``| |x_i - x_j| - r_ij |`` above this factor times the mesh's
#: size, ``max(longest rest length, longest starting length, 1 px)``, counts as diverged:
#: far beyond any deformation a mesh survives, so normal scenes never trip it, while an
#: explosion that stays finite (image forces are bounded, so nodes can be flung off the
#: image) does.
DIVERGENCE_FACTOR = 10.0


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
# Stability bound
# -----------------------------------------------------------------------------------------
def stiffness_mode(mesh: Mesh, *, kv=None, inv_mass=None, iters: int = 64):
    """Stiffest linear mode of the mesh: ``(w2, g)``.

    ``w2`` is the largest eigenvalue of the mass-weighted spring-direction
    stiffness matrix ``M^-1/2 K M^-1/2`` with ``K = sum_s ks_s (u_s u_s^T)``
    (``u_s`` the spring's unit direction), so ``w2 = ks mu / m`` for uniform
    ks and m. ``g`` is that mode's damping rate ``(kd mu + kv) / m`` (the
    Rayleigh quotient of the damping matrix). O(S) per iteration: power
    iteration, never a dense eigensolve; zero-length springs contribute nothing,
    so the estimate stays finite when nodes coincide.
    """
    dtype = mesh.x.dtype
    x = mesh.x.T
    i, j = mesh.springs[:, 0], mesh.springs[:, 1]
    d = x[:, i] - x[:, j]
    length = safe_norm(d, axis=0)
    u = jnp.where(length > 0, d / jnp.where(length > 0, length, 1.0)[None, :], 0.0)
    inv_m = 1.0 / mesh.mass if inv_mass is None else inv_mass
    s = jnp.sqrt(inv_m)

    def apply(y, k):
        z = y * s[None, :]
        c = (k * jnp.sum((z[:, i] - z[:, j]) * u, axis=0))[None, :]
        g = jnp.zeros_like(y).at[:, i].add(c * u).at[:, j].add(-c * u)
        return g * s[None, :]

    y0 = jax.random.normal(jax.random.PRNGKey(0), x.shape, dtype)

    def body(_, y):
        y = apply(y, mesh.ks)
        return y / jnp.maximum(jnp.sqrt(jnp.sum(y * y)), jnp.finfo(dtype).tiny)

    y = jax.lax.fori_loop(0, iters, body, y0 / jnp.sqrt(jnp.sum(y0 * y0)))
    w2 = jnp.sum(y * apply(y, mesh.ks))
    g = jnp.sum(y * apply(y, mesh.kd))
    if kv is not None:
        g = g + kv * jnp.sum(y * y * inv_m[None, :])
    return w2, g


def _spectral_radius(mat):
    return jnp.max(jnp.abs(jnp.linalg.eigvals(mat)))


def stability_bound(integrator, w2, g):
    """Largest stable dt of ``integrator`` on the damped linear mode ``(w2, g)``.

    Found by bisection on the spectral radius of the integrator's one-step
    amplification matrix (exact for the linear mode). For eq. 4 it equals
    ``(sqrt(g^2 + 4 w2) - g) / w2``. Returns ``inf`` for implicit integrators
    and for a mesh with no stiffness.
    """
    integ = get_integrator(integrator)
    w2 = jnp.asarray(w2)
    dtype = w2.dtype
    if not integ.explicit:
        return jnp.asarray(jnp.inf, dtype)
    g = jnp.asarray(g, dtype)
    w = jnp.sqrt(jnp.maximum(w2, 0.0))
    hi0 = 4.0 / jnp.where(w > 0, w, 1.0)
    tol = 1 + 64 * jnp.finfo(dtype).eps

    def stable(dt):
        return _spectral_radius(integ.amplification(w2, g, dt).astype(dtype)) <= tol

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        ok = stable(mid)
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = jax.lax.fori_loop(0, 60, body, (jnp.zeros((), dtype), hi0.astype(dtype)))
    return jnp.where(w > 0, lo, jnp.inf)


def terms_stiffness(terms, mesh):
    """Summed stiffness bound of the force terms, force per px (0 when none declares one).

    A term declares how stiff it is with a method ``max_stiffness(mesh)``: an
    upper bound of the norm of its Jacobian ``df/dx`` (image forces: ``k_ext``
    times the largest curvature of the field; a user force: its spring
    constant). A term holding other terms in a ``terms`` tuple (a sum of terms)
    contributes theirs. Terms without it (translation, rotation, drag) add 0.
    """
    total = jnp.zeros((), mesh.x.dtype)
    for term in terms:
        fn = getattr(term, "max_stiffness", None)
        if callable(fn):
            total = total + jnp.asarray(fn(mesh), mesh.x.dtype)
        elif isinstance(getattr(term, "terms", None), (tuple, list)):
            total = total + terms_stiffness(term.terms, mesh)
    return total


def _with_terms(w2, k_terms, inv_mass):
    """Stiffest mode with the force terms' stiffness added: ``lambda_max(A + B) <= lambda_max(A) + ||B||``."""
    return w2 + k_terms * jnp.max(inv_mass, initial=0.0)


@functools.partial(jax.jit, static_argnums=0)
def _dt_bound(integ, mesh, kv, inv_mass, terms=()):
    """(bound, w2, g, k_terms) in one compiled call (the guard runs on every concrete simulate call).

    ``w2`` includes the force terms' stiffness ``k_terms`` (see :func:`terms_stiffness`).
    """
    w2, g = stiffness_mode(mesh, kv=kv, inv_mass=inv_mass)
    k_terms = terms_stiffness(terms, mesh)
    w2 = _with_terms(w2, k_terms, inv_mass)
    return stability_bound(integ, w2, g), w2, g, k_terms


def max_stable_dt(mesh: Mesh, *, integrator="euler", kv=None, forces=(), fixed=None) -> float:
    """The explicit integrator's stability bound for this scene (what :func:`simulate` checks dt against).

    The stiffest spring mode (:func:`stiffness_mode`) plus the force terms'
    stiffness (:func:`terms_stiffness`); ``inf`` for implicit integrators.
    Concrete inputs only (it returns a Python float).
    """
    integ = get_integrator(integrator)
    if not integ.explicit:
        return float("inf")
    dtype = mesh.x.dtype
    inv_mass = 1.0 / mesh.mass
    if fixed is not None:
        inv_mass = inv_mass.at[jnp.asarray(fixed, jnp.int32).reshape(-1)].set(0.0)
    kv_b = None if kv is None else jnp.asarray(kv, dtype)
    return float(_dt_bound(integ, mesh, kv_b, inv_mass, tuple(forces))[0])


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


@functools.partial(
    jax.jit,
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
        w2 = _with_terms(w2, terms_stiffness(frozen[3], frozen[0]), frozen[2])
        bound = jax.lax.stop_gradient(stability_bound(integ, w2, g))
    else:
        bound = jnp.asarray(jnp.nan, dtype)
    gained = jnp.zeros((), bool)
    energy = None
    if check_energy:
        frozen = jax.lax.stop_gradient((mesh, terms, x0, v0, state.x, state.v, inv_mass, dt))
        m0, tt, xa, va, xb, vb, im, h = frozen
        (e0, scale), (e1, _) = (_scene_energy(integ, m0, tt, x_, v_, im, h) for x_, v_ in ((xa, va), (xb, vb)))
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


def _conservative(terms) -> bool:
    """True when every term is drag or has an ``energy(x)`` (a potential, time-independent)."""
    return all(isinstance(t, Drag) or callable(getattr(t, "energy", None)) for t in terms)


def _scene_energy(integ, mesh, terms, x, v, inv_mass, dt):
    """(energy, scale) of (2, N) positions/velocities: springs + kinetic + the terms' potentials,
    plus the integrator's :meth:`Integrator.energy_offset`.

    ``scale`` is ``|spring| + |external| + kinetic``, the size the energy check is relative to.
    """
    m = dataclasses.replace(mesh, x=x.T, v=v.T)
    us, ke = spring_energy(m), kinetic_energy(m)
    potentials = [t for t in terms if not isinstance(t, Drag)]
    ue = sum((t.energy(x) for t in potentials), jnp.zeros((), x.dtype))
    zero = jnp.zeros_like(v)
    f = spring_forces(x, zero, mesh.springs, mesh.rest, mesh.ks, jnp.zeros_like(mesh.kd))
    for t in potentials:
        f = f + t(x, zero, jnp.zeros((), x.dtype), mesh)
    offset = integ.energy_offset(f, v, inv_mass, dt)
    return us + ke + ue + offset, jnp.abs(us) + jnp.abs(ue) + ke + jnp.finfo(x.dtype).tiny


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
        raise ValueError(f"actuation={actuation!r} must have a rest(t) method, e.g. jm.RestRamp(start, end, t0, t1)")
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

    inv_mass = 1.0 / mesh.mass
    if fixed is not None:
        idx = jnp.asarray(fixed, jnp.int32).reshape(-1)
        if concrete and idx.size and (int(idx.min()) < 0 or int(idx.max()) >= mesh.n_nodes):
            raise ValueError(f"fixed node indices must be in [0, {mesh.n_nodes - 1}]; got {np.asarray(idx)}")
        inv_mass = inv_mass.at[idx].set(0.0)
        mesh = dataclasses.replace(mesh, v=mesh.v.at[idx].set(0.0))
    terms = tuple(forces)
    if kv is not None:
        terms = (Drag(jnp.asarray(kv, dtype)),) + terms
    kv_b = None if kv is None else jnp.asarray(kv, dtype)

    bound = None
    if check_stability and concrete and integ.explicit:
        bound, w2, g, k_terms = _dt_bound(integ, mesh, kv_b, inv_mass, terms)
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
        None if tol is None else jnp.asarray(tol, dtype),
        kv_b,
        actuation,
        integ=integ,
        steps=steps,
        record_every=record_every,
        checkpoint=bool(checkpoint),
        use_tol=tol is not None,
        want_bound=want_bound,
        structured=structured,
        check_energy=bool(actuation is None and _conservative(terms)),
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
