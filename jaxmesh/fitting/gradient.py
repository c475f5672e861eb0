"""Gradient-based fitting: autodiff of a boundary energy tunes pose, mode weights and operator amplitudes.

``E(theta) = E_image(x*(theta)) + prior(theta)`` (:mod:`jaxmesh.fitting.energy`) where

* ``theta = {pose: (t_row, t_col, angle, log S), modes: z, ops: log K}``: the
  pose of the starting shape, the (standardised, ``w = z sqrt(lambda)``) mode
  weights of the selected regional models of a shape model, and the
  log-amplitudes of named operators (eq. 5-10);
* the forward pass is ``theta -> rest lengths -> equilibrium x* -> boundary
  polygon -> E``; the image forces are *not* in the equilibrium, they only enter
  through ``E``, the same boundary energy as the dynamic fit's (the
  polarity-signed normal derivative of ``I_s`` plus the region term, sampled
  along the whole polygon, with C1 interpolation), at a smoothing that runs
  coarse to fine;
* ``prior = prior_weight sum z^2`` (the Mahalanobis ``sum w^2 / lambda``) plus
  ``op_weight sum (log K)^2``.

Gradients: ``equilibrium="implicit"`` (Newton to a force-residual tolerance, the
implicit function theorem; the fast path) or ``"bptt"`` (paper eq. 4,
backpropagation through the ``lax.scan``, the reference); each stage reports its
equilibrium's residual, and a stage that ended above the tolerance says so.
Optimiser: optax Adam (default) or L-BFGS. Schedule: pose grid (the global first
step, as in the dynamic fit), then gradient stages (configurable; default ``pose
-> pose+modes``, and :meth:`GradientConfig.with_operators` adds
``pose+modes+ops``); each stage updates only the parameters it names, a group
without parameters is dropped and an empty stage skipped. Every Adam stage is one
compiled ``lax.while_loop`` that stops on :func:`stalled`; all stages share that
program. The fit ends with the bounded relaxation of :func:`jaxmesh.fitting.relax.relax`
under the image forces, so the outline reaches edges the starting shape, or the
model's span, misses; without a model it is what changes the shape (the bend and
shear springs and the bound keep it a CC), and, as the dynamic fit, the stages and the
relaxation run again from the start with its splenium enlarged by eq. 6
(:func:`jaxmesh.fitting.splenium.refit_splenium`), kept if its energy is lower. The start is
the init's medial axis with the standard thickness (:mod:`jaxmesh.fitting.start`). Many images at once:
:func:`jaxmesh.fitting.batch.fit_batch`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..cache import program
from ..geometry import pose_transform
from ..mesh import Mesh
from ..meshing import mesh_from_mask, rasterize
from . import config as conf
from .common import (
    FieldCache,
    SegmentInfo,
    Stage,
    check_inputs,
    polarity_candidates,
    samples_per_edge,
)
from .config import (
    DynamicsConfig,
    EndsConfig,
    EnergyConfig,
    EquilibriumConfig,
    ModelConfig,
    PoseConfig,
    RelaxConfig,
)
from .energy import (
    DEFAULT_OPERATORS,
    ModelShape,
    OperatorSpec,
    Problem,
    apply_operators,
    make_energy,
    place_model,
    posed_shape,
    solve_shape,
)
from .posing import find_pose
from .relax import DeformContext, relax
from .splenium import refit_genu, refit_splenium

__all__ = ["DEFAULT_OPERATORS", "PRESETS", "GradientConfig", "ModelShape", "OperatorSpec",
           "OptimConfig", "Prepared", "Problem", "apply_operators", "fit_gradient", "fitted_mesh", "gradient_stage",
           "gradient_stages", "initial_theta", "make_energy", "make_problem", "place_model", "posed_shape",
           "preset_config", "prepare", "runner", "runner_settings", "solve_shape",
           "stage_learning_rates", "stage_warnings", "stalled"]


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """The gradient fit's optimiser, its stages and the priors of its energy.

    Attributes
    ----------
    optimizer : str
        ``"adam"`` or ``"lbfgs"``.
    stages : tuple of (str, int)
        Gradient stages: the parameter group(s) (``"pose"``, ``"modes"``, ``"ops"``, or ``"shape"``: the
        modes with a model, the operator amplitudes without one; joined by ``+``) and the iterations of
        each. A group with no parameters is dropped from its stage, and a stage left with nothing to fit
        is skipped; the stage is reported by the groups it fitted.
    lr_pose, lr_modes, lr_ops : float
        Adam step sizes: px and radians (x 0.02, scale x 0.02) per step for the pose, standard deviations
        for the modes, log-amplitude for the operators.
    operators : tuple of OperatorSpec
        Operators with fitted amplitudes (eq. 5-10 at stations along the axis); only evaluated when a
        stage fits them (``ops``, or ``shape`` without a model): the shape prior of a fit without a model.
    prior_weight, op_weight : float
        Weights of ``sum z^2`` and ``sum (log K)^2``.
    energy_rtol : float
        A stage stops when the energy changed by less than this fraction over the last 5 iterations
        (:func:`stalled`).
    """

    optimizer: str = "adam"
    stages: tuple[tuple[str, int], ...] = (("shape", 30),)
    lr_pose: float = 0.3
    lr_modes: float = 0.05
    lr_ops: float = 0.02
    operators: tuple[OperatorSpec, ...] = DEFAULT_OPERATORS
    prior_weight: float = 1.0
    op_weight: float = 50.0
    energy_rtol: float = 1e-3

    def __post_init__(self):
        if self.optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer={self.optimizer!r} is unknown; use 'adam' or 'lbfgs'")
        for group, n in self.stages:
            bad = set(group.split("+")) - {"pose", "modes", "ops", "shape"}
            if bad or int(n) < 0:
                raise ValueError(f"stage {(group, n)!r} must name pose/modes/ops/shape (joined by '+') with n >= 0")


@conf.composed
class GradientConfig:
    """Options of the gradient fit (``segment(..., method="gradient")``), composed of parts.

    Attributes
    ----------
    energy, pose, dynamics, ends, model, pixel_mm
        The image energy, the pose grid, the guarded dynamics of the closing relaxation, the splenium
        refit (fits with a model skip it), the start's mesh and the model's active modes, and the pixel
        size: as the dynamic fit's (:class:`jaxmesh.DynamicConfig`).
    relax : RelaxConfig
        The closing relaxation (:func:`jaxmesh.fitting.relax.relax`): bounded creep under the image
        forces, so the boundary reaches edges the starting shape or the model's span misses. Its
        ``shear_ks`` is None here (the shear springs softened as the others): the gradient stages already
        fit the shape, and the dynamic fit's softer shear springs lowered the dev Dice (0.9558 -> 0.9545).
    equilibrium : EquilibriumConfig
        The static equilibrium inside the energy and its gradient.
    optim : OptimConfig
        The optimiser, the stages and the priors.

    Every option also has a flat name (:data:`jaxmesh.fitting.config.OPTIONS`), as ``jm.segment`` takes
    it: ``GradientConfig.of(lr_pose=0.5)``.
    """

    energy: EnergyConfig = dataclasses.field(default_factory=EnergyConfig)
    pose: PoseConfig = dataclasses.field(default_factory=PoseConfig)
    dynamics: DynamicsConfig = dataclasses.field(default_factory=DynamicsConfig)
    relax: RelaxConfig = dataclasses.field(default_factory=lambda: RelaxConfig(shear_ks=None))
    ends: EndsConfig = dataclasses.field(default_factory=EndsConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    equilibrium: EquilibriumConfig = dataclasses.field(default_factory=EquilibriumConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    pixel_mm: float | None = None

    @classmethod
    def fast(cls, **overrides) -> GradientConfig:
        """The documented fast preset (:data:`PRESETS` ``"fast"``), for inits within about 10 px and 6 degrees
        (e.g. a fit carried over from the neighbouring slice)."""
        return preset_config("fast", **overrides)

    @classmethod
    def with_operators(cls, **overrides) -> GradientConfig:
        """The full schedule (:data:`PRESETS` ``"operators"``)."""
        return preset_config("operators", **overrides)

    def active_operators(self, n_modes: int = 0) -> tuple:
        """The operators a fit with ``n_modes`` modes evaluates: ``operators`` if a stage names ``ops``
        (or ``shape`` and there are no modes), else none."""
        want = {"ops"} | ({"shape"} if not n_modes else set())
        stages = self.optim.stages
        return tuple(self.optim.operators) if any(want & set(g.split("+")) for g, n in stages if n) else ()


# ------------------------------------------------------------------------------------------
# the stages
# ------------------------------------------------------------------------------------------
def gradient_stages(cfg: GradientConfig, n_modes: int, n_ops: int | None = None) -> list[tuple[str, int, float]]:
    """The stages a fit runs: ``(groups, iterations, sigma)``, stage k at ``stage_sigmas[k]`` (the last
    sigma for later stages). ``shape`` is ``modes`` with modes, else ``ops``; a group with no
    parameters (``modes`` without modes, ``ops`` without operators) is dropped from its stage; a
    stage of 0 iterations or with no group left is skipped."""
    sig = cfg.energy.stage_sigmas
    n_ops = len(cfg.active_operators(n_modes)) if n_ops is None else n_ops
    sizes = {"pose": 4, "modes": n_modes, "ops": n_ops}
    out = []
    for k, (group, iters) in enumerate(cfg.optim.stages):
        names = [("modes" if n_modes else "ops") if g == "shape" else g for g in group.split("+")]
        groups = [g for g in dict.fromkeys(names) if sizes[g]]
        if not iters or not groups:
            continue
        out.append(("+".join(groups), int(iters), sig[min(k, len(sig) - 1)]))
    return out



#: The gradient fit's presets, the one table (``jaxmesh segment/batch/cc --preset``, :func:`preset_config`,
#: :meth:`GradientConfig.fast`, :meth:`GradientConfig.with_operators`): each the options it sets over the
#: defaults.
#:
#: - ``"default"``: the defaults.
#: - ``"fast"``: for inits within about 10 px and 6 degrees: a local pose grid (+-8 px, 3 angles, 2 scales
#:   instead of +-16 px, 5 angles, 4 scales) without axial stretches, half the iterations and a looser
#:   tolerance. The pose grid is most of the default's time; ``experiments/speed_accuracy.py`` measures it.
#: - ``"operators"``: the full schedule: the shape (the modes, or without a model the operators), then the
#:   shape and the operator amplitudes together, with a tighter tolerance.
PRESETS = {
    "default": {},
    "fast": dict(shift=8.0, angles=(-5.0, 0.0, 5.0), scales=(0.95, 1.05), stages=(("shape", 15),), energy_rtol=3e-3,
                 stretches=(1.0,)),
    "operators": dict(stages=(("shape", 40), ("shape+ops", 30)), energy_rtol=3e-4),
}


def preset_config(preset: str = "default", **overrides) -> GradientConfig:
    """The :class:`GradientConfig` of preset ``preset`` (:data:`PRESETS`), with single options overridden."""
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is unknown; choose one of {sorted(PRESETS)}")
    return GradientConfig.of(**{**PRESETS[preset], **overrides})

def stalled(e, e_old, k, rtol):
    """The early-stop rule of every gradient stage (Adam and L-BFGS): after at least 5 iterations, the
    energy changed by at most ``rtol * max(|E|, 1)`` over the last 5."""
    return (k >= 5) & (jnp.abs(e - e_old) <= rtol * jnp.maximum(jnp.abs(e), 1.0))


def stage_learning_rates(theta, cfg, group):
    """Adam step sizes of a stage: the configured ones for the groups it names, 0 for the others."""
    active = set(group.split("+"))
    dt = theta["pose"].dtype
    pose_lr = jnp.array([cfg.optim.lr_pose, cfg.optim.lr_pose, 0.02 * cfg.optim.lr_pose, 0.02 * cfg.optim.lr_pose], dt)
    return {
        "pose": pose_lr * ("pose" in active),
        "modes": jnp.full_like(theta["modes"], cfg.optim.lr_modes * ("modes" in active)),
        "ops": jnp.full_like(theta["ops"], cfg.optim.lr_ops * ("ops" in active)),
    }


def stage_runner(cfg, specs, *, batched=False):
    """A pure function running up to ``iters`` Adam steps with an early stop (one ``lax.while_loop``).

    ``iters`` is a traced argument, so every stage of a fit (and every stage
    length) shares one compiled program; a stage that converges stops there.
    With ``batched`` every input has a leading batch axis (``lr`` and ``iters``
    excepted): ``"vmap"`` vectorises the whole run over the batch, ``True`` runs
    it for one image after another inside the same compiled program
    (``lax.map``). The vmapped run once deadlocked intermittently on XLA's CPU
    runtime: two batched LAPACK calls at once waited on the same 2-thread pool;
    the equilibrium's dense solves now run one example at a time under vmap
    (:mod:`jaxmesh.equilibrium`), and every image's steps are masked once it
    has converged (the while loop runs until the last one stops).
    """
    energy = make_energy(cfg, specs)
    vg = jax.value_and_grad(energy, has_aux=True)
    adam = optax.scale_by_adam()

    def step_one(carry, prob, lr):
        theta, state, x_warm, hist, done, k = carry
        (e, (x, _)), g = vg(theta, prob, x_warm)
        upd, state_new = adam.update(g, state, theta)
        new = jax.tree_util.tree_map(lambda p, u, s: p - s * u, theta, upd, lr)
        new = {**new, "modes": jnp.clip(new["modes"], -cfg.model.bound, cfg.model.bound)}
        # early stop: hist[k % 5] holds E of 5 steps ago (the step that stops is not taken)
        done_new = done | stalled(e, hist[k % 5], k, cfg.optim.energy_rtol) | ~jnp.isfinite(e)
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
        e_final, (x, res) = energy(theta, prob, x_warm)
        return theta, x, e_final, k, res

    if batched == "vmap":
        return jax.vmap(run_one, in_axes=(0, 0, 0, None, None))
    if batched:
        return lambda theta, x_warm, prob, lr, iters: jax.lax.map(lambda a: run_one(*a, lr, iters),
                                                                  (theta, x_warm, prob))
    return run_one


_RUNNERS: dict = {}

def runner_settings(cfg) -> GradientConfig:
    """The part of a configuration the compiled stage runner depends on: its equilibrium, the priors' weights,
    the stop rule and the modes' bound, over the defaults elsewhere (the sigmas, the pose grid or the
    relaxation reach the runner only as traced inputs or not at all)."""
    return GradientConfig(equilibrium=cfg.equilibrium, model=ModelConfig(bound=cfg.model.bound),
                          optim=OptimConfig(prior_weight=cfg.optim.prior_weight, op_weight=cfg.optim.op_weight,
                                            energy_rtol=cfg.optim.energy_rtol))


def runner(cfg, specs, batched=False):
    """The compiled :func:`stage_runner` for a configuration: one program per distinct :func:`runner_settings`,
    operators and batch mode (configurations differing elsewhere share it), kept on disk by
    :class:`jaxmesh.cache.Program` so that a later process neither traces nor compiles it again."""
    settings = runner_settings(cfg)
    key = (settings, tuple(specs), batched)
    if key not in _RUNNERS:
        _RUNNERS[key] = functools.partial(_stage_program, settings=settings, specs=tuple(specs), batched=batched)
    return _RUNNERS[key]


@program(static_argnames=("settings", "specs", "batched"))
def _stage_program(theta, x_warm, prob, lr, iters, settings, specs, batched):
    """:func:`stage_runner` for the configuration ``settings`` (:func:`runner_settings`)."""
    return stage_runner(settings, specs, batched=batched)(theta, x_warm, prob, lr, iters)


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
                                                            cfg.optim.energy_rtol))):
            break
        hist.append(value)
    theta = {**frozen, **free}
    e, (x, res) = jax.jit(energy)(theta, prob, x_warm)
    return theta, x, e, n, res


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
        Boundary energy at ``pose0``.
    grid_poses : int
        Poses the grid evaluated.
    pose_stages : list of Stage
        The pose grid and the pose dynamics (:func:`jaxmesh.fitting.posing.find_pose`).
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
    pose_stages: list = dataclasses.field(default_factory=list)


def prepare(image, init_mask, cfg, *, model=None, init_mesh=None, dtype=None, per_edge=None) -> Prepared:
    """Numpy-side preparation of one image: starting mesh, polarity and pose grid, fields."""
    img, m = check_inputs(image, init_mask)
    if model is not None:  # the model's mean placed on the init (its mesh when given)
        base, shape = place_model(model, init_mesh if init_mesh is not None else m, levels=cfg.model.levels,
                                  modes=cfg.model.modes, dtype=dtype)
    elif init_mesh is not None:
        base, shape = init_mesh, None
    else:
        base, shape = mesh_from_mask(m, n_medial=cfg.model.n_medial, dtype=dtype), None
    per_edge = per_edge or samples_per_edge(base, cfg.energy.spacing)
    fields = FieldCache(cfg, img, m, base.x.dtype)
    c0 = jnp.mean(base.x, axis=0)
    best, q, energy, stages, base, c0 = find_pose(fields, cfg, base, c0, polarity_candidates(cfg, img, m),
                                                  per_edge=per_edge,
                                                  stretches=cfg.pose.stretches if shape is None else (1.0,))
    return Prepared(image=img, mask=m, base=base, shape=shape, fields=fields, c0=c0, polarity=best.polarity,
                    pose0=q, per_edge=per_edge, grid_energy=energy, grid_poses=best.evaluated, pose_stages=stages)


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
    return Problem(base=base, c0=prep.c0, term=term, shape=prep.shape, sqrt_lam=mode_scales(prep))


def mode_scales(prep: Prepared):
    """The active modes' standard deviations ``sqrt(lambda)`` (the unit of the mode weights); (0,) without a model."""
    dt_ = prep.base.x.dtype
    if prep.shape is None:
        return jnp.zeros((0,), dt_)
    return jnp.sqrt(jnp.asarray(prep.shape.eigenvalues, dt_))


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
    pixel_mm, cfg = cfg.pixel_mm, cfg.in_pixels()
    t0 = time.perf_counter()
    prep = prepare(image, init_mask, cfg, model=model, init_mesh=init_mesh, dtype=dtype)
    specs = cfg.active_operators(0 if prep.shape is None else prep.shape.n_modes)
    ctx = DeformContext(fields=prep.fields, polarity=prep.polarity, per_edge=prep.per_edge, energy=prep.grid_energy)
    fits = []  # (mesh, theta) of each fit_from

    def fit_from(base):
        """The gradient stages from the grid's pose on ``base`` (a starting shape at rest), then the relaxation."""
        p = dataclasses.replace(prep, base=base)
        theta = initial_theta(p, specs)
        x_warm = pose_transform(base.x, p.c0, theta["pose"])
        stages = []
        for group, iters, sigma in gradient_stages(cfg, int(theta["modes"].shape[0]), len(specs)):
            prob = make_problem(p, sigma)
            if cfg.optim.optimizer == "adam":
                lr = stage_learning_rates(theta, cfg, group)
                theta, x, e, n, res = runner(cfg, specs)(theta, x_warm, prob, lr, jnp.asarray(iters, jnp.int32))
            else:
                theta, x, e, n, res = lbfgs_stage(cfg, specs, iters, theta, x_warm, prob, group)
            x_warm = x
            stages.append(gradient_stage(cfg, group, sigma, n, e, res, x))
        mesh = fitted_mesh(theta, p, x_warm, specs, cfg)
        mesh, more = relax(mesh, cfg, ctx)
        stages += more
        fits.append((mesh, theta))
        return mesh, (stages[-1].energy if stages else prep.grid_energy), stages

    mesh, energy, stages = fit_from(prep.base)
    if prep.shape is None:  # the splenium refit (as the dynamic fit's; a model's span holds its own splenium)
        mesh, energy, more = refit_splenium(mesh, energy, prep.base, fit_from, cfg, ctx)
        stages += more
        mesh, energy, more = refit_genu(mesh, energy, prep.base, fit_from, cfg, ctx, splenium_stages=more)
        stages += more
    theta = next(t for m, t in fits if m is mesh)
    stages = list(prep.pose_stages) + stages
    seconds = time.perf_counter() - t0
    pose = np.asarray(theta["pose"], np.float64)
    info = SegmentInfo(method="gradient", polarity=prep.polarity,
                       pose=dict(translation=(float(pose[0]), float(pose[1])), angle=float(pose[2]),
                                 scale=float(np.exp(pose[3])), modes=np.asarray(theta["modes"]).tolist(),
                                 ops=np.asarray(theta["ops"]).tolist()),
                       stages=stages, seconds=seconds, energy=energy, init_mesh=prep.base,
                       pixel_mm=pixel_mm, warnings=stage_warnings(stages))
    return rasterize(mesh, prep.image.shape), mesh, info


def gradient_stage(cfg: GradientConfig, group, sigma, n, e, res, x) -> Stage:
    """The :class:`Stage` record of a gradient stage, with its equilibrium's residual; raises on a non-finite one."""
    ok = bool(jnp.all(jnp.isfinite(x))) and np.isfinite(float(e))
    if not ok:
        raise FloatingPointError(f"gradient fit: stage {group!r} produced a non-finite energy or shape; "
                                 "lower the learning rates (lr_*) or use equilibrium='bptt'")
    res = float(res)
    tol = cfg.equilibrium.newton_tol
    converged = res <= tol
    path = "Newton" if cfg.equilibrium.method == "implicit" else "eq. 4"
    status = "OK" if converged else (f"EQUILIBRIUM NOT CONVERGED ({path} residual {res:.3g} > {tol:.3g}; "
                                     "the gradient is approximate)")
    return Stage(name=group, sigma=float(sigma), steps=int(n), status=status, energy=float(e),
                 details=dict(equilibrium_residual=res, equilibrium_tol=tol, equilibrium_converged=converged))


def stage_warnings(stages) -> list[str]:
    """One line per stage whose equilibrium did not converge."""
    return [f"stage {s.name!r} (sigma {s.sigma:g}): {s.status}" for s in stages
            if s.details.get("equilibrium_converged") is False]


def fitted_mesh(theta, prep: Prepared, x, specs, cfg: GradientConfig):
    """The fitted shape: the rest lengths ``theta`` implies at the equilibrium positions ``x``, at rest.

    One compiled program (:func:`_rest_shape`): applied op by op, the operators cost about 0.1 s a fit."""
    mesh = _rest_shape(theta, prep.base, prep.c0, prep.shape, mode_scales(prep), x, specs=specs)
    return dataclasses.replace(mesh)  # the constructor's checks, once (finite, non-negative rest lengths)


@program(static_argnames=("specs",))
def _rest_shape(theta, base, c0, shape, sqrt_lam, x, specs):
    """:func:`posed_shape` (the image term aside, which it does not read) moved to ``x``, at rest."""
    mesh = posed_shape(theta, Problem(base=base, c0=c0, term=None, shape=shape, sqrt_lam=sqrt_lam), specs)
    return dataclasses.replace(mesh, x=x, v=jnp.zeros_like(x))
