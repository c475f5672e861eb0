"""Static equilibrium of the internal springs, and its implicit gradient.

The shape a set of rest lengths produces is the equilibrium of the spring
forces (paper eq. 2). That equilibrium is only defined up to the three
rigid-body motions, and up to the mechanisms of loose structures (the
thickness-only structure of Fig. 1 can fold freely). Both are regularised by a
weak tether to an anchor configuration ``a`` (for fitting: the posed starting
shape)::

    x*(r, a) = argmin_x  U(x; r) + eps/2 |x - a|^2,
    U(x; r) = sum_s ks_s/2 (|x_i - x_j| - r_s)^2        (the potential of eq. 2's Hooke term)

Two paths reach ``x*``:

* :func:`equilibrium` with ``method="dynamics"``: the reference. Paper eq. 4
  (``integrator="euler"``) on springs + the tether force (:class:`TetherForce`)
  + drag, to convergence; gradients by backpropagation through the
  ``lax.scan`` (optionally checkpointed).
* ``method="newton"``: Newton's method on ``grad U + eps (x - a) = 0`` with the
  analytic spring Hessian (its geometric part clamped at zero where the full
  Hessian is not positive definite, so every step solves a positive definite
  system by Cholesky), until the force residual (:func:`force_residual`) is
  below a tolerance or an iteration cap is reached, and an
  implicit-function-theorem gradient (``jax.custom_vjp``): the backward pass
  solves one linear system with the same regularised Hessian, ``(K + eps I)
  lam = dL/dx*``, then ``dL/d(r, a) = -lam^T d(grad)/d(r, a)``. Dense, so for
  meshes up to a few hundred nodes (the CC mesh has 90).

The equilibrium includes only the internal springs and the tether, not the
image forces: a fit's parameters determine the shape, and the image enters
only through the boundary energy evaluated on it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .geometry import safe_norm
from .mesh import Mesh
from .simulate import simulate

__all__ = ["TetherForce", "equilibrium", "force_residual", "spring_hessian", "tethered_energy"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TetherForce:
    """Weak spring of every node to its anchor: ``f_i = -eps (x_i - a_i)``.

    The dynamic counterpart of the tether in :func:`tethered_energy`; ``anchor`` is (N, 2).
    """

    anchor: Any
    eps: Any

    def __call__(self, x, v, t, mesh):
        return -self.eps * (x - self.anchor.T)


def tethered_energy(x, rest, mesh: Mesh, anchor, eps):
    """``U(x; r) + eps/2 |x - a|^2`` for (N, 2) positions ``x`` and anchors ``a``."""
    d = x[mesh.springs[:, 0]] - x[mesh.springs[:, 1]]
    length = safe_norm(d, axis=-1)
    return 0.5 * jnp.sum(mesh.ks * (length - rest) ** 2) + 0.5 * eps * jnp.sum((x - anchor) ** 2)


def _gradient(x, rest, mesh, anchor, eps):
    return jax.grad(tethered_energy)(x, rest, mesh, anchor, eps)


def spring_hessian(x, rest, mesh: Mesh, *, clamp: bool = False):
    """Dense Hessian of ``U`` (2N, 2N), from the analytic 2x2 spring blocks.

    Block of spring s: ``ks [u u^T + (1 - r/L)(I - u u^T)]`` (material plus
    geometric stiffness). With ``clamp`` the geometric factor is clamped at 0,
    which makes every block positive semidefinite.
    """
    n = x.shape[0]
    i, j = mesh.springs[:, 0], mesh.springs[:, 1]
    d = x[i] - x[j]
    length = safe_norm(d, axis=-1)
    ok = length > 0
    inv = jnp.where(ok, 1.0 / jnp.where(ok, length, 1.0), 0.0)
    u = d * inv[:, None]
    uu = u[:, :, None] * u[:, None, :]
    geo = 1.0 - rest * inv
    geo = jnp.where(ok, geo, 0.0)
    if clamp:
        geo = jnp.maximum(geo, 0.0)
    eye = jnp.eye(2, dtype=x.dtype)
    blk = mesh.ks[:, None, None] * (uu + geo[:, None, None] * (eye[None] - uu))
    h = jnp.zeros((n, n, 2, 2), x.dtype)
    h = h.at[i, i].add(blk).at[j, j].add(blk).at[i, j].add(-blk).at[j, i].add(-blk)
    return h.transpose(0, 2, 1, 3).reshape(2 * n, 2 * n)


def _max_abs(g):
    return jnp.max(jnp.abs(g))


def _one_at_a_time(solve):
    """``solve(h, g)`` whose ``vmap`` runs the unbatched solve once per example (``lax.map``).

    XLA's CPU runtime runs independent LAPACK calls at once, and a batched (vmapped) LAPACK call
    splits its batch over the intra-op thread pool and blocks until the chunks are done. Two such
    calls at once can leave every thread of a small pool (2 on a 2-core machine) waiting for work
    that no thread is left to run: a vmapped fit hung, all threads idle, inside two concurrent
    batched ``strsm`` calls. Unbatched calls run inline, so the batched rule keeps them unbatched.
    """
    fn = jax.custom_batching.custom_vmap(solve)

    @fn.def_vmap
    def _rule(axis_size, in_batched, h, g):
        h, g = (a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip((h, g), in_batched))
        return jax.lax.map(lambda hg: fn(*hg), (h, g)), True

    return fn


@_one_at_a_time
def _cholesky_solve(h, g):
    """``h^-1 g`` by Cholesky for a symmetric positive definite ``h`` (NaN where ``h`` is not)."""
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(h), g)


@_one_at_a_time
def _lu_solve(h, g):
    """``h^-1 g`` by LU with partial pivoting."""
    return jnp.linalg.solve(h, g)


def _newton_solve(x0, rest, mesh, anchor, eps, iters, tol):
    """Newton iterations from ``x0`` until ``max |grad| <= tol`` or ``iters`` iterations (a while loop)."""
    n2 = 2 * x0.shape[0]
    eye = jnp.eye(n2, dtype=x0.dtype)

    def solve(h, g):
        return _cholesky_solve(h + eps * eye, g)

    def body(carry):
        x, g, k = carry
        gv = g.reshape(-1)
        # full Newton where its Hessian is positive definite (Cholesky succeeds), else the
        # clamped (always positive definite) one: fast near the solution, safe far from it
        full = solve(spring_hessian(x, rest, mesh), gv)
        step = jax.lax.cond(jnp.all(jnp.isfinite(full)), lambda: full,
                            lambda: solve(spring_hessian(x, rest, mesh, clamp=True), gv))
        x = x - step.reshape(x.shape)
        return x, _gradient(x, rest, mesh, anchor, eps), k + 1

    def cond(carry):
        _, g, k = carry
        return (k < iters) & ~(_max_abs(g) <= tol)

    x, _, _ = jax.lax.while_loop(cond, body, (x0, _gradient(x0, rest, mesh, anchor, eps), jnp.zeros((), jnp.int32)))
    return x


@jax.custom_vjp
def _newton_equilibrium(x0, rest, mesh, anchor, eps, iters, tol):
    return _newton_solve(x0, rest, mesh, anchor, eps, iters, tol)


def _newton_fwd(x0, rest, mesh, anchor, eps, iters, tol):
    x = _newton_solve(x0, rest, mesh, anchor, eps, iters, tol)
    return x, (x, rest, mesh, anchor, eps, x0, iters, tol)


def _newton_bwd(res, xbar):
    x, rest, mesh, anchor, eps, x0, iters, tol = res
    n2 = x.size
    h = spring_hessian(x, rest, mesh) + eps * jnp.eye(n2, dtype=x.dtype)
    lam = _lu_solve(h, xbar.reshape(-1)).reshape(x.shape)
    # g(x, r, mesh, a, eps) = 0 at x*: dL/dtheta = -lam^T dg/dtheta
    _, vjp = jax.vjp(lambda r, m, a, e: _gradient(x, r, m, a, e), rest, mesh, anchor, eps)
    g_rest, g_mesh, g_anchor, g_eps = vjp(-lam)
    return (jnp.zeros_like(x0), g_rest, g_mesh, g_anchor, g_eps, np.zeros(np.shape(iters), jax.dtypes.float0),
            jnp.zeros_like(tol))


_newton_equilibrium.defvjp(_newton_fwd, _newton_bwd)


def force_residual(x, mesh: Mesh, *, rest=None, anchor=None, eps=0.05):
    """The equilibrium's residual: ``max_i |grad U(x) + eps (x - a)|_inf``, the largest net force on a node.

    Zero at the exact equilibrium ``x*``; the implicit gradient of :func:`equilibrium` is exact
    only there (its error is of the order of the residual over the smallest stiffness).

    Parameters
    ----------
    x : (N, 2) float, (row, col) px
    mesh : Mesh
    rest, anchor, eps
        As :func:`equilibrium` (``mesh.rest``, ``mesh.x`` by default).

    Returns
    -------
    float scalar array
        Force units (ks x px).
    """
    rest = mesh.rest if rest is None else rest
    anchor = mesh.x if anchor is None else anchor
    return _max_abs(_gradient(x, rest, mesh, anchor, jnp.asarray(eps, x.dtype)))


def equilibrium(mesh: Mesh, *, rest=None, anchor=None, eps=0.05, method="newton", x0=None, iters=8, tol=None,
                dt=0.05, steps=2000, kv=0.5, checkpoint=False):
    """Static equilibrium ``x*`` of the mesh's springs, tethered to ``anchor`` (see the module docstring).

    Parameters
    ----------
    mesh : Mesh
        Topology, ks (and kd, mass for the dynamics path).
    rest : (S,) float or None
        Rest lengths (``mesh.rest`` by default).
    anchor : (N, 2) float or None
        Tether anchors, (row, col) px (``mesh.x`` by default).
    eps : float
        Tether stiffness; removes the rigid-body zero modes and mechanisms.
        The equilibrium is biased toward the anchor by O(eps / ks).
    method : str
        ``"newton"`` (implicit gradient) or ``"dynamics"`` (paper eq. 4, the
        reference; backpropagation through the scan).
    x0 : (N, 2) float or None
        Starting guess (the anchor by default).
    iters : int
        Newton iterations: exactly this many with ``tol=None``, at most this many otherwise.
    tol : float or None
        Newton stops once the force residual (:func:`force_residual`) is at most ``tol``
        (force units); the dynamics path stops once the largest node speed is at most ``tol``.
        None: run ``iters`` iterations (``steps`` steps).
    dt, steps, kv, checkpoint
        The dynamics path's time step, steps, drag and checkpointing.

    Returns
    -------
    (N, 2) float
        Equilibrium positions, (row, col) px.
    """
    rest = mesh.rest if rest is None else rest
    anchor = mesh.x if anchor is None else anchor
    x0 = anchor if x0 is None else x0
    eps = jnp.asarray(eps, mesh.x.dtype)
    if method == "newton":
        t = jnp.asarray(-1.0 if tol is None else tol, mesh.x.dtype)
        return _newton_equilibrium(x0, rest, mesh, anchor, eps, np.int32(int(iters)), t)
    if method == "dynamics":
        m = dataclasses.replace(mesh, x=x0, v=jnp.zeros_like(x0), rest=rest)
        out = simulate(m, dt=dt, steps=int(steps), kv=kv, forces=(TetherForce(anchor, eps),),
                       checkpoint=checkpoint, tol=tol)
        return out.x
    raise ValueError(f"method={method!r} is unknown; use 'newton' or 'dynamics'")
