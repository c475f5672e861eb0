"""Mesh files (versioned ``mesh.json``) and atomic file writing.

``mesh.json`` format, version 1 (a JSON object)::

    {
      "format": "jaxmesh.mesh",
      "version": 1,
      "coordinates": "(row, col) pixels",
      "x": [[row, col], ...],            # (N, 2) positions
      "v": [[vrow, vcol], ...],          # (N, 2) velocities
      "mass": [...],                     # (N,)
      "springs": [[i, j], ...],          # (S, 2) node indices
      "kind": [...],                     # (S,) SpringKind values (0 stretch, 1 bend, 2/3 thickness L/R,
                                         #       4 boundary, 5 shear)
      "kind_names": {"0": "STRETCH", ...},
      "rest": [...], "ks": [...], "kd": [...],   # (S,)
      "medial": [...], "left": [...], "right": [...],   # node indices along the medial axis
      "layout": null | {"type": "ladder", "n_medial": M, "kinds": [...]},
      "meta": {...}                      # free-form provenance (optional)
    }

Files are written atomically (a temporary file in the same folder, then
``os.replace``): a reader never sees a half-written file, and an existing file
is either kept or replaced whole.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .mesh import Ladder, Mesh, SpringKind

__all__ = ["MESH_FORMAT_VERSION", "atomic_write", "load_mesh", "mesh_to_dict", "save_mesh"]

MESH_FORMAT_VERSION = 1
_FORMAT = "jaxmesh.mesh"


@contextlib.contextmanager
def atomic_write(path, mode="wb"):
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    On any exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _check_finite(mesh: Mesh):
    for name in ("x", "v", "mass", "rest", "ks", "kd"):
        if not np.all(np.isfinite(np.asarray(getattr(mesh, name)))):
            raise ValueError(f"refusing to write a mesh whose '{name}' contains NaN or inf")


def mesh_to_dict(mesh: Mesh, meta: dict | None = None) -> dict:
    """The ``mesh.json`` object for ``mesh`` (see the module docstring)."""
    if mesh.x.ndim != 2:
        raise ValueError(f"mesh_to_dict takes one mesh, got x of shape {mesh.x.shape}")
    _check_finite(mesh)

    def f(a):
        return np.asarray(a, np.float64).tolist()

    def i(a):
        return np.asarray(a, np.int64).tolist()

    layout = None
    if mesh.layout is not None:
        layout = {"type": "ladder", "n_medial": mesh.layout.n_medial, "kinds": list(mesh.layout.kinds)}
    return {
        "format": _FORMAT,
        "version": MESH_FORMAT_VERSION,
        "coordinates": "(row, col) pixels",
        "x": f(mesh.x),
        "v": f(mesh.v),
        "mass": f(mesh.mass),
        "springs": i(mesh.springs),
        "kind": i(mesh.kind),
        "kind_names": {str(int(k)): k.name for k in SpringKind},
        "rest": f(mesh.rest),
        "ks": f(mesh.ks),
        "kd": f(mesh.kd),
        "medial": i(mesh.medial),
        "left": i(mesh.left),
        "right": i(mesh.right),
        "layout": layout,
        "meta": dict(meta or {}),
    }


def save_mesh(path, mesh: Mesh, *, meta: dict | None = None) -> Path:
    """Write ``mesh`` to ``path`` as versioned ``mesh.json``, atomically.

    Raises ValueError (and writes nothing) if the mesh holds NaN or inf.
    """
    text = json.dumps(mesh_to_dict(mesh, meta), indent=1)
    with atomic_write(path, "w") as fh:
        fh.write(text)
    return Path(path)


def load_mesh(path, *, dtype=None) -> Mesh:
    """Read a ``mesh.json`` file written by :func:`save_mesh`.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the file is not JSON, not a jaxmesh mesh, or of an unsupported version.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"mesh file {str(path)!r} does not exist; check the path")
    try:
        obj = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"mesh file {str(path)!r} is not valid JSON ({e}); pass a mesh.json from jaxmesh") from e
    if not isinstance(obj, dict) or obj.get("format") != _FORMAT:
        raise ValueError(f"{str(path)!r} is not a jaxmesh mesh file (missing format {_FORMAT!r})")
    if obj.get("version") != MESH_FORMAT_VERSION:
        raise ValueError(
            f"mesh file {str(path)!r} has version {obj.get('version')!r}; this jaxmesh reads version "
            f"{MESH_FORMAT_VERSION}; re-create it with this version of jaxmesh"
        )
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.zeros(()).dtype
    lay = obj.get("layout")
    layout = Ladder(lay["n_medial"], tuple(lay["kinds"])) if lay else None
    try:
        return Mesh(
            x=jnp.asarray(obj["x"], dtype).reshape(-1, 2),
            v=jnp.asarray(obj["v"], dtype).reshape(-1, 2),
            mass=jnp.asarray(obj["mass"], dtype),
            springs=jnp.asarray(obj["springs"], jnp.int32).reshape(-1, 2),
            rest=jnp.asarray(obj["rest"], dtype),
            ks=jnp.asarray(obj["ks"], dtype),
            kd=jnp.asarray(obj["kd"], dtype),
            kind=jnp.asarray(obj["kind"], jnp.int32),
            medial=jnp.asarray(obj["medial"], jnp.int32),
            left=jnp.asarray(obj["left"], jnp.int32),
            right=jnp.asarray(obj["right"], jnp.int32),
            layout=layout,
        )
    except KeyError as e:
        raise ValueError(f"mesh file {str(path)!r} lacks the field {e.args[0]!r}") from e
