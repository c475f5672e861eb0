"""Segmentation by dynamics constrained by a statistical shape model (paper sec. 3.3-3.4).

:func:`segment_with_model` (``jm.segment(image, init, model=model)``) follows the
paper's schedule, reusing the stages of the dynamic fit (:mod:`jaxmesh.fitting.dynamic`):

1. **Placement.** The init mask is meshed with the model's template and the
   model's mean shape is placed on it by a least-squares similarity
   (:meth:`jaxmesh.ShapeModel.place`); its rest lengths are the mean's times the
   similarity's scale.
2. **Pose** (sec. 3.3): the pose grid and the pose dynamics of the dynamic fit,
   i.e. translation and rotation forces plus global-scale actuation, acting on
   the placed mean shape.
3. **Projected deformation** (sec. 3.4). Full mesh dynamics under the image
   forces; every ``project_every`` steps the current spring lengths are
   projected onto the active regional models (:func:`jaxmesh.shape.project`),
   the weights clipped to ``+-mode_bound sqrt(lambda)``, and the rest lengths set to
   that projection (:func:`jaxmesh.shape.rest_lengths`, the scale being
   the current medial length and the turn signs the current mesh's). One level
   of the hierarchy is active at a time (``model_levels``; by default level 0 only,
   the whole-axis models of S, B, TL and TR); a level's clipped deviation is
   then frozen into the offset of the next. Level 0 runs over the deformation sigmas
   (``config.energy.sigmas[1:]``, coarse to fine), finer levels at the finest sigma.
4. **Relaxation** under the image forces (the dynamic fit's relaxation rounds):
   rest lengths relaxed to the current lengths, springs softened, so the
   boundary can follow the image where the subject leaves the model's span.

Everything in the projected stage is one jitted ``lax.scan`` over the
projections, each running ``jm.simulate`` for ``project_every`` steps.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..meshing import mesh_from_mask
from ..shape import ShapeModel, clip_weights, load_model, mahalanobis, modelled_lengths, project, rest_lengths
from ..shape.modes import turn_signs
from ..simulate import simulate
from ..stability import Status
from .common import Stage, boundary_energy, check_inputs
from .dynamic import DynamicConfig, segment_dynamic
from .relax import DeformContext, run_guarded, settle

__all__ = ["RELAX_MODES", "ModelSchedule", "as_model", "projected_dynamics", "segment_with_model"]

RELAX_MODES = ("bounded", "settle", "creep")


@dataclasses.dataclass(frozen=True)
class ModelSchedule:
    """Options of the model-driven stage of :func:`segment_with_model`.

    Which modes are active, and their bound, are the fit's configuration
    (:class:`jaxmesh.DynamicConfig` ``model_levels``, ``model_modes``, ``mode_bound``), as for the
    gradient fit. The default is level 0 only (the whole-CC models of S, B, TL and TR): on the MNI
    x = 0 slice with the model of x = 1..6 mm, level 0 reached Dice 0.953-0.957 from 16 far inits,
    while levels ``(0, 1)`` reached 0.952-0.955 on 15 of them and 0.874 on one (its level-1 stage
    pulled the rostrum tip out); see ``results/pca/segment.md``.

    Attributes
    ----------
    project_every : int
        Simulation steps between projections (k).
    rounds : int
        Projections per stage (a stage: one level at one sigma). 4 (was 10): on every dev case and
        start of ``experiments/splits.py`` (and its thick and warp probes) 4 rounds scored the mean
        Dice of 10 within 0.0005 (the thick probe's worst fit 0.672 -> 0.947) at 0.83x the time;
        past 3-4 rounds the projections no longer move the fit (``splits.TUNED``).
    relax : str
        The closing relaxation under the image forces. ``"bounded"`` (default): the
        dynamics run to equilibrium (``config.dynamics.speed_tol``) with the last projected rest
        lengths at full stiffness, then the bounded creep rounds of every fit
        (:func:`jaxmesh.fitting.relax.relax`: rest lengths reset to the current lengths within a
        factor ``1 + config.relax.bound`` of the model's, springs softened by ``config.relax.ks``),
        so the boundary reaches edges outside the model's span while the bound keeps it near it;
        on dev (``experiments/splits.py``: MNI x = 0, 3, 6, phantoms 100..107, unperturbed, mirrored
        and warped) mean Dice 0.953 against 0.952 for ``"settle"``. ``"settle"``: the first part
        only (the shape stays within the model's span). ``"creep"``: the creep rounds only.
    """

    project_every: int = 40
    rounds: int = 4
    relax: str = "bounded"

    def __post_init__(self):
        if self.relax not in RELAX_MODES:
            raise ValueError(f"ModelSchedule relax={self.relax!r} is unknown; choose one of {RELAX_MODES}")
        for name in ("project_every", "rounds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"ModelSchedule {name}={v!r} must be a positive int")


def as_model(model) -> ShapeModel:
    """A :class:`ShapeModel` from a model or a model file path."""
    if isinstance(model, ShapeModel):
        return model
    if isinstance(model, (str, Path)):
        return load_model(model)
    raise ValueError(f"model={model!r} must be a jm.ShapeModel or the path of a model file (jaxmesh train)")


@functools.partial(jax.jit, static_argnames=("project_every", "rounds"))
def projected_dynamics(mesh, term, basis, dt, kv, bound, *, project_every, rounds):
    """Dynamics with periodic projection onto the active models (paper sec. 3.4), one jitted scan.

    Each round simulates ``project_every`` steps (eq. 1-4 with ``term`` and
    drag ``kv``), projects the current lengths on ``basis``, clips the weights
    to ``+-bound sqrt(lambda)`` and sets the rest lengths to
    ``rest_lengths(basis, w, log_scale, turn_signs(x))``.

    Returns
    -------
    mesh : Mesh
        At the end, with the last projected rest lengths.
    w : (rounds, K) float
        Clipped weights after each round.
    log_scale : (rounds,) float
    status : (rounds,) int
        :class:`jaxmesh.stability.Status` of each round's simulation.
    """
    m = basis.n_medial

    def body(mesh, _):
        out, info = simulate(mesh, dt=dt, steps=project_every, kv=kv, forces=(term,), return_info=True,
                             raise_on_nonfinite=False, check_stability=False)
        w, log_s = project(basis, out.lengths())
        w = clip_weights(basis, w, bound)
        rest = rest_lengths(basis, w, log_s, turn_signs(out.x, m))
        return dataclasses.replace(out, rest=rest), (w, log_s, info.status)

    mesh, (w, log_s, status) = jax.lax.scan(body, mesh, None, length=rounds)
    return mesh, w, log_s, status


def worst_status(codes) -> int:
    """The status of a run of several parts: the first caught failure (non-finite, diverged, energy
    gain), else the last part's (OK or CONVERGED)."""
    codes = np.asarray(codes).reshape(-1)
    bad = codes[np.isin(codes, (Status.NONFINITE, Status.DIVERGED, Status.ENERGY_GAIN))]
    return int(bad[0]) if bad.size else int(codes[-1])


def model_stage(model: ShapeModel, schedule: ModelSchedule, cfg: DynamicConfig, mesh, ctx: DeformContext):
    """The projected deformation (step 3) and the closing ``"settle"``; ``(mesh, energy, stages)``.

    Each projected stage runs under the fits' stability guard (:func:`jaxmesh.fitting.relax.run_guarded`,
    as :func:`jaxmesh.fitting.relax.settle`): dt at most 90% of the scene's bound, and rerun at half
    the dt when a round ends non-finite, diverged or with an energy gain; the stage's status is the run's.
    """
    dtype = mesh.x.dtype
    offset = model.mean_lengths
    energy, stages = ctx.energy, []
    sigmas = cfg.energy.stage_sigmas
    for i, level in enumerate(cfg.model.levels):
        if int(level) >= model.n_levels:
            raise ValueError(f"model level {level} does not exist; the model has levels 0..{model.n_levels - 1}")
        basis = model.basis(int(level), modes=cfg.model.modes, offset=offset, dtype=dtype)
        if basis.n_weights == 0:  # nothing to fit at this level (e.g. a tiny training set)
            continue
        w = basis.zeros()
        for sigma in sigmas if i == 0 else sigmas[-1:]:
            term = ctx.term(sigma, mesh)
            trace = {}

            def run(dt, start=mesh, term=term, basis=basis, trace=trace):
                out, ws, log_s, status = projected_dynamics(
                    start, term, basis, jnp.asarray(dt, dtype), jnp.asarray(cfg.dynamics.kv, dtype),
                    jnp.asarray(cfg.model.bound, dtype), project_every=schedule.project_every, rounds=schedule.rounds)
                trace.update(ws=ws, log_s=log_s)
                return out, worst_status(status), schedule.rounds * schedule.project_every

            mesh, dt, status, steps = run_guarded(run, mesh, term, cfg, name=f"model level {level}", sigma=sigma)
            w = trace["ws"][-1]
            energy = float(boundary_energy(term, mesh.x))
            lim = cfg.model.bound * np.sqrt(np.asarray(basis.lam))
            stages.append(Stage(
                name=f"model level {level}", sigma=float(sigma), steps=steps, status=status, energy=energy, dt=dt,
                details=dict(modes=int(basis.n_weights), mahalanobis=float(mahalanobis(basis, w)),
                             at_bound=int(np.sum(np.abs(np.asarray(w)) >= lim * 0.999)),
                             medial_length_px=float(np.exp(trace["log_s"][-1])))))
        offset = np.asarray(modelled_lengths(basis, w), np.float64)  # freeze this level's deviation
    if schedule.relax in ("settle", "bounded"):
        # under the image forces: the last projected rest lengths, dynamics to equilibrium
        sigma = sigmas[-1]
        mesh, st = settle(mesh, ctx.term(sigma, mesh), cfg, name="relax (model rest lengths)", sigma=float(sigma))
        stages.append(st)
        energy = st.energy
    return mesh, energy, stages


def segment_with_model(image, init_mask, model, config=None, *, schedule: ModelSchedule | None = None,
                       init_mesh=None, dtype=None, **options):
    """Segment with the paper's model-driven schedule (see the module docstring).

    Parameters
    ----------
    image : (H, W) array-like
    init_mask : (H, W) bool array-like
        Rough initial outline (location, size, rough shape).
    model : ShapeModel or path
        The statistical shape model (``jaxmesh train`` writes one).
    config : jm.DynamicConfig or None
        Image terms, sigmas, dt, kv, pose grid, relaxation and the active modes
        (``model_levels``, ``model_modes``, ``mode_bound``); ``**options`` override single
        fields. ``n_medial`` must be the model's (it is by default).
    schedule : ModelSchedule or None
    init_mesh : Mesh or None
        A mesh to place the model on instead of the init mask's mesh.
    dtype : floating dtype or None

    Returns
    -------
    mask, mesh, info
        As :func:`jaxmesh.segment`; ``info.method`` is ``"dynamic+model"``.
    """
    model = as_model(model)
    schedule = schedule if schedule is not None else ModelSchedule()
    cfg = config if config is not None else DynamicConfig.of(n_medial=model.n_medial)
    if "n_medial" in options and int(options["n_medial"]) != model.n_medial:
        raise ValueError(f"n_medial={options['n_medial']} does not match the shape model (n_medial="
                         f"{model.n_medial}); pass n_medial={model.n_medial} or retrain the model")
    cfg = DynamicConfig.resolve(cfg, "segment option", **options)
    if cfg.model.n_medial != model.n_medial:
        if config is not None and config.model.n_medial != model.n_medial:
            raise ValueError(f"n_medial={config.model.n_medial} (the config's) does not match the shape model "
                             f"(n_medial="
                             f"{model.n_medial}); use n_medial={model.n_medial} or retrain the model")
        cfg = cfg.replace(n_medial=model.n_medial)
    _, m = check_inputs(image, init_mask)
    if init_mesh is None:
        init_mesh = mesh_from_mask(m, **model.mesh_options(), dtype=dtype)
    if schedule.relax == "settle":
        cfg = cfg.replace(relax_ks=None)
    pixel_mm, cfg = cfg.pixel_mm, cfg.in_pixels()
    placed = model.place(init_mesh, dtype=dtype if dtype is not None else init_mesh.x.dtype)
    deform = functools.partial(model_stage, model, schedule, cfg)
    mask, mesh, info = segment_dynamic(image, m, cfg, init_mesh=placed.mesh, dtype=dtype, deform=deform,
                                       method="dynamic+model")
    info.pixel_mm = pixel_mm
    info.stages.insert(0, Stage(name="place model", sigma=float("nan"), steps=0, status="OK", energy=float("nan"),
                                details=dict(scale=placed.scale, angle=placed.angle, rms=placed.rms)))
    return mask, mesh, info
