"""The studio's live measures: one function, one call site (:func:`live_measures`).

Until the morphometry of ``jm.measure`` (area, perimeter, length, the 100-point
thickness profile, subdivisions) is on the main line, the studio computes three
simple measures straight from the mesh, cheap enough for every frame of a drag:

- **area**: the area of the mesh's boundary polygon (``mesh.boundary_polygon()``,
  the outline :func:`jaxmesh.rasterize` fills), by the shoelace formula;
- **medial length**: the length of the medial polyline ``x[medial]``;
- **thickness**: at each medial node k, ``|x_left[k] - x_medial[k]| +
  |x_right[k] - x_medial[k]|`` (the two thickness springs of paper Fig. 9);
  the mean over the medial nodes is ``thickness_mean``.

Lengths are in px, areas in px^2, and also in mm / mm^2 when the pixel size is
known. Swapping in ``jm.measure`` changes the body of :func:`live_measures` only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["live_measures"]


_ORDER: dict = {}


def _outline_order(mesh, med, left, right) -> np.ndarray:
    """Node indices of ``mesh.boundary_polygon()``, found once per topology by applying it to the node
    indices themselves: the outline keeps its one definition, and a frame of a drag makes no JAX call."""
    import jax.numpy as jnp

    key = (med.tobytes(), left.tobytes(), right.tobytes())
    if key not in _ORDER:
        if len(_ORDER) > 16:
            _ORDER.clear()
        n = int(mesh.x.shape[0])
        idx = jnp.arange(n).astype(mesh.x.dtype)
        probe = dataclasses.replace(mesh, x=jnp.stack([idx, idx], axis=1))
        _ORDER[key] = np.asarray(probe.boundary_polygon())[:, 0].round().astype(int)
    return _ORDER[key]


def live_measures(mesh, *, pixel_mm: float | None = None) -> dict:
    """Area, medial length and thickness of a ladder mesh (numpy, outside jit).

    Parameters
    ----------
    mesh : jm.Mesh
        One mesh with one left and one right node per medial node; positions
        ``(row, col)`` pixels.
    pixel_mm : float or None
        Pixel size in mm (square pixels); None reports pixels only.

    Returns
    -------
    dict
        ``area_px2``, ``medial_length_px``, ``thickness_mean_px``,
        ``thickness_px`` (M values, ``medial[0]`` to ``medial[-1]``), and with
        ``pixel_mm`` the same in mm (``area_mm2``, ``medial_length_mm``,
        ``thickness_mean_mm``, ``thickness_mm``) plus ``pixel_mm``. All finite.

    Raises
    ------
    ValueError
        If the mesh is not a ladder (unequal medial/left/right counts) or its
        positions hold NaN or inf.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> live_measures(jm.ribbon(n_medial=11, length=100.0, width=20.0))["medial_length_px"]  # doctest: +ELLIPSIS
    100.0...
    """
    x = np.asarray(mesh.x, np.float64)
    med, left, right = (np.asarray(a, int) for a in (mesh.medial, mesh.left, mesh.right))
    if not (med.shape == left.shape == right.shape):
        raise ValueError(f"live measures need a ladder mesh (one left and one right node per medial node); got "
                         f"{med.size} medial, {left.size} left, {right.size} right nodes")
    if not np.all(np.isfinite(x)):
        raise ValueError("the mesh positions hold NaN or inf; undo the last edit")
    poly = x[_outline_order(mesh, med, left, right)]
    r, c = poly[:, 0], poly[:, 1]
    area = 0.5 * abs(float(np.dot(r, np.roll(c, -1)) - np.dot(c, np.roll(r, -1))))
    length = float(np.sum(np.linalg.norm(np.diff(x[med], axis=0), axis=1)))
    thick = np.linalg.norm(x[left] - x[med], axis=1) + np.linalg.norm(x[right] - x[med], axis=1)
    out = {"area_px2": area, "medial_length_px": length, "thickness_mean_px": float(thick.mean()),
           "thickness_px": [float(t) for t in thick]}
    if pixel_mm is not None:
        s = float(pixel_mm)
        out.update(pixel_mm=s, area_mm2=area * s * s, medial_length_mm=length * s,
                   thickness_mean_mm=float(thick.mean()) * s, thickness_mm=[float(t) * s for t in thick])
    return out
