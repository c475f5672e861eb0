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
``lax.while_loop`` that stops on the tolerance; all stages share that program.

Batched fits (:func:`fit_batch`) run the optimisation over many images (or
several starts on one image) with the same compiled program, called once per stage.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .equilibrium import equilibrium
from .fit import ImageEnergyConfig, _check_inputs, _Fields, _per_edge, _similarity, grid_search
from .image import estimate_polarity
from .mesh import Mesh

__all__ = ["GradientConfig", "OperatorSpec", "fit_gradient", "fit_batch", "make_energy"]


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
class GradientConfig(ImageEnergyConfig):
    """Options of the gradient fit (``segment(..., method="gradient")``).

    Attributes
    ----------
    n_medial, sigmas, image_term, polarity, k_ext, k_reg, shift, shift_step, angles, scales, spacing
        The image energy and the pose grid, shared with the dynamic fit (:class:`jaxmesh.fit.ImageEnergyConfig`).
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
    bound : float
        Standardised mode weights are kept within ``+-bound`` (``|w| <= bound sqrt(lambda)``).
    model_levels : tuple of int
        Levels of the shape model's hierarchy whose regional models are fitted
        (0: one model per spring type over the whole axis).
    model_modes : "kept", "all" or int
        Modes per regional model (see :meth:`jaxmesh.ShapeModel.basis`).
    tol : float
        Stop a stage when the relative energy change over 5 iterations is below ``tol``.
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
    bound: float = 3.0
    model_levels: tuple[int, ...] = (0,)
    model_modes: Any = "kept"
    tol: float = 1e-3

    def __post_init__(self):
        super().__post_init__()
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
                             stages=(("pose", 10), ("pose+modes", 15)), tol=3e-3), **overrides})

    @classmethod
    def with_operators(cls, **overrides) -> GradientConfig:
        """The full schedule: pose, then pose + modes, then pose + modes + the operator amplitudes
        (``operators``), with more Newton iterations and a tighter tolerance."""
        return cls(**{**dict(stages=(("pose", 20), ("pose+modes", 40), ("pose+modes+ops", 30)), tol=3e-4,
                             newton_iters=3), **overrides})


# ------------------------------------------------------------------------------------------
# parametrisation
# ------------------------------------------------------------------------------------------
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModelShape:
    """A shape model's active modes as the fit's rest-length map (statistical actuation, eq. 15).

    ``rest(w, scale) = rest_lengths(basis, w, log_scale + log(scale), turn_sign)``
    (:func:`jaxmesh.shape_model.rest_lengths`): the modelled springs from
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
        from .shape_model import rest_lengths

        return rest_lengths(self.basis, w, self.log_scale + jnp.log(scale), turn_sign=self.turn_sign)


def place_model(model, mask, *, levels=(0,), modes="kept", dtype=None):
    """Place ``model`` on an init mask and build its :class:`ModelShape` (the active levels' models)."""
    from .shape_model import turn_signs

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
class _Problem:
    """Everything the energy needs, as a pytree (one per image; vmappable)."""

    base: Mesh  # the starting shape (positions and rest lengths), at rest
    c0: Any  # (2,) pose centre
    term: Any  # image term with an ``energy((2, N) x)``
    shape: Any  # shape-model adapter or None
    sqrt_lam: Any  # (n_modes,) or (0,)


def _apply_operators(mesh, ops_logk, specs):
    from . import operators as O

    med = mesh.x[mesh.medial]
    seg = jnp.sqrt(jnp.sum((med[1:] - med[:-1]) ** 2, axis=-1))
    length = jnp.sum(seg)
    for k, spec in enumerate(specs):
        c = O.medial_point(mesh, spec.fraction)
        amp = jnp.exp(ops_logk[k])
        r = spec.radius * length
        if spec.kind == "local_scale":
            mesh = O.local_scale(mesh, center=c, radius=r, amplitude=amp)
        elif spec.kind == "bulge":
            mesh = O.bulge(mesh, center=c, radius=r, amplitude=amp)
        elif spec.kind == "bend":
            mesh = O.bend(mesh, center=c, radius=r, amplitude=amp)
        elif spec.kind == "taper":
            mesh = O.taper(mesh, center=c, radius=r, amplitude=amp)
        else:
            i = jnp.clip(jnp.round(spec.fraction * (med.shape[0] - 1)).astype(jnp.int32), 0, med.shape[0] - 2)
            mesh = O.stretch(mesh, center=c, radius=r, amplitude=amp, direction=med[i + 1] - med[i])
    return mesh


def _shape(theta, prob: _Problem, specs):
    """Posed anchor mesh with the rest lengths theta implies."""
    pose = theta["pose"]
    anchor = _similarity(prob.base.x, prob.c0, pose)
    scale = jnp.exp(pose[3])
    if prob.shape is not None and theta["modes"].shape[0]:
        rest = prob.shape.rest(theta["modes"] * prob.sqrt_lam, scale)
    else:
        rest = prob.base.rest * scale
    mesh = dataclasses.replace(prob.base, x=anchor, rest=rest)
    if specs:
        mesh = _apply_operators(mesh, theta["ops"], specs)
    return mesh


def make_energy(cfg: GradientConfig, specs):
    """``energy(theta, prob, x_warm) -> (E, x*)`` for the configuration (pure, jit/vmap/grad-friendly)."""

    def energy(theta, prob, x_warm):
        mesh = _shape(theta, prob, specs)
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


def _lr_tree(theta, cfg, group):
    active = set(group.split("+"))
    dt = theta["pose"].dtype
    pose_lr = jnp.array([cfg.lr_pose, cfg.lr_pose, 0.02 * cfg.lr_pose, 0.02 * cfg.lr_pose], dt)
    return {
        "pose": pose_lr * ("pose" in active),
        "modes": jnp.full_like(theta["modes"], cfg.lr_modes * ("modes" in active)),
        "ops": jnp.full_like(theta["ops"], cfg.lr_ops * ("ops" in active)),
    }


def _stage_runner(cfg, specs, *, batched=False):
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
        new = {**new, "modes": jnp.clip(new["modes"], -cfg.bound, cfg.bound)}
        # early stop: relative change of E over the last 5 steps below tol (that step is not taken)
        old = hist[k % 5]
        conv = (k >= 5) & (jnp.abs(e - old) <= cfg.tol * jnp.maximum(jnp.abs(e), 1.0))
        done_new = done | conv | ~jnp.isfinite(e)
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


def _runner(cfg, specs, batched=False):
    key = (cfg, specs, batched)
    if key not in _RUNNERS:
        _RUNNERS[key] = jax.jit(_stage_runner(cfg, specs, batched=batched))
    return _RUNNERS[key]


def _lbfgs_stage(cfg, specs, iters, theta, x_warm, prob, group):
    """L-BFGS on the active group (the others frozen), optax's standard loop, jitted steps."""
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

    hist = []  # the same stopping rule as Adam's: relative change of E over the last 5 iterations
    n = 0
    for n in range(1, iters + 1):  # noqa: B007 - n is the iteration count returned
        free, state, value = step(free, state)
        value = float(value)
        if not np.isfinite(value) or (len(hist) >= 5 and abs(hist[-5] - value) <= cfg.tol * max(abs(value), 1.0)):
            break
        hist.append(value)
    theta = {**frozen, **free}
    e, x = jax.jit(energy)(theta, prob, x_warm)
    return theta, x, e, n


# ------------------------------------------------------------------------------------------
# public entry points
# ------------------------------------------------------------------------------------------
def _prepare(image, init_mask, cfg, *, model=None, init_mesh=None, dtype=None, per_edge=None):
    """Numpy-side preparation of one image: starting mesh, polarity and pose grid, fields."""
    from .meshing import mesh_from_mask

    img, m = _check_inputs(image, init_mask)
    if init_mesh is not None:
        base, shape = init_mesh, None
    elif model is not None:
        base, shape = place_model(model, m, levels=cfg.model_levels, modes=cfg.model_modes, dtype=dtype)
    else:
        base, shape = mesh_from_mask(m, n_medial=cfg.n_medial, dtype=dtype), None
    dt_ = base.x.dtype
    per_edge = per_edge or _per_edge(base, cfg.spacing)
    fields = _Fields(cfg, img, m, dt_)
    c0 = jnp.mean(base.x, axis=0)
    shifts = np.arange(-cfg.shift, cfg.shift + 1e-9, cfg.shift_step)
    grid = np.array([[tr, tc, np.deg2rad(a), np.log(s)] for tr in shifts for tc in shifts for a in cfg.angles
                     for s in cfg.scales])
    guess = estimate_polarity(img, m)
    candidates = [float(cfg.polarity)] if cfg.polarity is not None else [guess, -guess]
    # the grid needs only a coarse view: half the boundary samples
    best = grid_search(fields, cfg.sigmas[0], base, c0, grid, candidates, max(1, per_edge // 2))
    return dict(img=img, mask=m, base=base, shape=shape, fields=fields, c0=c0, polarity=best[1], pose0=best[2],
                per_edge=per_edge, grid_energy=best[0])


def _theta0(prep, cfg, specs):
    dt_ = prep["base"].x.dtype
    n_modes = 0 if prep["shape"] is None else prep["shape"].n_modes
    return {"pose": jnp.asarray(prep["pose0"], dt_), "modes": jnp.zeros((n_modes,), dt_),
            "ops": jnp.zeros((len(specs),), dt_)}


def _problem(prep, sigma):
    base = prep["base"]
    term = prep["fields"].terms(sigma, base, polarity=prep["polarity"], per_edge=prep["per_edge"])
    shape = prep["shape"]
    sq = (jnp.sqrt(jnp.asarray(shape.eigenvalues, base.x.dtype)) if shape is not None
          else jnp.zeros((0,), base.x.dtype))
    return _Problem(base=base, c0=prep["c0"], term=term, shape=shape, sqrt_lam=sq)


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
    info : jaxmesh.fit.SegmentInfo
    """
    from .fit import SegmentInfo
    from .meshing import rasterize

    cfg = GradientConfig.resolve(config, "gradient option", **options)
    specs = tuple(cfg.operators)
    t0 = time.perf_counter()
    prep = _prepare(image, init_mask, cfg, model=model, init_mesh=init_mesh, dtype=dtype)
    theta = _theta0(prep, cfg, specs)
    x_warm = _similarity(prep["base"].x, prep["c0"], theta["pose"])
    stages = [dict(stage="pose grid", sigma=cfg.sigmas[0], steps=0, status="OK", energy=prep["grid_energy"])]
    sig = list(cfg.sigmas[1:]) or list(cfg.sigmas)
    for k, (group, iters) in enumerate(cfg.stages):
        if not iters or (group == "modes" and not theta["modes"].shape[0]):
            continue
        sigma = sig[min(k, len(sig) - 1)]
        prob = _problem(prep, sigma)
        if cfg.optimizer == "adam":
            lr = _lr_tree(theta, cfg, group)
            theta, x, e, n = _runner(cfg, specs)(theta, x_warm, prob, lr, jnp.asarray(int(iters), jnp.int32))
        else:
            theta, x, e, n = _lbfgs_stage(cfg, specs, int(iters), theta, x_warm, prob, group)
        x_warm = x
        ok = bool(jnp.all(jnp.isfinite(x))) and np.isfinite(float(e))
        stages.append(dict(stage=group, sigma=sigma, steps=int(n), status="OK" if ok else "NONFINITE",
                           energy=float(e)))
        if not ok:
            raise FloatingPointError(f"gradient fit: stage {group!r} produced a non-finite energy or shape; "
                                     "lower the learning rates (lr_*) or use equilibrium='bptt'")
    mesh = dataclasses.replace(_shape(theta, _problem(prep, sig[-1]), specs), x=x_warm)
    mesh = dataclasses.replace(mesh, v=jnp.zeros_like(mesh.x))
    seconds = time.perf_counter() - t0
    pose = np.asarray(theta["pose"], np.float64)
    info = SegmentInfo(method="gradient", polarity=prep["polarity"],
                       pose=dict(translation=(float(pose[0]), float(pose[1])), angle=float(pose[2]),
                                 scale=float(np.exp(pose[3])), modes=np.asarray(theta["modes"]).tolist(),
                                 ops=np.asarray(theta["ops"]).tolist()),
                       stages=stages, seconds=seconds, energy=stages[-1]["energy"], init_mesh=prep["base"])
    return rasterize(mesh, prep["img"].shape), mesh, info


def fit_batch(images, init_masks, *, model=None, config: GradientConfig | None = None, dtype=None, progress=None,
              batch_mode: str = "map", **options):
    """Fit many images at once: the gradient fit mapped over the batch in one compiled program.

    Every image must have the same shape; the per-image preparation (meshing
    the init, pose grid, fields) runs in numpy first, then each gradient stage
    is one compiled call over the whole batch (each image stops on its own
    tolerance).

    Parameters
    ----------
    images, init_masks : sequences of (H, W) arrays
    progress : callable or None
        Called as ``progress(done, total, label)`` during the preparation and
        after each stage (e.g. to draw a progress bar).
    batch_mode : str
        ``"map"`` (default): one compiled program fits the images one after the
        other (``lax.map``); ``"vmap"``: vectorised over the batch (faster when
        it runs, but XLA's CPU runtime was seen to deadlock on it).

    Returns
    -------
    list of (mask, mesh) tuples
    """
    from .meshing import rasterize

    cfg = GradientConfig.resolve(config, "gradient option", **options)
    specs = tuple(cfg.operators)
    if len(images) != len(init_masks) or not len(images):
        raise ValueError(f"fit_batch needs as many init masks as images (got {len(images)} and {len(init_masks)})")
    shapes = {np.asarray(a).shape for a in images}
    if len(shapes) != 1:
        raise ValueError(f"fit_batch needs images of one shape; got {sorted(shapes)}")
    preps = []
    for k, (img, m) in enumerate(zip(images, init_masks)):
        first = preps[0]["per_edge"] if preps else None
        preps.append(_prepare(img, m, cfg, model=model, dtype=dtype, per_edge=first))
        if progress:
            progress(k + 1, len(images), "prepared")
    def stack(*leaves):  # on the host: one transfer per leaf, no per-shape compilation
        return jnp.asarray(np.stack([np.asarray(a) for a in leaves]))

    thetas = jax.tree_util.tree_map(stack, *[_theta0(p, cfg, specs) for p in preps])
    x_warm = jnp.stack([_similarity(p["base"].x, p["c0"], jnp.asarray(p["pose0"], p["base"].x.dtype))
                        for p in preps])
    sig = list(cfg.sigmas[1:]) or list(cfg.sigmas)
    for k, (group, iters) in enumerate(cfg.stages):
        if not iters or (group == "modes" and not thetas["modes"].shape[-1]):
            continue
        sigma = sig[min(k, len(sig) - 1)]
        probs = jax.tree_util.tree_map(stack, *[_problem(p, sigma) for p in preps])
        lr = _lr_tree(jax.tree_util.tree_map(lambda a: a[0], thetas), cfg, group)
        if batch_mode not in ("map", "vmap"):
            raise ValueError(f"batch_mode={batch_mode!r} is unknown; use 'map' or 'vmap'")
        run = _runner(cfg, specs, batched="vmap" if batch_mode == "vmap" else True)
        thetas, x_warm, _, _ = run(thetas, x_warm, probs, lr, jnp.asarray(int(iters), jnp.int32))
        if progress:
            jax.block_until_ready(x_warm)
            progress(k + 1, len(cfg.stages), f"stage {group}")
    out = []
    for b, p in enumerate(preps):
        theta = jax.tree_util.tree_map(lambda a, b=b: a[b], thetas)
        mesh = dataclasses.replace(_shape(theta, _problem(p, sig[-1]), specs), x=x_warm[b])
        out.append((rasterize(mesh, p["img"].shape), mesh))
    return out
