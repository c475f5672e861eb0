"""Gradient-based fitting: autodiff of a boundary energy tunes pose, mode weights and operator amplitudes.

``E(theta) = E_image(x*(theta)) + prior(theta)`` where

* ``theta = {pose: (t_row, t_col, angle, log S), modes: z, ops: log K}``: the
  pose of the starting shape, the (standardised, ``w = z sqrt(lambda)``) mode
  weights of the selected regional models of a shape model, and the
  log-amplitudes of named operators (eq. 5-10);
* the forward pass is ``theta -> rest lengths -> equilibrium x* -> boundary
  polygon -> E``: the posed starting shape (the model's mean placed on the init,
  or the init's own mesh) is the anchor; its rest lengths come from the model
  (``r = S (r_mean + M w)``) or the init (``r = S r_init``), then the operators
  act on them; :func:`jaxmesh.equilibrium.equilibrium` solves for the shape
  (internal springs plus a weak tether to the anchor: the image forces are *not*
  in the equilibrium, they only enter through ``E``);
* ``E_image`` is the same boundary energy as the dynamic fit uses (the
  polarity-signed normal derivative of ``I_s`` plus the region term, sampled
  along the whole polygon, tips included, at about one point per px, with C1
  interpolation), at a smoothing that runs coarse to fine;
* ``prior = prior_weight sum z^2`` (the Mahalanobis ``sum w^2 / lambda``) plus
  ``op_weight sum (log K)^2``.

Gradients: ``equilibrium="implicit"`` (Newton + implicit function theorem, the
fast path) or ``"bptt"`` (paper eq. 4 to convergence, backpropagation through
the ``lax.scan``, the reference). Optimiser: optax Adam (default) or L-BFGS.
Schedule: pose grid (the global first step, as in the dynamic fit), then
gradient stages (configurable; default ``pose -> pose+modes``, and
:meth:`GradientConfig.with_operators` adds ``pose+modes+ops``); each stage
updates only the parameters it names. Every Adam stage is one compiled
``lax.while_loop`` that stops on :func:`stalled`; all stages share that program.
Many images at once: :func:`jaxmesh.fitting.batch.fit_batch`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import operators as ops_
from ..equilibrium import equilibrium
from ..geometry import pose_transform
from ..mesh import Mesh
from ..meshing import mesh_from_mask, rasterize
from ..shape import rest_lengths, turn_signs
from .common import (
    FieldCache,
    FitConfig,
    SegmentInfo,
    Stage,
    check_inputs,
    polarity_candidates,
    pose_search,
    samples_per_edge,
)

__all__ = ["DEFAULT_OPERATORS", "GradientConfig", "ModelShape", "OperatorSpec", "Prepared", "Problem",
           "apply_operators", "fit_gradient", "gradient_stages", "initial_theta", "make_energy", "make_problem",
           "place_model", "posed_shape", "prepare", "runner", "stage_learning_rates", "stalled"]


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


@dataclasses.dataclass(frozen=True)
class GradientConfig(FitConfig):
    """Options of the gradient fit (``segment(..., method="gradient")``).

    Attributes
    ----------
    n_medial, sigmas, image_term, polarity, k_ext, k_reg, spacing, shift, shift_step, angles, scales
        The mesh, the image energy and the pose grid, shared with the dynamic fit
        (:class:`jaxmesh.fitting.common.FitConfig`).
    model_levels, model_modes, mode_bound
        The shape model's active modes and their bound (standardised weights within
        ``+-mode_bound``), shared with the dynamic fit.
    equilibrium : str
        ``"implicit"`` (Newton + implicit gradient) or ``"bptt"`` (eq. 4 + backprop through the scan).
    eps : float
        Tether stiffness of the equilibrium.
    newton_iters, bptt_steps, bptt_dt, bptt_kv
        Equilibrium solver settings.
    optimizer : str
        ``"adam"`` or ``"lbfgs"``.
    stages : tuple of (str, int)
        Gradient stages: the parameter group(s) (``"pose"``, ``"modes"``, ``"ops"``,
        joined by ``+``) and the iterations of each.
    lr_pose, lr_modes, lr_ops : float
        Adam step sizes: px and radians (x 0.02, scale x 0.02) per step for the pose,
        standard deviations for the modes, log-amplitude for the operators.
    operators : tuple of OperatorSpec
    prior_weight, op_weight : float
        Weights of ``sum z^2`` and ``sum (log K)^2``.
    energy_rtol : float
        A stage stops when the energy changed by less than this fraction over the last 5
        iterations (:func:`stalled`).
    tol, bound
        Deprecated names of ``energy_rtol`` and ``mode_bound``.
    """

    equilibrium: str = "implicit"
    eps: float = 0.05
    newton_iters: int = 2
    bptt_steps: int = 200
    bptt_dt: float = 0.1
    bptt_kv: float = 1.0
    optimizer: str = "adam"
    stages: tuple[tuple[str, int], ...] = (("pose", 20), ("pose+modes", 30))
    lr_pose: float = 0.3
    lr_modes: float = 0.05
    lr_ops: float = 0.02
    operators: tuple[OperatorSpec, ...] = DEFAULT_OPERATORS
    prior_weight: float = 1.0
    op_weight: float = 50.0
    energy_rtol: float = 1e-3
    tol: float | None = None
    bound: float | None = None

    def __post_init__(self):
        super().__post_init__()
        self.alias("tol", "energy_rtol")
        self.alias("bound", "mode_bound")
        if self.equilibrium not in ("implicit", "bptt"):
            raise ValueError(f"equilibrium={self.equilibrium!r} is unknown; use 'implicit' or 'bptt'")
        if self.optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer={self.optimizer!r} is unknown; use 'adam' or 'lbfgs'")
        for group, n in self.stages:
            bad = set(group.split("+")) - {"pose", "modes", "ops"}
            if bad or int(n) < 0:
                raise ValueError(f"stage {(group, n)!r} must name pose/modes/ops (joined by '+') with n >= 0")

    @classmethod
    def fast(cls, **overrides) -> GradientConfig:
        """The documented fast preset, for inits within about 10 px and 6 degrees (e.g. a fit carried
        over from the neighbouring slice): a local pose grid (+-8 px, 3 angles, 2 scales instead of
        +-16 px, 5 angles, 4 scales), half the iterations and a looser tolerance. The pose grid is
        most of the default's time. ``experiments/speed_accuracy.py`` measures it beside the default."""
        return cls(**{**dict(shift=8.0, angles=(-5.0, 0.0, 5.0), scales=(0.95, 1.05),
                             stages=(("pose", 10), ("pose+modes", 15)), energy_rtol=3e-3), **overrides})

    @classmethod
    def with_operators(cls, **overrides) -> GradientConfig:
        """The full schedule: pose, then pose + modes, then pose + modes + the operator amplitudes
        (``operators``), with more Newton iterations and a tighter tolerance."""
        return cls(**{**dict(stages=(("pose", 20), ("pose+modes", 40), ("pose+modes+ops", 30)), energy_rtol=3e-4,
                             newton_iters=3), **overrides})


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


def place_model(model, mask, *, levels=(0,), modes="kept", dtype=None):
    """Place ``model`` on an init mask and build its :class:`ModelShape` (the active levels' models)."""
    placed = model.place(mask, dtype=dtype)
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


def make_energy(cfg: GradientConfig, specs):
    """``energy(theta, prob, x_warm) -> (E, x*)`` for the configuration (pure, jit/vmap/grad-friendly)."""

    def energy(theta, prob, x_warm):
        mesh = posed_shape(theta, prob, specs)
        if cfg.equilibrium == "implicit":
            x = equilibrium(mesh, anchor=mesh.x, eps=cfg.eps, method="newton", x0=x_warm,
                            iters=cfg.newton_iters)
        else:
            x = equilibrium(mesh, anchor=mesh.x, eps=cfg.eps, method="dynamics", x0=mesh.x,
                            steps=cfg.bptt_steps, dt=cfg.bptt_dt, kv=cfg.bptt_kv, checkpoint=True)
        e_img = prob.term.energy(x.T)
        prior = cfg.prior_weight * jnp.sum(theta["modes"] ** 2) + cfg.op_weight * jnp.sum(theta["ops"] ** 2)
        return e_img + prior, x

    return energy


# ------------------------------------------------------------------------------------------
# the stages
# ------------------------------------------------------------------------------------------
def gradient_stages(cfg: GradientConfig, n_modes: int) -> list[tuple[str, int, float]]:
    """The stages a fit runs: ``(group, iterations, sigma)``, the stage k at ``stage_sigmas[k]`` (the last
    sigma for later stages); a stage of 0 iterations, or of modes only without modes, is skipped."""
    sig = cfg.stage_sigmas
    out = []
    for k, (group, iters) in enumerate(cfg.stages):
        if not iters or (group == "modes" and not n_modes):
            continue
        out.append((group, int(iters), sig[min(k, len(sig) - 1)]))
    return out


def stalled(e, e_old, k, rtol):
    """The early-stop rule of every gradient stage (Adam and L-BFGS): after at least 5 iterations, the
    energy changed by at most ``rtol * max(|E|, 1)`` over the last 5."""
    return (k >= 5) & (jnp.abs(e - e_old) <= rtol * jnp.maximum(jnp.abs(e), 1.0))


def stage_learning_rates(theta, cfg, group):
    """Adam step sizes of a stage: the configured ones for the groups it names, 0 for the others."""
    active = set(group.split("+"))
    dt = theta["pose"].dtype
    pose_lr = jnp.array([cfg.lr_pose, cfg.lr_pose, 0.02 * cfg.lr_pose, 0.02 * cfg.lr_pose], dt)
    return {
        "pose": pose_lr * ("pose" in active),
        "modes": jnp.full_like(theta["modes"], cfg.lr_modes * ("modes" in active)),
        "ops": jnp.full_like(theta["ops"], cfg.lr_ops * ("ops" in active)),
    }


def stage_runner(cfg, specs, *, batched=False):
    """A pure function running up to ``iters`` Adam steps with an early stop (one ``lax.while_loop``).

    ``iters`` is a traced argument, so every stage of a fit (and every stage
    length) shares one compiled program; a stage that converges stops there.
    With ``batched`` every input has a leading batch axis (``lr`` and ``iters``
    excepted): ``"vmap"`` vectorises the whole run over the batch, ``True`` runs
    it for one image after another inside the same compiled program
    (``lax.map``). The default batch mode is ``lax.map``: on XLA's CPU runtime
    (jaxlib 0.10) the vmapped run deadlocked intermittently (all threads idle),
    also with ``--xla_cpu_multi_thread_eigen=false``, while the mapped run did not.
    """
    energy = make_energy(cfg, specs)
    vg = jax.value_and_grad(energy, has_aux=True)
    adam = optax.scale_by_adam()

    def step_one(carry, prob, lr):
        theta, state, x_warm, hist, done, k = carry
        (e, x), g = vg(theta, prob, x_warm)
        upd, state_new = adam.update(g, state, theta)
        new = jax.tree_util.tree_map(lambda p, u, s: p - s * u, theta, upd, lr)
        new = {**new, "modes": jnp.clip(new["modes"], -cfg.mode_bound, cfg.mode_bound)}
        # early stop: hist[k % 5] holds E of 5 steps ago (the step that stops is not taken)
        done_new = done | stalled(e, hist[k % 5], k, cfg.energy_rtol) | ~jnp.isfinite(e)
        keep = lambda a, b: jnp.where(done_new, a, b)  # noqa: E731
        theta = jax.tree_util.tree_map(keep, theta, new)
        state = jax.tree_util.tree_map(keep, state, state_new)
        x_warm = jnp.where(done_new | ~jnp.all(jnp.isfinite(x)), x_warm, x)
        hist = hist.at[k % 5].set(e)
        return theta, state, x_warm, hist, done_new, k + 1

    def run_one(theta, x_warm, prob, lr, iters):
        carry = (theta, adam.init(theta), x_warm, jnp.full((5,), jnp.inf, x_warm.dtype), jnp.zeros((), bool),
                 jnp.zeros((), jnp.int32))
        theta, _, x_warm, _, _, k = jax.lax.while_loop(lambda c: ~c[4] & (c[5] < iters),
                                                       lambda c: step_one(c, prob, lr), carry)
        e_final, x = energy(theta, prob, x_warm)
        return theta, x, e_final, k

    if batched == "vmap":
        return jax.vmap(run_one, in_axes=(0, 0, 0, None, None))
    if batched:
        return lambda theta, x_warm, prob, lr, iters: jax.lax.map(lambda a: run_one(*a, lr, iters),
                                                                  (theta, x_warm, prob))
    return run_one


_RUNNERS: dict = {}


def runner(cfg, specs, batched=False):
    """The jitted :func:`stage_runner` for a configuration (cached: one compiled program per configuration)."""
    key = (cfg, specs, batched)
    if key not in _RUNNERS:
        _RUNNERS[key] = jax.jit(stage_runner(cfg, specs, batched=batched))
    return _RUNNERS[key]


def lbfgs_stage(cfg, specs, iters, theta, x_warm, prob, group):
    """L-BFGS on the active group (the others frozen), optax's standard loop, jitted steps, :func:`stalled`."""
    energy = make_energy(cfg, specs)
    active = set(group.split("+"))
    frozen = {k: v for k, v in theta.items() if k not in active}
    free = {k: v for k, v in theta.items() if k in active}

    def f(p):
        return energy({**frozen, **p}, prob, x_warm)[0]

    opt = optax.lbfgs()
    state = opt.init(free)
    vg = optax.value_and_grad_from_state(f)

    @jax.jit
    def step(p, state):
        value, grad = vg(p, state=state)
        upd, state = opt.update(grad, state, p, value=value, grad=grad, value_fn=f)
        return optax.apply_updates(p, upd), state, value

    hist = []
    n = 0
    for n in range(1, iters + 1):  # noqa: B007 - n is the iteration count returned
        free, state, value = step(free, state)
        value = float(value)
        if not np.isfinite(value) or (hist and bool(stalled(value, hist[max(len(hist) - 5, 0)], len(hist),
                                                            cfg.energy_rtol))):
            break
        hist.append(value)
    theta = {**frozen, **free}
    e, x = jax.jit(energy)(theta, prob, x_warm)
    return theta, x, e, n


# ------------------------------------------------------------------------------------------
# preparation and the fit
# ------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Prepared:
    """The numpy-side preparation of one image: the starting shape, the fields, the polarity and pose.

    Attributes
    ----------
    image : (H, W) float
    mask : (H, W) bool
        The init mask.
    base : Mesh
        The starting shape at rest (the init's mesh, or the model's mean placed on it).
    shape : ModelShape or None
    fields : FieldCache
    c0 : (2,) array
        The pose centre.
    polarity : float
    pose0 : (4,) array
        The best pose of the grid.
    per_edge : int
        Boundary samples per polygon edge.
    grid_energy : float
    grid_poses : int
        Poses the grid evaluated.
    """

    image: Any
    mask: Any
    base: Mesh
    shape: Any
    fields: FieldCache
    c0: Any
    polarity: float
    pose0: Any
    per_edge: int
    grid_energy: float
    grid_poses: int


def prepare(image, init_mask, cfg, *, model=None, init_mesh=None, dtype=None, per_edge=None) -> Prepared:
    """Numpy-side preparation of one image: starting mesh, polarity and pose grid, fields."""
    img, m = check_inputs(image, init_mask)
    if init_mesh is not None:
        base, shape = init_mesh, None
    elif model is not None:
        base, shape = place_model(model, m, levels=cfg.model_levels, modes=cfg.model_modes, dtype=dtype)
    else:
        base, shape = mesh_from_mask(m, n_medial=cfg.n_medial, dtype=dtype), None
    per_edge = per_edge or samples_per_edge(base, cfg.spacing)
    fields = FieldCache(cfg, img, m, base.x.dtype)
    c0 = jnp.mean(base.x, axis=0)
    # the grid needs only a coarse view: half the boundary samples
    best = pose_search(fields, cfg, base, c0, polarity_candidates(cfg, img, m), per_edge=max(1, per_edge // 2),
                       refine=False)
    return Prepared(image=img, mask=m, base=base, shape=shape, fields=fields, c0=c0, polarity=best.polarity,
                    pose0=best.pose, per_edge=per_edge, grid_energy=best.energy, grid_poses=best.evaluated)


def initial_theta(prep: Prepared, specs):
    """The parameters at the start of the gradient stages: the grid's pose, zero modes, zero log-amplitudes."""
    dt_ = prep.base.x.dtype
    n_modes = 0 if prep.shape is None else prep.shape.n_modes
    return {"pose": jnp.asarray(prep.pose0, dt_), "modes": jnp.zeros((n_modes,), dt_),
            "ops": jnp.zeros((len(specs),), dt_)}


def make_problem(prep: Prepared, sigma) -> Problem:
    """The :class:`Problem` of a prepared image at smoothing ``sigma``."""
    base = prep.base
    term = prep.fields.terms(sigma, base, polarity=prep.polarity, per_edge=prep.per_edge)
    shape = prep.shape
    sq = (jnp.sqrt(jnp.asarray(shape.eigenvalues, base.x.dtype)) if shape is not None
          else jnp.zeros((0,), base.x.dtype))
    return Problem(base=base, c0=prep.c0, term=term, shape=shape, sqrt_lam=sq)


def fit_gradient(image, init_mask, *, model=None, config: GradientConfig | None = None, init_mesh=None, dtype=None,
                 **options):
    """Gradient-based fit of one image (see the module docstring).

    Parameters
    ----------
    image : (H, W) array-like
    init_mask : (H, W) bool array-like
        Rough initial outline (location, size and shape).
    model : shape model or None
        With a model its mean shape is placed on the init and its selected modes
        are fitted; without, the init's own mesh is the starting shape, and only
        the pose and the operators are fitted.
    config : GradientConfig or None
        ``**options`` override single fields.

    Returns
    -------
    mask : (H, W) bool
        ``rasterize(mesh, image.shape)``.
    mesh : Mesh
        The fitted equilibrium mesh.
    info : jaxmesh.SegmentInfo
    """
    cfg = GradientConfig.resolve(config, "gradient option", **options)
    specs = tuple(cfg.operators)
    t0 = time.perf_counter()
    prep = prepare(image, init_mask, cfg, model=model, init_mesh=init_mesh, dtype=dtype)
    theta = initial_theta(prep, specs)
    x_warm = pose_transform(prep.base.x, prep.c0, theta["pose"])
    stages = [Stage(name="pose grid", sigma=cfg.sigmas[0], steps=prep.grid_poses, status="OK",
                    energy=prep.grid_energy)]
    for group, iters, sigma in gradient_stages(cfg, int(theta["modes"].shape[0])):
        prob = make_problem(prep, sigma)
        if cfg.optimizer == "adam":
            lr = stage_learning_rates(theta, cfg, group)
            theta, x, e, n = runner(cfg, specs)(theta, x_warm, prob, lr, jnp.asarray(iters, jnp.int32))
        else:
            theta, x, e, n = lbfgs_stage(cfg, specs, iters, theta, x_warm, prob, group)
        x_warm = x
        ok = bool(jnp.all(jnp.isfinite(x))) and np.isfinite(float(e))
        stages.append(Stage(name=group, sigma=float(sigma), steps=int(n), status="OK" if ok else "NONFINITE",
                            energy=float(e)))
        if not ok:
            raise FloatingPointError(f"gradient fit: stage {group!r} produced a non-finite energy or shape; "
                                     "lower the learning rates (lr_*) or use equilibrium='bptt'")
    mesh = dataclasses.replace(posed_shape(theta, make_problem(prep, cfg.stage_sigmas[-1]), specs), x=x_warm)
    mesh = dataclasses.replace(mesh, v=jnp.zeros_like(mesh.x))
    seconds = time.perf_counter() - t0
    pose = np.asarray(theta["pose"], np.float64)
    info = SegmentInfo(method="gradient", polarity=prep.polarity,
                       pose=dict(translation=(float(pose[0]), float(pose[1])), angle=float(pose[2]),
                                 scale=float(np.exp(pose[3])), modes=np.asarray(theta["modes"]).tolist(),
                                 ops=np.asarray(theta["ops"]).tolist()),
                       stages=stages, seconds=seconds, energy=stages[-1].energy, init_mesh=prep.base)
    return rasterize(mesh, prep.image.shape), mesh, info
