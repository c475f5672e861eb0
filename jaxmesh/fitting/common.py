"""What every fitting method shares: options, input checks, the image-energy terms, the pose grid and
the polarity rule, and the typed records a fit returns.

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

__all__ = ["GRID_PER_EDGE", "IMAGE_TERMS", "MIN_SIGMA", "POLARITY_MARGIN", "DynamicsConfig", "FieldCache",
           "FitConfig", "GridResult", "ImageEnergyConfig", "Options", "PoseGridConfig", "SegmentInfo", "Stage",
           "TermSum", "boundary_energy", "boundary_energy_fn", "check_inputs", "check_size", "choose_polarity",
           "grid_energies", "grid_search", "polarity_candidates", "pose_search", "samples_per_edge"]

IMAGE_TERMS = ("polarity", "potential", "nodes")

#: The smallest smoothing :meth:`FitConfig.in_pixels` converts a sigma to, px.
MIN_SIGMA = 1.0

#: The smallest boundary-sample spacing :meth:`FitConfig.in_pixels` converts ``spacing`` to, px.
MIN_SPACING = 0.5

#: The units contract: the options that are lengths, in mm when a fit is given ``pixel_mm`` (px at 1 mm/px
#: otherwise, the pixel size they were tuned at), each with the least px value it is converted to. The speeds
#: that end a stage are mm (px) per time unit. Every other option is dimensionless, a count or a time.
LENGTHS = {"sigmas": MIN_SIGMA, "grid_sigma": MIN_SIGMA, "shift": 0.0, "shift_step": 0.0, "spacing": MIN_SPACING,
           "speed_tol": 0.0, "bptt_tol": 0.0}

#: The init-mask lengths, mm, outside which :func:`check_size` warns. An adult corpus callosum is about
#: 65-80 mm long from genu to splenium (a child's or an atrophied one shorter); the bounds are wide so that
#: only a wrong pixel size (e.g. a 2 mm slice fitted as 1 mm, half the length) trips them.
CC_LENGTH_MM = (40.0, 130.0)


@dataclasses.dataclass(frozen=True)
class Options:
    """Base of the fit configurations: one-line checks and single-field overrides (:meth:`resolve`)."""

    @classmethod
    def resolve(cls, config=None, what="option", **options):
        """``config`` (default ``cls()``) with single fields overridden by ``options``.

        An unknown name raises one ValueError that lists it and names the class.
        """
        cfg = config if config is not None else cls()
        if options:
            unknown = set(options) - {f.name for f in dataclasses.fields(cls)}
            if unknown:
                raise ValueError(f"unknown {what}(s) {sorted(unknown)}; see jm.{cls.__name__}")
            cfg = dataclasses.replace(cfg, **options)
        return cfg

    def check_positive(self, *names, zero_ok=()):
        """ValueError unless each named field is a positive finite number (or 0 for ``zero_ok``)."""
        for name in names:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0) and not (name in zero_ok and v == 0):
                raise ValueError(f"{name}={v!r} must be a positive finite number")


@dataclasses.dataclass(frozen=True)
class ImageEnergyConfig(Options):
    """The image energy every fit minimises.

    Attributes
    ----------
    sigmas : tuple of float
        Smoothing schedule, px, coarse to fine: ``sigmas[0]`` for the pose
        search (and pose dynamics), the rest for the later stages.
    image_term : str
        ``"polarity"`` (default), ``"potential"`` (eq. 3 along the polygon) or
        ``"nodes"`` (eq. 3 at the nodes).
    polarity : float or None
        +1 bright object, -1 dark object; None estimates it from the init.
    k_ext : float
        Image force strength (on normalised images, so it means the same on any
        contrast, bit depth or size).
    k_reg : float
        Strength of the region term (:class:`jaxmesh.image.RegionForce`); 0 turns it off.
    spacing : float
        About one boundary sample every ``spacing`` px of arc length (mm with ``pixel_mm``; quantised per
        edge, :func:`samples_per_edge`).
    """

    sigmas: tuple[float, ...] = (3.0, 2.0, 1.0)
    image_term: str = "polarity"
    polarity: float | None = None
    k_ext: float = 20.0
    k_reg: float = 0.2
    spacing: float = 2.0

    def __post_init__(self):
        if self.image_term not in IMAGE_TERMS:
            raise ValueError(f"image_term={self.image_term!r} is unknown; choose one of {IMAGE_TERMS}")
        if not self.sigmas or any(not (s > 0 and np.isfinite(s)) for s in self.sigmas):
            raise ValueError(f"sigmas={self.sigmas!r} must be a non-empty tuple of positive px values")
        self.check_positive("k_ext", "spacing", zero_ok=("k_ext",))

    @property
    def stage_sigmas(self) -> tuple[float, ...]:
        """The sigmas of the stages after the pose search (``sigmas[1:]``, or ``sigmas`` if there is one)."""
        return tuple(self.sigmas[1:]) or tuple(self.sigmas)


def _product(axes) -> np.ndarray:
    """Every combination of the values of four axes, the last varying fastest, (K, 4) float64."""
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes)).astype(np.float64)


@dataclasses.dataclass(frozen=True)
class PoseGridConfig(Options):
    """The pose grid of the first stage of every fit.

    Attributes
    ----------
    shift, shift_step : float
        Translations in ``[-shift, shift]`` px every ``shift_step`` px (rows and columns).
    angles : tuple of float
        Rotations, degrees.
    scales : tuple of float
        Scale factors.
    pose_steps : int
        Steps of pose dynamics after the grid (:func:`jaxmesh.fitting.posing.find_pose`; 0: none).
    grid_sigma : float or None
        Smoothing of the coarse grid, px (mm with ``pixel_mm``, as ``sigmas``): a wider capture range
        than ``sigmas[0]``, at which the finer grid around its best pose and the pose dynamics run.
        None: ``sigmas[0]``.
    stretches : tuple of float
        Axial stretches of the starting mesh the grid tries, each with its own grid
        (:func:`jaxmesh.fitting.posing.stretched`: the rest lengths of its springs along the medial
        axis times the factor, by spring actuation); the fit keeps the stretch and pose of lowest
        energy. Fits with a shape model use the mesh as given. ``(1.0,)``: no stretch.
    """

    shift: float = 16.0
    shift_step: float = 4.0
    angles: tuple[float, ...] = (-10.0, -5.0, 0.0, 5.0, 10.0)
    scales: tuple[float, ...] = (0.9, 1.0, 1.1, 1.25)
    pose_steps: int = 300
    grid_sigma: float | None = 4.0
    stretches: tuple[float, ...] = (1.0, 1.3)

    def __post_init__(self):
        self.check_positive("shift_step")
        if self.grid_sigma is not None and not (isinstance(self.grid_sigma, (int, float, np.number))
                                                and np.isfinite(self.grid_sigma) and self.grid_sigma > 0):
            raise ValueError(f"grid_sigma={self.grid_sigma!r} must be a positive px value, or None for sigmas[0]")
        if not (np.isfinite(self.shift) and self.shift >= 0):
            raise ValueError(f"shift={self.shift!r} must be a finite number >= 0 (px)")
        if not self.angles or not self.scales or any(not s > 0 for s in self.scales):
            raise ValueError(f"angles={self.angles!r} and scales={self.scales!r} must be non-empty, scales > 0")
        try:
            bad = not len(self.stretches) or any(not (np.isfinite(f) and f > 0) for f in map(float, self.stretches))
        except (TypeError, ValueError):
            bad = True
        if bad:
            raise ValueError(f"stretches={self.stretches!r} must be a non-empty tuple of factors > 0 (1.0: no stretch)")

    def coarse_grid(self) -> np.ndarray:
        """Every pose of the grid, (K, 4): ``(t_row, t_col, angle rad, log scale)``."""
        shifts = np.arange(-self.shift, self.shift + 1e-9, self.shift_step)
        angles, scales = np.asarray(self.angles, np.float64), np.asarray(self.scales, np.float64)
        return _product((shifts, shifts, np.deg2rad(angles), np.log(scales)))

    def fine_grid(self, q) -> np.ndarray:
        """A finer grid around pose ``q``: +-half a step in translation, angle and scale, (K, 4)."""
        half = self.shift_step / 2
        da = np.deg2rad(np.diff(self.angles).min() / 2) if len(self.angles) > 1 else 0.0
        ds = np.log(self.scales[1] / self.scales[0]) / 2 if len(self.scales) > 1 else 0.0
        steps = np.linspace(-half, half, 5)
        return np.asarray(q) + _product((steps, steps, np.array([-da, 0.0, da]), np.array([-ds, 0.0, ds])))


@dataclasses.dataclass(frozen=True)
class FitConfig(ImageEnergyConfig, PoseGridConfig):
    """Options of every fit: the mesh, the image energy (:class:`ImageEnergyConfig`), the pose grid
    (:class:`PoseGridConfig`) and the shape model's active modes when a model is given.

    Attributes
    ----------
    n_medial : int
        Medial nodes of the mesh built from the init mask (a model's own when a model is given).
    model_levels : tuple of int
        Levels of the shape model's hierarchy whose regional models are fitted
        (0: one model per spring type over the whole axis).
    model_modes : "kept", "all" or int
        Modes per regional model (see :meth:`jaxmesh.ShapeModel.basis`).
    mode_bound : float
        Mode weights are kept within ``+-mode_bound`` standard deviations
        (``|w| <= mode_bound sqrt(lambda)``).
    pixel_mm : float or None
        Pixel size of the image, mm. The length options (:data:`LENGTHS`: ``sigmas``, ``grid_sigma``,
        ``shift``, ``shift_step``, ``spacing``, ``speed_tol``, ``bptt_tol``) are in px at 1 mm/px, the
        pixel size they were tuned at; with ``pixel_mm`` they are read as mm and converted once, at the
        fit's entry (:meth:`in_pixels`), so a 2 mm slice is smoothed, sampled, searched and settled over
        the same anatomy as a 1 mm one. None: 1 mm/px.
    start_thickness : {"standard", "init"}
        The thickness of the start built from the init mask: ``"standard"`` (default) keeps the init's
        medial axis only, with the standard thickness profile (:mod:`jaxmesh.fitting.start`), so that
        the image decides the thickness; ``"init"`` keeps the init's own boundary. A given
        ``init_mesh`` and the fits with a shape model use their mesh as given.
    """

    n_medial: int = 30
    model_levels: tuple[int, ...] = (0,)
    model_modes: Any = "kept"
    mode_bound: float = 3.0
    pixel_mm: float | None = None
    start_thickness: str = "standard"

    def __post_init__(self):
        ImageEnergyConfig.__post_init__(self)
        PoseGridConfig.__post_init__(self)
        if not (np.isfinite(self.mode_bound) and self.mode_bound >= 0):
            raise ValueError(f"mode_bound={self.mode_bound!r} must be a finite number >= 0 (standard deviations)")
        if not self.model_levels or any(int(v) < 0 for v in self.model_levels):
            raise ValueError(f"model_levels={self.model_levels!r} must be a non-empty tuple of levels >= 0")
        if self.pixel_mm is not None and not (np.isfinite(self.pixel_mm) and self.pixel_mm > 0):
            raise ValueError(f"pixel_mm={self.pixel_mm!r} must be a positive pixel size in mm, or None")
        if self.start_thickness not in ("standard", "init"):
            raise ValueError(f"start_thickness={self.start_thickness!r} must be 'standard' (the standard thickness "
                             "on the init's medial axis) or 'init' (the init's own boundary)")

    @property
    def coarse_grid_sigma(self) -> float:
        """The sigma the coarse pose grid runs at: ``grid_sigma``, or ``sigmas[0]`` if None."""
        return float(self.sigmas[0] if self.grid_sigma is None else self.grid_sigma)

    def in_pixels(self):
        """This configuration with its mm lengths in px of a ``pixel_mm`` image (and ``pixel_mm=None``).

        Every option of :data:`LENGTHS` that the configuration has is divided by ``pixel_mm`` (with the
        floor given there): the smoothing ``sigmas`` and ``grid_sigma``, the pose grid's ``shift`` and
        ``shift_step``, the boundary samples' ``spacing``, and the speeds that end a stage, ``speed_tol``
        and ``bptt_tol`` (mm per time unit). The one conversion of the units contract: the fits call it
        once, at their entry. Idempotent, and the identity for ``pixel_mm`` None or 1.
        """
        p = self.pixel_mm
        if p is None:
            return self
        if p == 1.0:
            return dataclasses.replace(self, pixel_mm=None)
        names = {f.name for f in dataclasses.fields(self)}
        new = {}
        for name, floor in LENGTHS.items():
            v = getattr(self, name) if name in names else None
            if v is None:
                continue
            new[name] = tuple(max(s / p, floor) for s in v) if isinstance(v, tuple) else max(v / p, floor)
        return dataclasses.replace(self, pixel_mm=None, **new)



@dataclasses.dataclass(frozen=True)
class DynamicsConfig(Options):
    """The guarded dynamics of a fit's settle and relaxation stages (:mod:`jaxmesh.fitting.relax`).

    Attributes
    ----------
    dt, kv, steps
        Time step (at most: each stage takes at most 90% of its scene's stability bound), drag, max steps per stage.
    speed_tol : float
        A stage has converged when the largest node speed falls below this, px (mm with ``pixel_mm``) per
        time unit.
    integrator : str
        Integrator of the stages (``"euler"``, paper eq. 4, by default). ``kv`` may be 0 (no drag).
    relax_ks : float or None
        Spring softening factor of the closing relaxation (None: no relaxation).
    relax_shear_ks : float or None
        The shear springs' softening factor in the relaxation (None: ``relax_ks``). Softer shear springs
        let the boundary slide along the medial axis, so a thinner or more curled subject (a thin body,
        a genu hook) is reached while the bend, thickness and boundary springs keep the outline smooth.
    relax_rounds : int
        Relaxation rounds; each resets the rest lengths to the current lengths (plastic creep).
    relax_bound : float or None
        Each reset keeps every rest length within a factor ``1 + relax_bound`` of the rest lengths the
        relaxation started from (the fit's shape, or the shape model's); None: unbounded.
    relax_k_reg : float or None
        Strength of the region term in the closing relaxation (None: ``k_reg``, as in every other stage).
        A stronger pull fills a splenium far thicker than the start and leaks where the CC's edge is weak:
        on dev it helps the phantoms and costs the MNI slices (the measured trade is in
        ``experiments/splits.py``, ``TUNED``), so the default is None.
    splenium_scale : float or None
        Amplitude K of eq. 6 of the splenium refit that ends the fits without a shape model
        (:func:`jaxmesh.fitting.splenium.refit_splenium`); None turns it off. 1.4 (tuned on dev: the
        thick-splenium probe and the dev split, ``experiments/splits.py``, ``TUNED``).
    genu_scale : float or None
        The same at the anterior end (:func:`jaxmesh.fitting.splenium.refit_genu`, after the splenium
        refit); None turns it off.
    """

    dt: float = 0.1
    integrator: str = "euler"
    kv: float = 1.0
    steps: int = 150
    speed_tol: float = 0.02
    relax_ks: float | None = 0.3
    relax_shear_ks: float | None = 0.1
    relax_rounds: int = 3
    relax_bound: float | None = 0.3
    relax_k_reg: float | None = None
    splenium_scale: float | None = 1.4
    genu_scale: float | None = None

    def __post_init__(self):
        self.check_positive("dt", "kv", "speed_tol", zero_ok=("kv",))
        for name, end in (("splenium_scale", "splenium"), ("genu_scale", "genu")):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))
                                  or not (np.isfinite(v) and v > 0)):
                raise ValueError(f"{name}={v!r} must be a finite number > 0 (eq. 6's amplitude; > 1 enlarges) "
                                 f"or None (no {end} refit)")
        for name in ("relax_ks", "relax_shear_ks"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and 0 < v <= 1):
                raise ValueError(f"{name}={v!r} must be in (0, 1] or None")
        for name, none_means in (("relax_bound", ""), ("relax_k_reg", " (None: k_reg)")):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}={v!r} must be a finite number >= 0 or None{none_means}")
        for name in ("steps", "relax_rounds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (1 if name == "steps" else 0):
                raise ValueError(f"{name}={v!r} must be an int >= {1 if name == 'steps' else 0}")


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
    if cfg.polarity is not None:
        return [float(cfg.polarity)]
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
    grid_dev, linear, seen, terms = to_device(grid), fields.cfg.image_term == "polarity", {}, {}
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
    """The first stage of every fit: the coarse pose grid at ``cfg.grid_sigma`` (``sigmas[0]`` if None)
    over the polarity candidates, sampled at :data:`GRID_PER_EDGE` per edge, then (``refine``) a finer
    grid around the best pose (which it includes) for the chosen polarity, at ``sigmas[0]`` and
    ``per_edge``. The result's term and energy are at ``sigmas[0]`` and ``per_edge``."""
    coarse = min(int(per_edge), GRID_PER_EDGE)
    sigma, grid_sigma = cfg.sigmas[0], cfg.coarse_grid_sigma
    best = grid_search(fields, grid_sigma, mesh, c0, cfg.coarse_grid(), candidates, coarse)
    term, energy = best.term, best.energy
    if coarse != per_edge or grid_sigma != sigma:  # the chosen pose's energy at the fits' own sigma and sampling
        term = fields.terms(sigma, mesh, polarity=best.polarity, per_edge=per_edge)
        energy = float(boundary_energy(term, pose_transform(mesh.x, c0, to_device(best.pose, mesh.x.dtype))))
    if not refine:
        return GridResult(energy, best.polarity, best.pose, term, best.evaluated)
    fine = cfg.fine_grid(best.pose)
    energies = np.asarray(grid_energies(term, mesh.x, c0, to_device(fine, mesh.x.dtype)))
    k = int(np.argmin(energies))
    return GridResult(float(energies[k]), best.polarity, fine[k], term, best.evaluated + len(fine))
