"""Many gradient fits at once: :func:`fit_batch` runs each gradient stage over a whole batch in one compiled call."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import pose_transform
from ..meshing import rasterize
from .gradient import (
    GradientConfig,
    fitted_mesh,
    gradient_stages,
    initial_theta,
    make_problem,
    prepare,
    runner,
    stage_learning_rates,
)
from .relax import DeformContext, relax

__all__ = ["BATCH_MODES", "fit_batch"]

BATCH_MODES = ("map", "vmap")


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
        Each mesh after the closing relaxation (:func:`jaxmesh.fitting.relax.relax`), run per image.
    """
    cfg = GradientConfig.resolve(config, "gradient option", **options).in_pixels()
    if batch_mode not in BATCH_MODES:
        raise ValueError(f"batch_mode={batch_mode!r} is unknown; use one of {BATCH_MODES}")
    if len(images) != len(init_masks) or not len(images):
        raise ValueError(f"fit_batch needs as many init masks as images (got {len(images)} and {len(init_masks)})")
    shapes = {np.asarray(a).shape for a in images}
    if len(shapes) != 1:
        raise ValueError(f"fit_batch needs images of one shape; got {sorted(shapes)}")
    preps = []
    for k, (img, m) in enumerate(zip(images, init_masks)):
        first = preps[0].per_edge if preps else None
        preps.append(prepare(img, m, cfg, model=model, dtype=dtype, per_edge=first))
        if progress:
            progress(k + 1, len(images), "prepared")
    specs = cfg.active_operators(0 if preps[0].shape is None else preps[0].shape.n_modes)

    def stack(*leaves):  # on the host: one transfer per leaf, no per-shape compilation
        return jnp.asarray(np.stack([np.asarray(a) for a in leaves]))

    thetas = jax.tree_util.tree_map(stack, *[initial_theta(p, specs) for p in preps])
    x_warm = jnp.stack([pose_transform(p.base.x, p.c0, jnp.asarray(p.pose0, p.base.x.dtype)) for p in preps])
    run = runner(cfg, specs, batched="vmap" if batch_mode == "vmap" else True)
    stages = gradient_stages(cfg, int(thetas["modes"].shape[-1]), len(specs))
    for k, (group, iters, sigma) in enumerate(stages):
        probs = jax.tree_util.tree_map(stack, *[make_problem(p, sigma) for p in preps])
        lr = stage_learning_rates(jax.tree_util.tree_map(lambda a: a[0], thetas), cfg, group)
        thetas, x_warm, _, _, _ = run(thetas, x_warm, probs, lr, jnp.asarray(iters, jnp.int32))
        if progress:
            jax.block_until_ready(x_warm)
            progress(k + 1, len(stages), f"stage {group}")
    out = []
    for b, p in enumerate(preps):
        theta = jax.tree_util.tree_map(lambda a, b=b: a[b], thetas)
        mesh = fitted_mesh(theta, p, x_warm[b], specs, cfg)
        mesh, _ = relax(mesh, cfg, DeformContext(fields=p.fields, polarity=p.polarity, per_edge=p.per_edge,
                                                 energy=float("nan")))
        out.append((rasterize(mesh, p.image.shape), mesh))
    return out
