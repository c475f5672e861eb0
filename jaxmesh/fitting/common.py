"""What every fitting method shares: input checks, the image-energy terms, the pose grid, the polarity
rule, the energies' tie tolerance, and the typed records a fit returns (the options are in :mod:`.config`).

A fit sees the image only through a boundary energy ``E(x)`` of the mesh's node positions: the
polarity-aware edge term (or paper eq. 3 along the polygon, or eq. 3 at the nodes) plus an optional
region term, at a smoothing ``sigma`` that runs coarse to fine (:class:`FieldCache` computes each
field once). Every method starts the same way (:func:`pose_search`): a grid over translation,
rotation and scale of the starting mesh at a wide sigma, for the polarity :func:`choose_polarity` picks.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..cache import program
from ..geometry import pose_transform, to_device
from ..image import as_image, binarize, estimate_polarity
from ..meshing.medial import principal_axis
from .fields import FieldCache, TermSum

__all__ = ["CC_LENGTH_MM", "ENERGY_RTOL", "GRID_PER_EDGE", "POLARITY_MARGIN", "FieldCache", "GridResult",
           "SegmentInfo", "Stage", "TermSum", "boundary_energy", "boundary_energy_fn", "check_inputs", "check_size",
           "choose_polarity", "grid_energies", "grid_search", "lower", "polarity_candidates", "pose_search",
           "samples_per_edge"]

#: The init-mask lengths, mm, outside which :func:`check_size` warns. An adult corpus callosum is about
#: 65-80 mm long from genu to splenium (a child's or an atrophied one shorter); the bounds are wide so that
#: only a wrong pixel size (e.g. a 2 mm slice fitted as 1 mm, half the length) trips them.
CC_LENGTH_MM = (40.0, 130.0)


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of a fit, as :attr:`SegmentInfo.stages` reports it.

    Attributes
    ----------
    name : str
        ``"pose grid"``, ``"pose dynamics"``, ``"deform"``, ``"relax"``, ``"pose+modes"``, ...
    sigma : float
        Smoothing of the image energy, px (NaN for stages without one).
    steps : int
        Time steps, iterations or grid poses the stage took.
    status : str
        ``"OK"``, ``"CONVERGED"``, or what went wrong and what was done about it.
    energy : float
        Boundary energy at the end of the stage.
    dt : float or None
        Time step used by a dynamic stage.
    details : dict
        Method-specific numbers (e.g. modes, Mahalanobis distance, equilibrium residual).
    """

    name: str
    sigma: float
    steps: int
    status: str
    energy: float
    dt: float | None = None
    details: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class SegmentInfo:
    """What :func:`jaxmesh.segment` reports besides the mask and mesh.

    Attributes
    ----------
    method : str
        ``"dynamic"``, ``"dynamic+model"`` or ``"gradient"``.
    polarity : float
    pose : dict
        ``translation`` (row, col) px, ``angle`` rad, ``scale`` found by the pose stages
        (the gradient fit adds ``modes`` and ``ops``).
    stages : list of Stage
    seconds : float
        Wall time of the fit (after meshing the init).
    energy : float
        Final boundary energy at the finest sigma.
    init_mesh : Mesh or None
        The starting mesh (the init's own, or the placed model).
    orientation : Orientation or None
        Which side the anterior end was taken to be on, and by which rule
        (:func:`jaxmesh.fitting.orientation.infer_anterior`).
    pixel_mm : float or None
        The pixel size the fit's lengths were converted with.
    warnings : list of str
        What the fit could not do as asked (e.g. an equilibrium that did not converge), and inputs it
        doubts (an init mask whose length at the assumed pixel size is not a CC's, :func:`check_size`;
        an init with no elongated part).
    meshing_fallback : bool
        The init mask had no elongated part, so its mesh's medial axis is its principal axis
        (:data:`jaxmesh.meshing.FALLBACK_WARNING`); False when an init mesh was given.
    """

    method: str
    polarity: float
    pose: dict
    stages: list
    seconds: float
    energy: float
    init_mesh: Any = None
    orientation: Any = None
    pixel_mm: float | None = None
    warnings: list = dataclasses.field(default_factory=list)
    meshing_fallback: bool = False


def check_inputs(image, init_mask):
    """``(image, mask)``: the image as (H, W) float64 and the init mask binarised, both checked.

    Raises a one-line ValueError for a mask of another shape, an empty mask, or a mask covering
    the whole image (and for every bad image, see :func:`jaxmesh.image.as_image`).
    """
    img = as_image(image)
    m = np.asarray(init_mask)
    if m.shape != img.shape:
        raise ValueError(f"init mask has shape {m.shape} but the image has shape {img.shape}; pass a mask of the "
                         "image's shape")
    m = binarize(m, name="init mask")
    if not m.any():
        raise ValueError("init mask is empty; draw a rough outline of the object")
    if m.all():
        raise ValueError("init mask covers the whole image; draw a rough outline of the object")
    return img, m


def check_size(mask, pixel_mm) -> str | None:
    """The warning when the init mask's length is far from a corpus callosum's at the pixel size the fit assumes.

    The fits' lengths (smoothing, pose shifts, spacing) are in mm and assume 1 mm pixels unless
    ``pixel_mm`` is given, so a 2 mm slice fitted without its pixel size fails (its CC looks half as
    long as it is). The length is the extent of the mask along its principal axis, times ``pixel_mm``
    (1 when None). Returns, outside :data:`CC_LENGTH_MM`, a one-line text that names the length and the
    fix (:func:`jaxmesh.segment` warns with it and adds it to ``info.warnings``), else None.
    """
    m = np.asarray(mask, bool)
    if m.sum() < 3:
        return None
    c, axis = principal_axis(m)
    along = (np.argwhere(m) - c) @ axis
    length_px = float(along.max() - along.min() + 1.0)
    mm = 1.0 if pixel_mm is None else float(pixel_mm)
    lo, hi = CC_LENGTH_MM
    if lo <= length_px * mm <= hi:
        return None
    assumed = "pixel_mm not given, so 1 mm pixels" if pixel_mm is None else f"pixel_mm={mm:g}"
    return (f"init mask is {length_px:.0f} px long, {length_px * mm:.0f} mm with {assumed}; a corpus callosum is "
            f"{lo:.0f}-{hi:.0f} mm long: pass the slice's pixel size (pixel_mm=..., --pixel-mm MM)")


def samples_per_edge(mesh, spacing):
    """Fixed boundary samples per polygon edge, quantised so that similar meshes share compiled programs."""
    poly = np.asarray(mesh.boundary_polygon(), np.float64)
    per = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1).mean() / float(spacing)
    for q in (1, 2, 3, 4, 6, 8, 12, 16):
        if q >= per:
            return q
    return 16


def boundary_energy_fn(term):
    """Scalar boundary energy ``E(x)`` of an image term, for (N, 2) positions.

    Polygon terms have an exact energy; for eq. 3 at nodes it is ``-k_ext sum P(x_i)``.
    """
    if hasattr(term, "energy"):
        return lambda x: term.energy(x.T)
    return lambda x: -term.k_ext * jnp.sum(term.field.value(x[term.nodes]))


@program
def boundary_energy(term, x):
    """The boundary energy of an image term at (N, 2) positions ``x`` (compiled; a scalar)."""
    return boundary_energy_fn(term)(x)


@program
def grid_energies(term, x0, c0, qs):
    """The boundary energy of ``x0`` moved by each pose ``q`` of ``qs`` (K, 4) about ``c0``, (K,)."""
    energy = boundary_energy_fn(term)
    return jax.vmap(lambda q: energy(pose_transform(x0, c0, q)))(qs)


#: The init's own contrast (:func:`jaxmesh.image.estimate_polarity`) decides the polarity unless the
#: opposite polarity's best grid energy is lower by more than this fraction of it. Near ties
#: happen where a dark band borders the bright object (the CC's lower edge is also the upper edge
#: of the dark band below it). Tuned on dev (every dev case and start of ``experiments/splits.py``,
#: with the dynamic fit's defaults): where the estimate was right the other polarity was never
#: lower (at best 0.8% higher), where it was wrong the other was at least 31% lower (MNI x = 6
#: mirrored, far start; 52-168% on the phantoms), so 0.15 lies in the middle of the gap. With
#: the region term at the old ``k_reg = 0.05`` the gap was 11.8-14.7%. Was 0.05 before the split.
POLARITY_MARGIN = 0.15


#: Two boundary energies closer than this fraction of their size (or of 1) are a tie in every choice a fit
#: makes between candidates (the stretch of the start, the pose dynamics against the grid's pose, an end's
#: refit against the fit): the candidate already held is kept. A boundary energy sums a few hundred
#: samples; in float32 (machine epsilon 1.2e-7) its rounding is a few 1e-6 of its size, so without a
#: tolerance a near-tie fell either way with the dtype or the order of the sums. The decisions of both fits
#: on the dev MNI slices x = 0, 3, 6 differed by 7e-4 to 0.28 of the energy, 70x the tolerance and more.
ENERGY_RTOL = 1e-5


def lower(a: float, b: float, rtol: float = ENERGY_RTOL) -> bool:
    """Whether energy ``a`` is lower than ``b`` by more than the tie tolerance (:data:`ENERGY_RTOL`)."""
    return bool(a < b - rtol * max(abs(a), abs(b), 1.0))


def choose_polarity(minima, order):
    """The polarity to fit, from the best grid energy of each candidate (see :data:`POLARITY_MARGIN`).

    ``order[0]`` is the estimate; another candidate wins only if its energy is lower by more than
    ``POLARITY_MARGIN * |E(estimate)|``.
    """
    best = order[0]
    for pol in order[1:]:
        if minima[pol] < minima[best] - POLARITY_MARGIN * abs(minima[best]):
            best = pol
    return best


def polarity_candidates(cfg, image, mask) -> list[float]:
    """The polarities the pose grid tries: the configured one, or the init's estimate and its opposite."""
    if cfg.energy.polarity is not None:
        return [float(cfg.energy.polarity)]
    guess = estimate_polarity(image, mask)
    return [guess, -guess]


@dataclasses.dataclass(frozen=True)
class GridResult:
    """The best pose of a grid: its energy, the polarity chosen, the pose ``q`` and the image term."""

    energy: float
    polarity: float
    pose: np.ndarray
    term: Any
    evaluated: int = 0


def grid_search(fields, sigma, mesh, c0, grid, polarities, per_edge) -> GridResult:
    """The lowest boundary energy over a pose grid, for the polarity :func:`choose_polarity` picks.

    ``polarities[0]`` is the estimate (the others are tried too). With ``image_term="polarity"``
    the energy (edge and region terms alike) is linear in the polarity, so ``E(-p) = -E(p)``: the
    second polarity costs no second pass over the grid."""
    grid = np.asarray(grid, mesh.x.dtype)
    grid_dev, linear, seen, terms = to_device(grid), fields.cfg.energy.image_term == "polarity", {}, {}
    for pol in polarities:
        terms[pol] = fields.terms(sigma, mesh, polarity=pol, per_edge=per_edge)
        if linear and -pol in seen:
            seen[pol] = -seen[-pol]
        else:
            seen[pol] = np.asarray(grid_energies(terms[pol], mesh.x, c0, grid_dev))
    pol = choose_polarity({p: float(e.min()) for p, e in seen.items()}, list(polarities))
    k = int(np.argmin(seen[pol]))
    return GridResult(float(seen[pol][k]), pol, np.asarray(grid[k]), terms[pol], len(grid) * len(polarities))


#: Boundary samples per polygon edge of the coarse pose grid. At its wide sigma (``grid_sigma``,
#: 4 px; 3 px when tuned) one sample per edge (edges of 3-4 px) resolves the field at half the cost
#: of the fits' two; the grid is most of a fit's time. Tuned on dev at 3 px (every case and start of
#: ``experiments/splits.py``): the same best pose as at two samples per edge on 114 of 116, the other
#: two one angle step apart (MNI x = 6, noise and blur, near start), which the fine grid and the pose
#: dynamics then refine.
GRID_PER_EDGE = 1


def pose_search(fields, cfg, mesh, c0, candidates, *, per_edge, refine: bool) -> GridResult:
    """The first stage of every fit: the coarse pose grid at ``cfg.pose.grid_sigma`` (``sigmas[0]`` if None)
    over the polarity candidates, sampled at :data:`GRID_PER_EDGE` per edge, then (``refine``) a finer
    grid around the best pose (which it includes) for the chosen polarity, at ``sigmas[0]`` and
    ``per_edge``. The result's term and energy are at ``sigmas[0]`` and ``per_edge``."""
    coarse = min(int(per_edge), GRID_PER_EDGE)
    sigma, grid_sigma = cfg.energy.sigmas[0], cfg.coarse_grid_sigma
    best = grid_search(fields, grid_sigma, mesh, c0, cfg.pose.coarse_grid(), candidates, coarse)
    term, energy = best.term, best.energy
    if coarse != per_edge or grid_sigma != sigma:  # the chosen pose's energy at the fits' own sigma and sampling
        term = fields.terms(sigma, mesh, polarity=best.polarity, per_edge=per_edge)
        energy = float(boundary_energy(term, pose_transform(mesh.x, c0, to_device(best.pose, mesh.x.dtype))))
    if not refine:
        return GridResult(energy, best.polarity, best.pose, term, best.evaluated)
    fine = cfg.pose.fine_grid(best.pose)
    energies = np.asarray(grid_energies(term, mesh.x, c0, to_device(fine, mesh.x.dtype)))
    k = int(np.argmin(energies))
    return GridResult(float(energies[k]), best.polarity, fine[k], term, best.evaluated + len(fine))
