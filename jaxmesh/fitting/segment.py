""":func:`segment`, the one entry point that knows every fitting method."""

from __future__ import annotations

import warnings

import numpy as np

from ..mesh import Mesh
from ..meshing import FALLBACK_WARNING, mask_geometry, mesh_from_mask
from .common import check_inputs, check_size
from .dynamic import DynamicConfig, segment_dynamic
from .gradient import fit_gradient
from .model_dynamic import as_model, segment_with_model
from .orientation import Orientation, check_side, infer_anterior, mirror_mesh
from .start import with_standard_thickness

__all__ = ["METHODS", "segment"]

METHODS = ("dynamic", "gradient")


def segment(image, init_mask, *, method: str = "dynamic", model=None, config=None, init_mesh: Mesh | None = None,
            dtype=None, anterior: str | None = None, **options):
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
        (:func:`jaxmesh.fitting.fit_gradient`; ``config`` is then a :class:`jaxmesh.GradientConfig`).
    model : jm.ShapeModel, path or None
        A statistical shape model (or its file). With ``method="dynamic"`` the fit follows
        the paper's model-driven schedule (:func:`jaxmesh.fitting.segment_with_model`); with
        ``"gradient"`` its modes are fitted. ``n_medial`` is the model's.
    config : DynamicConfig, GradientConfig or None
        All options; ``**options`` override single fields (e.g. ``k_ext=30``, ``pixel_mm=2.0``).
    init_mesh : Mesh or None
        A starting mesh to use as given instead of meshing ``init_mask`` (whose medial axis then gets
        the standard thickness, ``config.model.start_thickness``; :mod:`jaxmesh.fitting.start`).
    anterior : "right", "left" or None
        The side of the image the object's anterior end is on (for the CC: the genu). The fit
        runs in the canonical frame (anterior toward +col) and a ``"left"`` slice is mirrored
        into it and back. None infers it from the init mask
        (:func:`jaxmesh.fitting.orientation.infer_anterior`); ``info.orientation`` says which
        side and by which rule.

    Returns
    -------
    mask : (H, W) bool
        ``rasterize(mesh, image.shape)``.
    mesh : Mesh
        The fitted mesh, (row, col) pixels (on a mirrored slice: ``medial[0]`` still at the
        anterior tip and ``left`` on the same anatomical side, so its polygon runs the other way).
    info : SegmentInfo

    Raises
    ------
    ValueError
        For bad images (NaN pixels, wrong dimensions), masks of another shape,
        empty masks, or bad options.

    Warns
    -----
    UserWarning
        When the init mask's length at the pixel size the fit assumes (``pixel_mm``, 1 mm when not
        given) is far from a corpus callosum's (:func:`jaxmesh.fitting.common.check_size`): most
        often a 2 mm slice fitted without ``pixel_mm=2``. The text is also in ``info.warnings``.
        When the init mask has no elongated part, so that its medial axis is its principal axis
        (:func:`jaxmesh.mesh_from_mask`'s fallback): ``info.meshing_fallback`` is then True and the
        warning is in ``info.warnings``.
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r} is unknown; use method='dynamic' or 'gradient'")
    check_side(anterior)
    if model is not None:
        model = as_model(model)
    img, m = check_inputs(image, init_mask)
    size_warning = check_size(m, options.get("pixel_mm", config.pixel_mm if config is not None else None))
    if size_warning:
        warnings.warn(size_warning, UserWarning, stacklevel=2)
    n_medial = model.n_medial if model is not None else int(options.get(
        "n_medial", config.model.n_medial if config is not None else DynamicConfig().model.n_medial))
    mesh0 = mesh1 = None  # the init's mesh and (with a model) its mirror's: the fit reuses the one it fits
    fallback = None  # whether the init's medial axis is its principal axis (meshing's fallback), once known

    def meshed(a, **kw):
        nonlocal fallback
        out, minfo = mesh_from_mask(a, dtype=dtype, return_info=True, **kw)
        fallback = bool(fallback) or minfo.geometry.fallback
        return out

    if anterior is not None:
        orient = Orientation(anterior, "given")
    else:
        if init_mesh is None and model is None:
            mesh0 = meshed(m, n_medial=n_medial, start="max_col")
        elif init_mesh is None and model.mesh_options()["start"] == "max_col":  # as the model's placement meshes
            mesh0, mesh1 = (meshed(a, **model.mesh_options()) for a in (m, m[:, ::-1]))
        orient = infer_anterior(m, model=model, n_medial=n_medial, mesh=mesh0 if mesh0 is not None else init_mesh,
                                mirrored_mesh=mesh1)
    width = img.shape[1]
    given = init_mesh is not None
    if orient.mirrored:
        img, m = img[:, ::-1].copy(), m[:, ::-1].copy()
        init_mesh = mirror_mesh(init_mesh, width) if init_mesh is not None else mesh1
    elif init_mesh is None:
        init_mesh = mesh0
    thickness = options.get("start_thickness", config.model.start_thickness if config is not None else "standard")
    if not given and model is None and thickness == "standard":
        if init_mesh is None:
            init_mesh = meshed(m, n_medial=n_medial, start="max_col")
        init_mesh = with_standard_thickness(init_mesh)
    if fallback is None and not given:  # the fit meshes the init itself: the same mask, the same skeleton
        fallback = mask_geometry(m).fallback
    mask, mesh, info = _run(img, m, method, model, config, init_mesh, dtype, options)
    if orient.mirrored:
        mask = np.ascontiguousarray(mask[:, ::-1])
        mesh = mirror_mesh(mesh, width)
        if info.init_mesh is not None:
            info.init_mesh = mirror_mesh(info.init_mesh, width)
    info.orientation = orient
    info.meshing_fallback = bool(fallback)
    if fallback and FALLBACK_WARNING not in info.warnings:
        info.warnings = [FALLBACK_WARNING, *info.warnings]
    if size_warning:
        info.warnings = [size_warning, *info.warnings]
    return mask, mesh, info


def _run(image, mask, method, model, config, init_mesh, dtype, options):
    if method == "gradient":
        return fit_gradient(image, mask, model=model, config=config, init_mesh=init_mesh, dtype=dtype, **options)
    if model is not None:
        return segment_with_model(image, mask, model, config, init_mesh=init_mesh, dtype=dtype, **options)
    cfg = DynamicConfig.resolve(config, "segment option", **options)
    return segment_dynamic(image, mask, cfg, init_mesh=init_mesh, dtype=dtype)
