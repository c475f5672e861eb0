"""The gradient fit's energy: the parameters ``theta`` -> rest lengths -> equilibrium ``x*`` -> boundary energy.

``theta = {pose: (t_row, t_col, angle, log S), modes: z, ops: log K}``. The posed starting shape
(the model's mean placed on the init, or the init's own mesh) is the anchor; its rest lengths come
from the model (statistical actuation, paper eq. 15: ``r = S (r_mean + M w)``, :class:`ModelShape`)
or the init (``r = S r_init``), then the operators (paper eq. 5-10, :class:`OperatorSpec`) act on
them; :func:`solve_shape` finds the equilibrium of the springs tethered to the anchor (Newton and
the implicit gradient, or paper eq. 4 and backpropagation), with its force residual; the image
enters only through the boundary energy of ``x*`` (:func:`make_energy`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from .. import operators as ops_
from ..equilibrium import equilibrium, force_residual
from ..geometry import pose_transform
from ..mesh import Mesh
from ..shape import rest_lengths, turn_signs

__all__ = ["DEFAULT_OPERATORS", "ModelShape", "OperatorSpec", "Problem", "apply_operators", "make_energy",
           "place_model", "posed_shape", "solve_shape"]


@dataclasses.dataclass(frozen=True)
class OperatorSpec:
    """A named operator with a fitted amplitude: ``kind`` at ``fraction`` of the medial axis.

    ``kind`` is ``"local_scale"``, ``"bulge"``, ``"stretch"`` (direction: the
    local medial tangent), ``"bend"`` or ``"taper"``; the region radius is
    ``radius`` times the medial length. The fitted parameter is ``log K``
    (0 = no change).
    """

    kind: str
    fraction: float
    radius: float = 0.2

    def __post_init__(self):
        if self.kind not in ("local_scale", "bulge", "stretch", "bend", "taper"):
            raise ValueError(f"OperatorSpec kind={self.kind!r} is unknown; use local_scale, bulge, stretch, bend "
                             "or taper")
        if not 0.0 <= self.fraction <= 1.0 or not self.radius > 0:
            raise ValueError(f"OperatorSpec fraction={self.fraction!r} must be in [0, 1] and radius > 0")


DEFAULT_OPERATORS = (
    OperatorSpec("local_scale", 0.12), OperatorSpec("local_scale", 0.5), OperatorSpec("local_scale", 0.88),
    OperatorSpec("bend", 0.5, 0.3),
)



# ------------------------------------------------------------------------------------------
# parametrisation
# ------------------------------------------------------------------------------------------
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModelShape:
    """A shape model's active modes as the fit's rest-length map (statistical actuation, eq. 15).

    ``rest(w, scale) = rest_lengths(basis, w, log_scale + log(scale), turn_sign)``
    (:func:`jaxmesh.shape.rest_lengths`): the modelled springs from
    ``r_bar + M w``, boundary and shear springs from the geometry they imply.
    """

    basis: Any
    log_scale: Any
    turn_sign: Any

    @property
    def n_modes(self) -> int:
        return int(self.basis.lam.shape[-1])

    @property
    def eigenvalues(self):
        return self.basis.lam

    def rest(self, w, scale):
        return rest_lengths(self.basis, w, self.log_scale + jnp.log(scale), turn_sign=self.turn_sign)


def place_model(model, target, *, levels=(0,), modes="kept", dtype=None):
    """Place ``model`` on an init mask or mesh and build its :class:`ModelShape` (the active levels' models)."""
    placed = model.place(target, dtype=dtype)
    base = placed.mesh
    keys = [k for lv in levels for k in model.keys(level=int(lv))]
    basis = model.basis(keys, modes=modes, dtype=base.x.dtype)
    shape = ModelShape(basis=basis, log_scale=jnp.asarray(placed.log_scale, base.x.dtype),
                       turn_sign=turn_signs(base.x, model.n_medial).astype(base.x.dtype))
    rest = shape.rest(jnp.zeros((shape.n_modes,), base.x.dtype), jnp.asarray(1.0, base.x.dtype))
    return dataclasses.replace(base, rest=rest), shape


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything the energy needs, as a pytree (one per image; vmappable)."""

    base: Mesh  # the starting shape (positions and rest lengths), at rest
    c0: Any  # (2,) pose centre
    term: Any  # image term with an ``energy((2, N) x)``
    shape: Any  # ModelShape or None
    sqrt_lam: Any  # (n_modes,) or (0,)


def apply_operators(mesh, ops_logk, specs):
    """The rest lengths of ``mesh`` changed by each operator of ``specs`` at amplitude ``exp(ops_logk)``."""
    med = mesh.x[mesh.medial]
    seg = jnp.sqrt(jnp.sum((med[1:] - med[:-1]) ** 2, axis=-1))
    length = jnp.sum(seg)
    for k, spec in enumerate(specs):
        c = ops_.medial_point(mesh, spec.fraction)
        amp = jnp.exp(ops_logk[k])
        r = spec.radius * length
        if spec.kind == "stretch":
            i = jnp.clip(jnp.round(spec.fraction * (med.shape[0] - 1)).astype(jnp.int32), 0, med.shape[0] - 2)
            mesh = ops_.stretch(mesh, center=c, radius=r, amplitude=amp, direction=med[i + 1] - med[i])
        else:
            mesh = getattr(ops_, spec.kind)(mesh, center=c, radius=r, amplitude=amp)
    return mesh


def posed_shape(theta, prob: Problem, specs):
    """The posed anchor mesh with the rest lengths ``theta`` implies."""
    pose = theta["pose"]
    anchor = pose_transform(prob.base.x, prob.c0, pose)
    scale = jnp.exp(pose[3])
    if prob.shape is not None and theta["modes"].shape[0]:
        rest = prob.shape.rest(theta["modes"] * prob.sqrt_lam, scale)
    else:
        rest = prob.base.rest * scale
    mesh = dataclasses.replace(prob.base, x=anchor, rest=rest)
    if specs:
        mesh = apply_operators(mesh, theta["ops"], specs)
    return mesh


def solve_shape(cfg, mesh, x_warm):
    """The equilibrium ``x*`` of the posed ``mesh`` (its rest lengths, tethered to its positions) and its
    force residual (:func:`jaxmesh.equilibrium.force_residual`), by Newton or by eq. 4."""
    eq = cfg.equilibrium
    if eq.method == "implicit":
        x = equilibrium(mesh, anchor=mesh.x, eps=eq.eps, method="newton", x0=x_warm, iters=eq.newton_iters,
                        tol=eq.newton_tol)
    else:
        x = equilibrium(mesh, anchor=mesh.x, eps=eq.eps, method="dynamics", x0=mesh.x, steps=eq.bptt_steps,
                        dt=eq.bptt_dt, kv=eq.bptt_kv, tol=eq.bptt_tol, checkpoint=True)
    res = jax.lax.stop_gradient(force_residual(x, mesh, rest=mesh.rest, anchor=mesh.x, eps=eq.eps))
    return x, res


def make_energy(cfg, specs):
    """``energy(theta, prob, x_warm) -> (E, (x*, residual))`` for the configuration (pure, jit/vmap/grad-friendly)."""

    def energy(theta, prob, x_warm):
        mesh = posed_shape(theta, prob, specs)
        x, res = solve_shape(cfg, mesh, x_warm)
        e_img = prob.term.energy(x.T)
        prior = cfg.optim.prior_weight * jnp.sum(theta["modes"] ** 2) + cfg.optim.op_weight * jnp.sum(theta["ops"] ** 2)
        return e_img + prior, (x, res)

    return energy


