""":func:`segment`, the one entry point that knows every fitting method."""

from __future__ import annotations

from ..mesh import Mesh
from .dynamic import DynamicConfig, segment_dynamic
from .gradient import fit_gradient
from .model_dynamic import as_model, segment_with_model

__all__ = ["METHODS", "segment"]

METHODS = ("dynamic", "gradient")


def segment(image, init_mask, *, method: str = "dynamic", model=None, config=None, init_mesh: Mesh | None = None,
            dtype=None, **options):
    """Segment the object outlined roughly by ``init_mask`` in ``image``.

    Parameters
    ----------
    image : (H, W) array-like
        Grayscale (or RGB, converted) image of any numeric dtype.
    init_mask : (H, W) bool array-like
        A rough initial outline: location, size and shape only (it may be
        shifted several px, rotated several degrees, or 10% too small).
    method : str
        ``"dynamic"``: the physics of the paper (:mod:`jaxmesh.fitting.dynamic`);
        ``"gradient"``: autodiff of the boundary energy with optax
        (:func:`jaxmesh.fit_gradient`; ``config`` is then a :class:`jaxmesh.GradientConfig`).
    model : jm.ShapeModel, path or None
        A statistical shape model (or its file). With ``method="dynamic"`` the fit follows
        the paper's model-driven schedule (:func:`jaxmesh.segment_with_model`); with
        ``"gradient"`` its modes are fitted. ``n_medial`` is the model's.
    config : DynamicConfig, GradientConfig or None
        All options; ``**options`` override single fields (e.g. ``k_ext=30``).
    init_mesh : Mesh or None
        A starting mesh to use instead of meshing ``init_mask``.

    Returns
    -------
    mask : (H, W) bool
        ``rasterize(mesh, image.shape)``.
    mesh : Mesh
        The fitted mesh, (row, col) pixels.
    info : SegmentInfo

    Raises
    ------
    ValueError
        For bad images (NaN pixels, wrong dimensions), masks of another shape,
        empty masks, or bad options.
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r} is unknown; use method='dynamic' or 'gradient'")
    if model is not None:
        model = as_model(model)
    if method == "gradient":
        return fit_gradient(image, init_mask, model=model, config=config, init_mesh=init_mesh, dtype=dtype,
                            **options)
    if model is not None:
        return segment_with_model(image, init_mask, model, config, init_mesh=init_mesh, dtype=dtype, **options)
    cfg = DynamicConfig.resolve(config, "segment option", **options)
    return segment_dynamic(image, init_mask, cfg, init_mesh=init_mesh, dtype=dtype)
