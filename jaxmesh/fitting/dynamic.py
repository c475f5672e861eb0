"""Segmentation by dynamics (paper sec. 2, 3.1 and 3.3): ``segment(..., method="dynamic")``.

The paper's physics end to end:

1. **Start.** The init mask is meshed (:func:`jaxmesh.mesh_from_mask`) and used
   as a rough location, length and axis only: by default its boundary gets the standard
   thickness (:mod:`jaxmesh.fitting.start`, ``start_thickness``), so that a start drawn too
   thin or too thick gives the fit of one drawn right.
2. **Pose search** (:func:`jaxmesh.fitting.posing.find_pose`). A coarse grid over
   translation, rotation and scale of the starting mesh keeps the pose with the lowest
   boundary energy at a wide smoothing (``grid_sigma``, 4 px at 1 mm/px), then a finer grid
   around it at the coarsest smoothing of the fit (``sigmas[0]``). Without a model the grid
   runs for each axial stretch of the starting mesh (``stretches``: its springs along the
   medial axis actuated, :func:`jaxmesh.fitting.posing.stretched`) and keeps the lowest energy.
   This gives the capture range for starts that are several px off, rotated or 10% too
   small; image forces alone reach only a few sigma.
3. **Pose dynamics** (sec. 3.3). The mesh moves as a rigid body under the net
   translation force and torque of the image forces (the rotation and
   translation forces of Fig. 10), and scales by global rest-length actuation
   (``r = S r_old``) driven by their net dilation. Generalised coordinates
   ``q = (t_row, t_col, angle, log S)``, masses ``sum m``, ``sum m |x - c|^2``,
   integrated with paper eq. 4 and damping.
4. **Deformation** (sec. 2, eq. 1-4). Full mesh dynamics, internal springs at the
   posed rest lengths plus image forces, with sigma running coarse to fine
   (``sigmas[1:]``), each stage until max |v| < ``speed_tol``.
5. **Relaxation.** Rest lengths are relaxed to the current lengths and the
   springs softened (``relax_ks``; the shear springs more, ``relax_shear_ks``, so
   the boundary can slide along the axis), so that the boundary can follow the image
   where the subject's shape differs from the init (thickness, arch height, a genu
   hook), while the bend and boundary springs keep it smooth and the bound
   (``relax_bound``) keeps it a CC: a weak or missing edge does not let it leak.
6. **Splenium refit** (:mod:`jaxmesh.fitting.splenium`). Steps 4-5 run again from the same
   pose on the start with its splenium, the bulbous posterior end, enlarged by spring
   actuation (paper eq. 6, ``splenium_scale``); the refit is kept when its boundary energy is
   lower and it folds no more cells: a splenium much thicker than the start's is reached, a
   CC whose splenium is not is left as step 5 fitted it.

The output mask is ``rasterize(fitted mesh)``: the model is the product.
The image force is the polarity-aware edge force by default
(:class:`jaxmesh.image.PolarityEdgeForce`); ``image_term="potential"`` uses paper
eq. 3 sampled along the boundary polygon and ``"nodes"`` eq. 3 at the nodes only.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..geometry import to_device
from ..meshing import mesh_from_mask, rasterize
from ..transforms import transform_mesh
from . import config as conf
from .common import (
    FieldCache,
    SegmentInfo,
    check_inputs,
    polarity_candidates,
    samples_per_edge,
)
from .config import DynamicsConfig, EndsConfig, EnergyConfig, ModelConfig, PoseConfig, RelaxConfig
from .posing import find_pose, pose_dynamics
from .relax import SETTLE_RETRIES, DeformContext, relax, settle
from .splenium import refit_genu, refit_splenium

__all__ = ["SETTLE_RETRIES", "DeformContext", "DynamicConfig", "pose_dynamics", "segment_dynamic", "settle"]


@conf.composed
class DynamicConfig:
    """Options of the dynamic segmentation (``segment(..., method="dynamic")``), composed of parts.

    Attributes
    ----------
    energy : EnergyConfig
        The image energy (smoothing schedule, image term, strengths, sample spacing).
    pose : PoseConfig
        The pose grid and the pose dynamics after it.
    dynamics : DynamicsConfig
        The guarded dynamics of the deformation stages.
    relax : RelaxConfig
        The closing relaxation (``relax=RelaxConfig(ks=None)`` turns it off).
    ends : EndsConfig
        The splenium (and genu) refit.
    model : ModelConfig
        The start's mesh and, with a shape model, its active modes
        (:func:`jaxmesh.fitting.segment_with_model`).
    pixel_mm : float or None
        Pixel size of the image, mm: the length options (:data:`jaxmesh.fitting.config.LENGTHS`) are then
        mm, converted once at the fit's entry (:meth:`in_pixels`). None: 1 mm/px.

    Every option also has a flat name (:data:`jaxmesh.fitting.config.OPTIONS`), as ``jm.segment`` takes
    it: ``DynamicConfig.of(relax_ks=0.5)`` is ``DynamicConfig(relax=RelaxConfig(ks=0.5))``.
    """

    energy: EnergyConfig = dataclasses.field(default_factory=EnergyConfig)
    pose: PoseConfig = dataclasses.field(default_factory=PoseConfig)
    dynamics: DynamicsConfig = dataclasses.field(default_factory=DynamicsConfig)
    relax: RelaxConfig = dataclasses.field(default_factory=RelaxConfig)
    ends: EndsConfig = dataclasses.field(default_factory=EndsConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    pixel_mm: float | None = None


#: A deformation stage: ``deform(mesh, ctx) -> (mesh, energy, stages)``.
Deform = Callable[[Any, DeformContext], tuple]


def deform_by_dynamics(mesh, cfg: DynamicConfig, ctx: DeformContext):
    """Step 4: full mesh dynamics at each deformation sigma, coarse to fine. Returns (mesh, energy, stages)."""
    stages, energy = [], ctx.energy
    for sigma in cfg.energy.stage_sigmas:
        mesh, st = settle(mesh, ctx.term(sigma, mesh), cfg, name="deform", sigma=sigma)
        stages.append(st)
        energy = st.energy
    return mesh, energy, stages


def segment_dynamic(image, init_mask, cfg: DynamicConfig, *, init_mesh=None, dtype=None, deform: Deform | None = None,
                    method: str = "dynamic"):
    """The dynamic fit (see the module docstring); ``deform`` replaces step 4 (the model-driven stage).

    Returns ``(mask, mesh, info)`` as :func:`jaxmesh.segment`.
    """
    pixel_mm, cfg = cfg.pixel_mm, cfg.in_pixels()
    img, m = check_inputs(image, init_mask)
    mesh0 = init_mesh if init_mesh is not None else mesh_from_mask(m, n_medial=cfg.model.n_medial, dtype=dtype)
    t0 = time.perf_counter()
    per_edge = samples_per_edge(mesh0, cfg.energy.spacing)
    dt_ = mesh0.x.dtype
    fields = FieldCache(cfg, img, m, dt_)
    x0 = mesh0.x
    c0 = to_device(np.mean(np.asarray(x0, np.float64), axis=0), dt_)

    # 2. pose search: a coarse grid (over both polarities unless given), then a fine one around the best,
    # 3. pose dynamics: translation and rotation forces plus global scale actuation
    # (axial stretches of the start only without a model: a model's stage fits its own rest lengths)
    best, q, energy, stages, start, c0 = find_pose(fields, cfg, mesh0, c0, polarity_candidates(cfg, img, m),
                                                   per_edge=per_edge,
                                                   stretches=cfg.pose.stretches if deform is None else (1.0,))
    ctx = DeformContext(fields=fields, polarity=best.polarity, per_edge=per_edge, energy=energy)

    def fit_from(shape):
        """Steps 4 (deformation, coarse to fine, or the replacement stage) and 5 (relaxation) from ``shape`` posed."""
        m_ = transform_mesh(shape, angle=float(q[2]), scale=float(np.exp(q[3])), translation=tuple(q[:2]),
                            center=tuple(np.asarray(c0)))
        m_, e_, st_ = deform(m_, ctx) if deform is not None else deform_by_dynamics(m_, cfg, ctx)
        m_, more_ = relax(m_, cfg, ctx)
        return m_, (more_[-1].energy if more_ else e_), st_ + more_

    mesh, energy, more = fit_from(start)
    stages += more
    # 6. the splenium refit: steps 4-5 again from the start with its splenium enlarged, kept if better
    mesh, energy, more = refit_splenium(mesh, energy, start, fit_from, cfg, ctx)
    stages += more
    mesh, energy, more = refit_genu(mesh, energy, start, fit_from, cfg, ctx, splenium_stages=more)
    stages += more
    mesh = dataclasses.replace(mesh, v=to_device(np.zeros(mesh.v.shape), mesh.v.dtype))
    seconds = time.perf_counter() - t0
    info = SegmentInfo(method=method, polarity=best.polarity,
                       pose=dict(translation=(float(q[0]), float(q[1])), angle=float(q[2]), scale=float(np.exp(q[3]))),
                       stages=stages, seconds=seconds, energy=energy, init_mesh=mesh0, pixel_mm=pixel_mm)
    return rasterize(mesh, img.shape), mesh, info
