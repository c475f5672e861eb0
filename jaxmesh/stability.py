"""Numerical stability of the explicit dynamics: the stiffest mode, the time-step bound, run outcomes.

:func:`stiffness_mode` estimates the stiffest linear mode of a mesh by power iteration;
:func:`stability_bound` turns it into the largest stable dt of an integrator (from its
amplification matrix); :func:`terms_stiffness` adds what the force terms declare
(``max_stiffness``). :func:`max_stable_dt` is what :func:`jaxmesh.simulate` checks ``dt`` against.
After a run, :class:`Status` reports the outcome and :func:`scene_energy` is the energy that a
damped scene of conservative forces may not gain (``Status.ENERGY_GAIN``).
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
import numpy as np

from .cache import program
from .forces import Drag, kinetic_energy, spring_energy, spring_forces
from .geometry import safe_norm
from .integrators import get_integrator
from .mesh import Mesh

__all__ = ["DIVERGENCE_FACTOR", "ENERGY_GAIN_RTOL", "NonFiniteError", "Status", "dt_bound", "is_conservative",
           "max_stable_dt", "scene_energy", "stability_bound", "stiffness_mode", "terms_stiffness", "with_terms"]


class Status(enum.IntEnum):
    """Outcome of a simulation, as returned in :class:`SimulationInfo`."""

    OK = 0  #: all steps taken, state finite
    CONVERGED = 1  #: stopped early: the largest speed, max ``|v|``, fell below ``tol``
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


def with_terms(w2, k_terms, inv_mass):
    """Stiffest mode with the force terms' stiffness added: ``lambda_max(A + B) <= lambda_max(A) + ||B||``."""
    return w2 + k_terms * jnp.max(inv_mass, initial=0.0)


@program(static_argnums=(0,))
def dt_bound(integ, mesh, kv, inv_mass, terms=()):
    """(bound, w2, g, k_terms) in one compiled call (the guard runs on every concrete simulate call).

    ``w2`` includes the force terms' stiffness ``k_terms`` (see :func:`terms_stiffness`).
    """
    w2, g = stiffness_mode(mesh, kv=kv, inv_mass=inv_mass)
    k_terms = terms_stiffness(terms, mesh)
    w2 = with_terms(w2, k_terms, inv_mass)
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
    inv_mass = 1.0 / np.asarray(mesh.mass)
    if fixed is not None:
        idx = np.asarray(fixed, np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= inv_mass.shape[-1]):
            raise ValueError(f"fixed node indices must be in [0, {inv_mass.shape[-1] - 1}]; got {idx}")
        inv_mass[idx] = 0.0
    # numpy leaves: the compiled call transfers them in one batch
    inv_mass = inv_mass.astype(mesh.mass.dtype)
    kv_b = None if kv is None else np.asarray(kv, dtype)
    return float(dt_bound(integ, mesh, kv_b, inv_mass, tuple(forces))[0])


def is_conservative(terms) -> bool:
    """True when every term is drag or has an ``energy(x)`` (a potential, time-independent)."""
    return all(isinstance(t, Drag) or callable(getattr(t, "energy", None)) for t in terms)


def scene_energy(integ, mesh, terms, x, v, inv_mass, dt):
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

