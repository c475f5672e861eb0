"""Corpus callosum morphometry from the medial model: :func:`measure` and its result :class:`Measures`.

How it measures
---------------
The measures are taken on two curves: the **outline** (a closed polygon) and the
**medial axis** (a polyline from the anterior end to the posterior end).

- Given a **mask**, it is meshed first by :func:`jaxmesh.mesh_from_mask` (paper sec. 4):
  the outline is the mask's 0.5 iso-contour, and the axis is the meshing's medial path
  (the pruned skeleton, smoothed and sampled every 0.25 px), i.e. the curves the mesh
  is sampled from, at full resolution. Masks from any tool are measured the same way.
- Given a **mesh**, the outline is its boundary polygon (``medial[0]``, left nodes,
  ``medial[-1]``, right nodes reversed) and the axis is its chain of medial nodes.

The axis is then ended on the outline at both ends by one rule
(:mod:`jaxmesh.morphometry.axis`: cut where the arc distance from the end reaches two
inscribed radii, extended straight along its tangent to the outline), so that flat and
rounded ends are both measured to their true tip. Everything is computed in a
*canonical frame*: ``(x, y)`` in mm, ``x`` toward anterior (``+col`` when
``anterior="right"``, ``-col`` when ``"left"``) and ``y`` toward superior (``-row``:
jaxmesh slices are superior-up), with each pixel axis scaled by its own size. A mask
given with ``anterior="left"`` is mirrored before meshing, so that a mirrored image
measured with the mirrored ``anterior`` gives the same numbers exactly.

- ``area_mm2``, ``perimeter_mm``: of the outline polygon. ``circularity``:
  ``4 pi area / perimeter^2`` (1 for a disc).
- ``length_mm``: the arc length of the axis from tip to tip.
- ``thickness_mm``: 100 values, the k-th at arc length ``(k + 1/2) / 100`` of the axis
  from the anterior tip, by the method ``thickness`` (:mod:`jaxmesh.morphometry.thickness`;
  default ``"medial"``: the chord along the axis normal). ``thickness_mean_mm`` is
  their mean; ``thickness_max_mm`` is the largest value, and ``thickness_min_mm`` the
  smallest over the stations from 10 % to 90 % of the length (the profile falls to zero
  at both tips by construction, so the minimum over the whole profile would always be a
  tip); ``*_pos`` are the stations' positions, as fractions of the length.
- ``curvature_deg_per_mm``: the absolute net turning of the axis in degrees (the sum of
  the signed exterior angles of the polyline through its tips and its 100 stations),
  divided by its length. ``bending_angle_deg``: the angle
  between the chords of its first and last 10 %.
- ``subdivisions``: five areas per scheme (:mod:`jaxmesh.morphometry.subdivisions`).

A mesh that folds (its outline crosses itself, or its medial axis leaves the outline where
it is measured) has no well-defined inside there; it is then measured by its rasterized
mask (:func:`jaxmesh.rasterize`, the even-odd rule: the mask ``segment`` writes; its
largest piece), with a warning, and ``Measures.measured_on`` says so.

Masks: nonzero pixels are the object. A mask of more than one 4-connected component is
an error (which one is the corpus callosum is not ours to guess). Holes are filled, with
a warning: the measures describe the outer outline of a simply connected object (as
:func:`jaxmesh.mesh_from_mask` does), and ``Measures.holes_filled_px`` says how many
pixels were added.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
from scipy import ndimage as ndi

from ..mesh import Mesh
from ..meshing import mesh_from_mask, rasterize
from .axis import N_STATIONS, bending_angle, end_on_outline, stations, turning_angle
from .geometry import FoldError, arclength, insert_point, polygon_area, polygon_perimeter, smooth_closed
from .subdivisions import SCHEMES, subdivide
from .thickness import LAPLACE_STEP, THICKNESS_METHODS, laplace_thickness, medial_thickness

__all__ = ["ANTERIOR", "DEFAULT_N_MEDIAL", "MeasureGeometry", "Measures", "SCALAR_COLUMNS", "THICKNESS_COLUMNS",
           "measure"]

#: Accepted values of ``anterior``: the image direction the anterior end points to.
ANTERIOR = ("right", "left")
#: Medial nodes of the mesh made from a mask.
DEFAULT_N_MEDIAL = 30
#: Scalar columns of a cohort CSV, in order (:meth:`Measures.csv_row`).
SCALAR_COLUMNS = (
    "area_mm2", "perimeter_mm", "circularity", "length_mm", "thickness_mean_mm", "thickness_min_mm",
    "thickness_max_mm", "thickness_min_pos", "thickness_max_pos", "curvature_deg_per_mm", "bending_angle_deg",
) + tuple(f"{s}_{i}_mm2" for s in SCHEMES for i in range(1, 6))
#: Thickness columns of a cohort CSV (:meth:`Measures.thickness_row`), anterior first.
THICKNESS_COLUMNS = tuple(f"thickness_{k:03d}" for k in range(1, N_STATIONS + 1))
#: A mask's 0.5 iso-contour is resampled every CONTOUR_SPACING px and smoothed by a Gaussian of CONTOUR_SIGMA px.
CONTOUR_SPACING = 0.5
CONTOUR_SIGMA = 1.0
_MIN_WINDOW = (0.1, 0.9)


@dataclasses.dataclass(frozen=True)
class _Frame:
    """Canonical mm (x anterior, y superior) <-> input (row, col) px: x = sign (col - offset) sc, y = -row sr."""

    sr: float
    sc: float
    sign: float
    offset: float

    def to_mm(self, px):
        px = np.asarray(px, np.float64)
        return np.stack([self.sign * (px[..., 1] - self.offset) * self.sc, -px[..., 0] * self.sr], axis=-1)

    def to_px(self, mm):
        mm = np.asarray(mm, np.float64)
        return np.stack([-mm[..., 1] / self.sr, self.offset + self.sign * mm[..., 0] / self.sc], axis=-1)


@dataclasses.dataclass(frozen=True)
class MeasureGeometry:
    """What was measured, in the input's ``(row, col)`` pixels (for figures and checks).

    Attributes
    ----------
    outline : (P, 2) float
        The closed outline; ``outline[0]`` is the anterior tip and ``outline[tip]`` the posterior tip.
    tip : int
        Index of the posterior tip in ``outline``.
    axis : (Q, 2) float
        The medial axis, anterior tip first, ended on the outline.
    stations : (100, 2) float
        The thickness stations on the axis.
    chords : (100, 2, 2) float
        The medial-normal chord through each station (its two ends on the outline).
    streamlines : tuple of (L_k, 2) float arrays, or None
        The Laplace streamline through each station (``thickness="laplace"`` only).
    regions : dict of str -> tuple of 5 (K, 2) float arrays
        Each scheme's region polygons, anterior first.
    cuts : dict of str -> (4, 2, 2) float
        Each scheme's cut segments (rays for ``angular``).
    mask : (H, W) bool
        The measured mask (holes filled), or the mesh rasterized on ``shape``.
    labels : dict of str -> (H, W) uint8
        Each scheme's labels 1-5 (anterior = 1) on ``mask``, 0 outside.
    """

    outline: np.ndarray
    tip: int
    axis: np.ndarray
    stations: np.ndarray
    chords: np.ndarray
    streamlines: tuple | None
    regions: dict
    cuts: dict
    mask: np.ndarray
    labels: dict


@dataclasses.dataclass(frozen=True)
class Measures:
    """Corpus callosum measures of one mask or mesh (see the module docstring for how each is measured).

    Attributes
    ----------
    area_mm2, perimeter_mm, circularity, length_mm : float
    thickness_mm : (100,) float, mm
        Thickness at arc length ``(k + 1/2) / 100`` of ``length_mm`` from the anterior tip.
    thickness_mean_mm, thickness_min_mm, thickness_max_mm : float, mm
    thickness_min_pos, thickness_max_pos : float
        Positions of the min and max as fractions of the length from the anterior tip.
    curvature_deg_per_mm, bending_angle_deg : float
    subdivisions : dict of str -> (5,) float, mm^2
        ``witelson``, ``hofer_frahm``, ``angular``, ``equal_axis``; anterior first.
    pixel_mm : (float, float)
        Pixel size (row, col), mm.
    anterior : str
        ``"right"`` or ``"left"``.
    thickness_method : str
        ``"medial"`` or ``"laplace"``.
    holes_filled_px : int
        Pixels added by filling holes of a mask (0 for a mesh).
    measured_on : str
        ``"mask"``, ``"mesh"``, or ``"mask of the folded mesh"`` (see the module docstring).
    chords_repaired : int
        Medial chord halves measured to the nearest point of their side because the normal slipped past the inner
        corner of a tight bend (:func:`jaxmesh.morphometry.thickness.medial_thickness`).
    geometry : MeasureGeometry
    mesh : Mesh
        The mesh measured (the input, or the mesh made from the mask).
    """

    area_mm2: float
    perimeter_mm: float
    circularity: float
    length_mm: float
    thickness_mm: np.ndarray
    thickness_mean_mm: float
    thickness_min_mm: float
    thickness_max_mm: float
    thickness_min_pos: float
    thickness_max_pos: float
    curvature_deg_per_mm: float
    bending_angle_deg: float
    subdivisions: dict
    pixel_mm: tuple
    anterior: str
    thickness_method: str
    holes_filled_px: int
    chords_repaired: int
    measured_on: str
    geometry: MeasureGeometry = dataclasses.field(repr=False)
    mesh: object = dataclasses.field(repr=False)

    def to_dict(self, extra: dict | None = None) -> dict:
        """The ``measures.json`` object: exactly the keys of the file format, plus ``extra`` (e.g. ``cc``'s
        ``msp_brain_area_mm2``). Lists run anterior -> posterior; ``pixel_mm`` is one number when the pixels are
        square, else ``[row_mm, col_mm]``."""
        sr, sc = self.pixel_mm
        out = {
            "area_mm2": float(self.area_mm2),
            "perimeter_mm": float(self.perimeter_mm),
            "circularity": float(self.circularity),
            "length_mm": float(self.length_mm),
            "thickness_mm": [float(v) for v in self.thickness_mm],
            "thickness_mean_mm": float(self.thickness_mean_mm),
            "thickness_min_mm": float(self.thickness_min_mm),
            "thickness_max_mm": float(self.thickness_max_mm),
            "thickness_min_pos": float(self.thickness_min_pos),
            "thickness_max_pos": float(self.thickness_max_pos),
            "curvature_deg_per_mm": float(self.curvature_deg_per_mm),
            "bending_angle_deg": float(self.bending_angle_deg),
            "subdivisions": {s: [float(v) for v in self.subdivisions[s]] for s in SCHEMES},
            "pixel_mm": float(sr) if sr == sc else [float(sr), float(sc)],
            "anterior": self.anterior,
        }
        for k, v in (extra or {}).items():
            if k in out:
                raise ValueError(f"extra key {k!r} would overwrite a measure; pick another name")
            out[k] = v
        return out

    def csv_row(self) -> dict:
        """The scalar measures as ``{column: float}`` in the order of :data:`SCALAR_COLUMNS`."""
        row = {k: float(getattr(self, k)) for k in SCALAR_COLUMNS[:11]}
        for s in SCHEMES:
            for i, v in enumerate(self.subdivisions[s], start=1):
                row[f"{s}_{i}_mm2"] = float(v)
        return row

    def thickness_row(self) -> dict:
        """The profile as ``{thickness_001: float, ..., thickness_100: float}``, anterior first."""
        return {c: float(v) for c, v in zip(THICKNESS_COLUMNS, self.thickness_mm)}


def _pixel_size(pixel_mm):
    try:
        v = np.broadcast_to(np.asarray(pixel_mm, np.float64), (2,))
    except (TypeError, ValueError):
        raise ValueError(f"pixel_mm={pixel_mm!r} must be a positive number of mm, or a (row_mm, col_mm) pair; pass "
                         "the image's pixel size") from None
    if isinstance(pixel_mm, bool) or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"pixel_mm={pixel_mm!r} must be a positive number of mm, or a (row_mm, col_mm) pair; pass "
                         "the image's pixel size")
    return float(v[0]), float(v[1])


def _binary(mask):
    a = np.asarray(mask)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool) or np.iscomplexobj(a):
        raise ValueError(f"the mask has dtype {a.dtype}; pass a 2D boolean or numeric array (nonzero = object)")
    if a.ndim != 2:
        raise ValueError(f"the mask has shape {a.shape}; pass one 2D (rows, cols) slice")
    if np.issubdtype(a.dtype, np.inexact) and not np.all(np.isfinite(a)):
        raise ValueError("the mask contains NaN or inf; replace them (e.g. np.nan_to_num) before measuring")
    m = a != 0
    if not m.any():
        raise ValueError("the mask is empty (no nonzero pixel); pass a mask of the corpus callosum")
    lab, n = ndi.label(m)
    if n > 1:
        sizes = np.sort(np.bincount(lab.ravel())[1:])[::-1]
        raise ValueError(f"the mask has {n} connected components ({', '.join(str(int(s)) for s in sizes[:4])}"
                         f"{', ...' if n > 4 else ''} px); measure one object: keep the corpus callosum's component "
                         "(e.g. the largest: skimage.measure.label) and pass that")
    filled = ndi.binary_fill_holes(m)
    holes = int(filled.sum() - m.sum())
    if holes:
        n_holes = ndi.label(filled & ~m)[1]
        warnings.warn(f"the mask has {n_holes} hole(s) ({holes} px); they are filled: the measures describe its "
                      "outer outline", stacklevel=4)
    return filled, holes


def _simple_polygon_check(poly):
    """Raise if the closed polygon (P, 2) crosses itself (a folded mesh)."""
    from .geometry import line_crossings

    p = np.asarray(poly, np.float64)
    e = np.roll(p, -1, axis=0) - p
    lam = line_crossings(p, e, p)  # edge i's line against every edge j
    n = len(p)
    i, j = np.nonzero(np.isfinite(lam) & (lam > 1e-9) & (lam < 1.0 - 1e-9))
    adjacent = (np.abs(i - j) <= 1) | (np.abs(i - j) == n - 1)
    if np.any(~adjacent):
        k = int(np.nonzero(~adjacent)[0][0])
        raise FoldError(f"the mesh's outline crosses itself (boundary edges {int(i[k])} and {int(j[k])}); it folds: "
                         "refit, or measure its mask (rasterize(mesh, shape))")


def _from_mask(mask, anterior, sizes, n_medial):
    filled, holes = _binary(mask)
    flip = anterior == "left"
    canon = np.fliplr(filled) if flip else filled
    mesh, info = mesh_from_mask(canon, n_medial=n_medial, start="max_col", return_info=True)
    geom = info.geometry
    frame = _Frame(sizes[0], sizes[1], -1.0 if flip else 1.0, float(filled.shape[1] - 1) if flip else 0.0)
    plain = _Frame(sizes[0], sizes[1], 1.0, 0.0)  # the mirrored mask's pixels are already canonical
    contour = geom.contour[:-1] if np.allclose(geom.contour[0], geom.contour[-1]) else geom.contour
    outline = plain.to_mm(smooth_closed(contour, spacing=CONTOUR_SPACING, sigma=CONTOUR_SIGMA))
    axis = plain.to_mm(geom.medial_path)
    if flip:  # the mesh in the input's own pixels (a mirrored mesh would break the left-normal convention)
        mesh = mesh_from_mask(filled, n_medial=n_medial, start="min_col")
    return outline, axis, frame, filled, holes, mesh


def _from_mesh(mesh, anterior, sizes, shape):
    x = np.asarray(mesh.x, np.float64)
    if x.ndim != 2:
        raise ValueError(f"measure takes one mesh; got positions of shape {x.shape} (index the batch first)")
    if not np.all(np.isfinite(x)):
        raise ValueError("the mesh has NaN or inf positions; measure a finite mesh")
    med = np.asarray(mesh.medial)
    if len(med) < 2:
        raise ValueError(f"the mesh has {len(med)} medial node(s); it needs at least 2")
    frame = _Frame(sizes[0], sizes[1], -1.0 if anterior == "left" else 1.0, 0.0)
    poly = np.asarray(mesh.boundary_polygon(), np.float64)
    _simple_polygon_check(poly)
    outline = frame.to_mm(poly)
    axis = frame.to_mm(x[med])
    if axis[-1, 0] > axis[0, 0]:  # medial[-1] is the anterior end
        axis = axis[::-1].copy()
    if shape is None:
        shape = (int(np.ceil(poly[:, 0].max())) + 3, int(np.ceil(poly[:, 1].max())) + 3)
    mask = rasterize(mesh, shape)
    return outline, axis, frame, mask, 0, mesh


def _labels(subs, mask, frame):
    rr, cc = np.nonzero(mask)
    pts = frame.to_mm(np.stack([rr, cc], axis=1).astype(np.float64))
    out = {}
    for s, sub in subs.items():
        lab = np.zeros(mask.shape, np.uint8)
        lab[rr, cc] = sub.label(pts)
        out[s] = lab
    return out


def measure(mesh_or_mask, *, pixel_mm, anterior="right", thickness="medial", n_medial=DEFAULT_N_MEDIAL,
            laplace_step=LAPLACE_STEP, shape=None) -> Measures:
    """Measure a corpus callosum: area, perimeter, length, a 100-point thickness profile, curvature, subdivisions.

    See the module docstring for how each quantity is measured.

    Parameters
    ----------
    mesh_or_mask : Mesh or (H, W) array-like
        A :class:`jaxmesh.Mesh` (positions in (row, col) pixels), or a mask (nonzero = object) that is meshed first.
    pixel_mm : float or (float, float)
        Pixel size in mm, or ``(row_mm, col_mm)``.
    anterior : {"right", "left"}
        The image direction of the anterior end: ``"right"`` is ``+col`` (jaxmesh's slices), ``"left"`` is ``-col``.
        Superior is always up (``-row``).
    thickness : {"medial", "laplace"}
        The thickness method (:mod:`jaxmesh.morphometry.thickness`).
    n_medial : int
        Medial nodes of the mesh made from a mask (``Measures.mesh``; the measures themselves use the meshing's
        full-resolution outline and axis).
    laplace_step : float
        Grid spacing of the Laplace solve, in pixels.
    shape : (int, int) or None
        For a mesh: the (rows, cols) of ``geometry.mask`` and the label images (default: from 0 to just past the
        mesh's largest row and column).

    Returns
    -------
    Measures

    Raises
    ------
    ValueError
        For a bad ``pixel_mm``, ``anterior``, ``thickness`` or ``laplace_step``; an empty, non-2D, NaN or
        multi-component mask; or a mask too small for ``n_medial`` (see :func:`jaxmesh.mesh_from_mask`).

    Warns
    -----
    UserWarning
        When a mask's holes are filled, and when a folded mesh is measured by its mask.

    Examples
    --------
    >>> import numpy as np, jaxmesh as jm
    >>> from jaxmesh.morphometry import measure
    >>> rr, cc = np.mgrid[:100, :200]
    >>> bar = (rr >= 38) & (rr < 62) & (cc >= 20) & (cc < 180)             # 160 x 24 px
    >>> m = measure(bar, pixel_mm=0.25)                                    # 40 x 6 mm
    >>> round(m.length_mm, 1), round(m.thickness_mean_mm, 1), round(m.area_mm2)
    (40.0, 6.0, 240)
    """
    sizes = _pixel_size(pixel_mm)
    if anterior not in ANTERIOR:
        raise ValueError(f"anterior={anterior!r} must be 'right' (toward +col) or 'left' (toward -col)")
    if thickness not in THICKNESS_METHODS:
        raise ValueError(f"thickness={thickness!r} is unknown; choose one of {THICKNESS_METHODS}")
    if isinstance(laplace_step, bool) or not (np.isfinite(laplace_step) and laplace_step > 0):
        raise ValueError(f"laplace_step={laplace_step!r} must be a positive number of pixels (default {LAPLACE_STEP})")
    opts = dict(anterior=anterior, sizes=sizes, thickness=thickness, step=laplace_step)
    if not isinstance(mesh_or_mask, Mesh):
        return _measure(*_from_mask(mesh_or_mask, anterior, sizes, n_medial), measured_on="mask", **opts)
    try:
        return _measure(*_from_mesh(mesh_or_mask, anterior, sizes, shape), measured_on="mesh", **opts)
    except FoldError as e:
        warnings.warn(f"{e}; measuring its rasterized mask instead", stacklevel=2)
    x = np.asarray(mesh_or_mask.x, np.float64)
    if shape is None:
        shape = (int(np.ceil(x[:, 0].max())) + 3, int(np.ceil(x[:, 1].max())) + 3)
    mask = rasterize(mesh_or_mask, shape)
    lab, n = ndi.label(mask)
    if n > 1:  # a fold can pinch off a sliver: keep the largest piece
        mask = lab == int(np.argmax(np.bincount(lab.ravel())[1:])) + 1
    outline, axis, frame, mask, holes, _ = _from_mask(mask, anterior, sizes, n_medial)
    return _measure(outline, axis, frame, mask, holes, mesh_or_mask, measured_on="mask of the folded mesh", **opts)


def _measure(outline, axis, frame, mask, holes, mesh, *, measured_on, anterior, sizes, thickness, step):
    pix = min(sizes)
    axis = end_on_outline(axis, outline, pixel=pix)
    outline, ia = insert_point(outline, axis[0])
    outline = np.roll(outline, -ia, axis=0)
    outline, tip = insert_point(outline, axis[-1])
    if tip == 0:
        raise ValueError("the medial axis starts and ends at the same point; pass an elongated object")

    area = abs(polygon_area(outline))
    perimeter = polygon_perimeter(outline)
    length = float(arclength(axis)[-1])
    pts, _, nrm = stations(axis, pixel=pix)
    prof, chords, repaired = medial_thickness(pts, nrm, outline, tip)
    lines = None
    if thickness == "laplace":
        prof, lines = laplace_thickness(pts, outline, tip, step=step * pix)
    pos = (np.arange(N_STATIONS) + 0.5) / N_STATIONS
    window = np.nonzero((pos >= _MIN_WINDOW[0]) & (pos <= _MIN_WINDOW[1]))[0]
    kmin = int(window[np.argmin(prof[window])])
    kmax = int(np.argmax(prof))
    subs = {s: subdivide(outline, s) for s in SCHEMES}
    values = dict(
        area_mm2=area, perimeter_mm=perimeter, circularity=4.0 * np.pi * area / perimeter**2, length_mm=length,
        thickness_mean_mm=float(np.mean(prof)), thickness_min_mm=float(prof[kmin]),
        thickness_max_mm=float(prof[kmax]), thickness_min_pos=float(pos[kmin]), thickness_max_pos=float(pos[kmax]),
        curvature_deg_per_mm=float(np.degrees(abs(turning_angle(np.concatenate([axis[:1], pts, axis[-1:]])))) / length),
        bending_angle_deg=float(np.degrees(bending_angle(axis))),
    )
    bad = [k for k, v in values.items() if not np.isfinite(v)]
    if bad or not np.all(np.isfinite(prof)) or not all(np.all(np.isfinite(s.areas)) for s in subs.values()):
        raise ValueError(f"measuring gave non-finite values ({', '.join(bad) or 'thickness or subdivisions'}); "
                         "check the mask or mesh")
    geometry = MeasureGeometry(
        outline=frame.to_px(outline), tip=int(tip), axis=frame.to_px(axis), stations=frame.to_px(pts),
        chords=frame.to_px(chords), streamlines=None if lines is None else tuple(frame.to_px(q) for q in lines),
        regions={s: tuple(frame.to_px(r) for r in sub.regions) for s, sub in subs.items()},
        cuts={s: frame.to_px(sub.cuts) for s, sub in subs.items()},
        mask=np.asarray(mask, bool), labels=_labels(subs, mask, frame),
    )
    return Measures(
        **values, thickness_mm=np.asarray(prof, np.float64), subdivisions={s: subs[s].areas for s in SCHEMES},
        pixel_mm=sizes, anterior=anterior, thickness_method=thickness, holes_filled_px=int(holes),
        chords_repaired=int(repaired), measured_on=measured_on, geometry=geometry, mesh=mesh,
    )
