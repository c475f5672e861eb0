"""Many gradient fits at once: :func:`fit_batch` runs each gradient stage over a whole batch in one compiled call,
images of different sizes grouped by the bucket their fields are padded to."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import pose_transform
from ..image import bucket_size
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

__all__ = ["BATCH_MODES", "bucket_of", "fit_batch"]

BATCH_MODES = ("map", "vmap")


def bucket_of(shape, bucket: int | None = None) -> tuple:
    """The padded field shape an image of ``shape`` (H, W) is fitted at (:func:`jaxmesh.image.bucket_size`)."""
    return tuple(bucket_size(n, bucket) for n in shape)


def fit_batch(images, init_masks, *, model=None, config: GradientConfig | None = None, dtype=None, progress=None,
              batch_mode: str = "map", **options):
    """Fit many images at once: the gradient fit over the batch in one compiled program per stage.

    The per-image preparation (meshing the init, pose grid, fields) runs in numpy first. Images
    of different sizes are grouped by the bucket their fields are padded to (:func:`bucket_of`,
    :func:`jaxmesh.image.bucket_size`; the padding changes no value or
    gradient), and each gradient stage is one compiled call over a whole group, in which every
    image stops on its own tolerance (its steps are masked once it has converged). The closing
    relaxation runs per image.

    Parameters
    ----------
    images, init_masks : sequences of (H, W) arrays
        One init mask per image, of the image's shape.
    progress : callable or None
        Called as ``progress(done, total, label)`` during the preparation and
        after each stage (e.g. to draw a progress bar).
    batch_mode : str
        ``"map"`` (default): one compiled program fits the images of a group one after the other
        (``lax.map``); ``"vmap"``: each stage vectorised over the group (``jax.vmap``; its dense
        linear solves run one example at a time, see :mod:`jaxmesh.equilibrium`). On the 2-core
        CPU the mapped stages were faster (a vectorised while loop runs until its slowest image
        has converged; ``experiments/batch_throughput.py``).

    Returns
    -------
    list of (mask, mesh) tuples, in input order
        Each mesh after the closing relaxation (:func:`jaxmesh.fitting.relax.relax`), run per image.
    """
    cfg = GradientConfig.resolve(config, "gradient option", **options).in_pixels()
    if batch_mode not in BATCH_MODES:
        raise ValueError(f"batch_mode={batch_mode!r} is unknown; use one of {BATCH_MODES}")
    if len(images) != len(init_masks) or not len(images):
        raise ValueError(f"fit_batch needs as many init masks as images (got {len(images)} and {len(init_masks)})")
    for k, (img, m) in enumerate(zip(images, init_masks)):
        if np.shape(img) != np.shape(m):
            raise ValueError(f"image {k} has shape {np.shape(img)} but its init mask {np.shape(m)}; pass one mask of "
                             "the image's shape per image")
    preps = []
    for k, (img, m) in enumerate(zip(images, init_masks)):
        first = preps[0].per_edge if preps else None
        preps.append(prepare(img, m, cfg, model=model, dtype=dtype, per_edge=first))
        if progress:
            progress(k + 1, len(images), "prepared")
    specs = cfg.active_operators(0 if preps[0].shape is None else preps[0].shape.n_modes)
    run = runner(cfg, specs, batched="vmap" if batch_mode == "vmap" else True)
    groups: dict = {}
    for k, img in enumerate(images):
        groups.setdefault(bucket_of(np.shape(img)), []).append(k)
    out = [None] * len(images)
    for members in groups.values():
        for b, (theta, x_warm) in zip(members, _fit_group([preps[k] for k in members], specs, cfg, run, progress)):
            p = preps[b]
            mesh = fitted_mesh(theta, p, x_warm, specs, cfg)
            mesh, _ = relax(mesh, cfg, DeformContext(fields=p.fields, polarity=p.polarity, per_edge=p.per_edge,
                                                     energy=float("nan")))
            out[b] = (rasterize(mesh, p.image.shape), mesh)
    return out


def _fit_group(preps, specs, cfg, run, progress):
    """The gradient stages over one bucket's prepared images; yields each image's ``(theta, x_warm)``."""

    def stack(*leaves):  # on the host: one transfer per leaf, no per-shape compilation
        return jnp.asarray(np.stack([np.asarray(a) for a in leaves]))

    thetas = jax.tree_util.tree_map(stack, *[initial_theta(p, specs) for p in preps])
    x_warm = jnp.stack([pose_transform(p.base.x, p.c0, jnp.asarray(p.pose0, p.base.x.dtype)) for p in preps])
    stages = gradient_stages(cfg, int(thetas["modes"].shape[-1]), len(specs))
    for k, (group, iters, sigma) in enumerate(stages):
        probs = jax.tree_util.tree_map(stack, *[make_problem(p, sigma) for p in preps])
        lr = stage_learning_rates(jax.tree_util.tree_map(lambda a: a[0], thetas), cfg, group)
        thetas, x_warm, _, _, _ = run(thetas, x_warm, probs, lr, jnp.asarray(iters, jnp.int32))
        if progress:
            jax.block_until_ready(x_warm)
            progress(k + 1, len(stages), f"stage {group}")
    for b in range(len(preps)):
        yield jax.tree_util.tree_map(lambda a, b=b: a[b], thetas), x_warm[b]
