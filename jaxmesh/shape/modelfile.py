"""Shape model files and training from mask files (``jaxmesh train``).

:func:`load_model` reads the versioned ``.npz`` file that :meth:`jaxmesh.ShapeModel.save` writes;
:func:`train_from_masks` meshes a folder's masks (paper sec. 4) and fits the model.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..io import read_mask
from ..meshing import mesh_from_mask
from .model import MODEL_FORMAT, MODEL_FORMAT_VERSION, ShapeModel
from .pca import RegionalModel

__all__ = ["load_model", "mask_files", "train_from_masks"]


def mask_files(folder) -> list[Path]:
    """The candidate training masks of a folder: every regular, non-hidden file, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"mask folder {str(folder)!r} does not exist or is not a folder; check the path")
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))


def train_from_masks(paths, *, n_medial: int, sampling: str = "uniform", start="max_col", strict: bool = False,
                     **fit_kw) -> ShapeModel:
    """Mesh each training mask (paper sec. 4) and fit a :class:`ShapeModel` (what ``jaxmesh train`` does).

    A mask that cannot be read, is empty, or fails to mesh (too small for
    ``n_medial``, no usable medial axis, ...) is **skipped and reported**: the
    others go on, and the model's ``training["skipped"]`` lists ``[file name,
    reason]`` for each (it is saved in the model file). With ``strict=True``
    the first bad mask is an error instead. At least 2 masks must mesh.

    Parameters
    ----------
    paths : sequence of path
        Mask files (any type :func:`jaxmesh.io.read_mask` reads; nonzero = object).
    n_medial, sampling, start
        Passed to :func:`jaxmesh.mesh_from_mask`.
    strict : bool
        Stop at the first bad mask (ValueError naming it).
    **fit_kw
        Passed to :meth:`ShapeModel.fit`.

    Returns
    -------
    ShapeModel
    """
    meshes, names, skipped = [], [], []
    for p in paths:
        p = Path(p)
        try:
            mask = read_mask(p)
            mesh = mesh_from_mask(mask, n_medial=n_medial, sampling=sampling, start=start, dtype=jnp.float64
                                  if jax.config.jax_enable_x64 else None)
        except (ValueError, OSError) as e:
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            if strict:
                raise ValueError(f"training mask {p.name!r} is bad: {reason}") from e
            skipped.append([p.name, reason])
            continue
        meshes.append(mesh)
        names.append(p.name)
    if len(meshes) < 2:
        detail = "; ".join(f"{n}: {r}" for n, r in skipped) or "no files"
        raise ValueError(f"only {len(meshes)} training mask(s) could be meshed with n_medial={n_medial} (a model "
                         f"needs at least 2, 4 or more recommended); skipped: {detail}")
    model = ShapeModel.fit(meshes, names=names, meshing=dict(sampling=sampling, start=start, n_medial=n_medial),
                           **fit_kw)
    model.training["skipped"] = skipped
    return model


def load_model(path) -> ShapeModel:
    """Read a shape model file written by :meth:`ShapeModel.save` (or ``jaxmesh train``).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If it is not a jaxmesh shape model, or of another format version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {str(path)!r} does not exist; check the path (jaxmesh train "
                                "--out writes it)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any reader failure means: not a model file
        raise ValueError(f"{str(path)!r} is not a jaxmesh shape model file ({type(e).__name__}); "
                         "pass the file written by jaxmesh train") from e
    try:
        head = json.loads(str(arrays["header"]))
    except (KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{str(path)!r} is not a jaxmesh shape model file (no header); "
                         "pass the file written by jaxmesh train") from e
    if not isinstance(head, dict) or head.get("format") != MODEL_FORMAT:
        raise ValueError(f"{str(path)!r} is not a jaxmesh shape model file (format {head.get('format')!r})")
    if head.get("version") != MODEL_FORMAT_VERSION:
        raise ValueError(f"model file {str(path)!r} has version {head.get('version')!r}; this jaxmesh reads "
                         f"version {MODEL_FORMAT_VERSION}; retrain it with jaxmesh train")
    try:
        models = {}
        for e in head["models"]:
            p = f"{e['kind']}.{e['loc']}.{e['scl']}."
            models[(e["kind"], int(e["loc"]), int(e["scl"]))] = RegionalModel(
                kind=e["kind"], loc=int(e["loc"]), scl=int(e["scl"]), level=int(e["level"]),
                mean=arrays[p + "mean"], eigenvalues=arrays[p + "eigenvalues"], modes=arrays[p + "modes"],
                explained=arrays[p + "explained"], total_variance=float(e["total_variance"]),
                region_variance=float(e["region_variance"]), n_keep=int(e["n_keep"]))
        model = ShapeModel(n_medial=head["n_medial"], mean_lengths=arrays["mean_lengths"],
                           mean_shape=arrays["mean_shape"], models=models, template=head["template"],
                           training=head["training"], keep=head["keep"], min_scale=head["min_scale"])
    except KeyError as e:
        raise ValueError(f"model file {str(path)!r} lacks {e.args[0]!r}; it is damaged, retrain it") from e
    m = model.n_medial
    if model.mean_lengths.shape != (4 * m - 3,) or model.mean_shape.shape != (3 * m, 2):
        raise ValueError(f"model file {str(path)!r} is inconsistent (n_medial={m}); retrain it")
    return model

