"""The fits' options, composed from small parts, and the one table of their flat names.

A fit's configuration is a frozen dataclass of parts, none inheriting from another and none of more than
15 fields: what the image energy is (:class:`EnergyConfig`), how the pose grid searches
(:class:`PoseConfig`), the guarded dynamics (:class:`DynamicsConfig`), the closing relaxation
(:class:`RelaxConfig`), the refits of the structure's ends (:class:`EndsConfig`) and the mesh and shape
model (:class:`ModelConfig`). :class:`jaxmesh.DynamicConfig` is those six and ``pixel_mm``;
:class:`jaxmesh.GradientConfig` adds its equilibrium (:class:`EquilibriumConfig`) and optimiser
(:class:`jaxmesh.fitting.OptimConfig`) parts.

Every option also has one flat name (:data:`OPTIONS`: ``relax_ks`` is ``relax.ks``, ``sigmas`` is
``energy.sigmas``), the name ``jm.segment(**options)``, the presets, the command line and the error
messages use::

    cfg = jm.DynamicConfig(relax=RelaxConfig(ks=0.5))        # by parts
    cfg = jm.DynamicConfig.of(relax_ks=0.5)                   # the same, by flat name
    cfg.replace(sigmas=(3.0, 1.0)).flat()["sigmas"]           # (3.0, 1.0)

Lengths follow the units contract (:data:`LENGTHS`, :func:`in_pixels`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

__all__ = ["IMAGE_TERMS", "LENGTHS", "MIN_SIGMA", "MIN_SPACING", "OPTIONS", "DynamicsConfig", "EndsConfig",
           "EnergyConfig", "EquilibriumConfig", "ModelConfig", "PoseConfig", "RelaxConfig", "check_pixel_mm",
           "check_positive", "coarse_grid_sigma", "composed", "flat", "in_pixels", "of", "replace", "resolve"]

IMAGE_TERMS = ("polarity", "potential", "nodes")

#: The smallest smoothing :func:`in_pixels` converts a sigma to, px.
MIN_SIGMA = 1.0

#: The smallest boundary-sample spacing :func:`in_pixels` converts ``spacing`` to, px.
MIN_SPACING = 0.5

#: The units contract: the options that are lengths (flat names), in mm when a fit is given ``pixel_mm``
#: (px at 1 mm/px otherwise, the pixel size they were tuned at), each with the least px value it is
#: converted to. The speeds that end a stage are mm (px) per time unit. Every other option is
#: dimensionless, a count or a time.
LENGTHS = {"sigmas": MIN_SIGMA, "grid_sigma": MIN_SIGMA, "shift": 0.0, "shift_step": 0.0, "spacing": MIN_SPACING,
           "speed_tol": 0.0, "bptt_tol": 0.0}


def check_positive(obj, *names, zero_ok=(), label=None):
    """ValueError unless each named field of ``obj`` is a positive finite number (or 0 for ``zero_ok``).
    The message names the option by its flat name (``label`` maps a field to it)."""
    label = label or {}
    for name in names:
        v = getattr(obj, name)
        if not (np.isfinite(v) and v > 0) and not (name in zero_ok and v == 0):
            raise ValueError(f"{label.get(name, name)}={v!r} must be a positive finite number")


def _int_at_least(v, least, name):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
        raise ValueError(f"{name}={v!r} must be an int >= {least}")


@dataclasses.dataclass(frozen=True)
class EnergyConfig:
    """The image energy every fit minimises.

    Attributes
    ----------
    sigmas : tuple of float
        Smoothing schedule, px (mm with ``pixel_mm``), coarse to fine: ``sigmas[0]`` for the pose search
        (and pose dynamics), the rest for the later stages. ``(3.5, 2.0, 1.0)``: at 3 px the pose
        dynamics could shrink a thin, curled subject's start onto part of it (tuned on dev,
        ``experiments/splits.py``).
    image_term : str
        ``"polarity"`` (default), ``"potential"`` (eq. 3 along the polygon) or ``"nodes"`` (eq. 3 at the nodes).
    polarity : float or None
        +1 bright object, -1 dark object; None estimates it from the init.
    k_ext : float
        Image force strength (on normalised images, so it means the same on any contrast, bit depth or size).
    k_reg : float
        Strength of the region term (:class:`jaxmesh.image.RegionForce`); 0 turns it off.
    spacing : float
        About one boundary sample every ``spacing`` px of arc length (mm with ``pixel_mm``; quantised per
        edge, :func:`jaxmesh.fitting.common.samples_per_edge`).
    """

    sigmas: tuple[float, ...] = (3.5, 2.0, 1.0)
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
        check_positive(self, "k_ext", "spacing", zero_ok=("k_ext",))

    @property
    def stage_sigmas(self) -> tuple[float, ...]:
        """The sigmas of the stages after the pose search (``sigmas[1:]``, or ``sigmas`` if there is one)."""
        return tuple(self.sigmas[1:]) or tuple(self.sigmas)


def _product(axes) -> np.ndarray:
    """Every combination of the values of four axes, the last varying fastest, (K, 4) float64."""
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes)).astype(np.float64)


@dataclasses.dataclass(frozen=True)
class PoseConfig:
    """The pose grid of the first stage of every fit.

    Attributes
    ----------
    shift, shift_step : float
        Translations in ``[-shift, shift]`` px every ``shift_step`` px (rows and columns; mm with ``pixel_mm``).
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
        (:func:`jaxmesh.fitting.posing.stretched`); the fit keeps the stretch and pose of lowest energy.
        Fits with a shape model use the mesh as given. ``(1.0,)``: no stretch.
    """

    shift: float = 16.0
    shift_step: float = 4.0
    angles: tuple[float, ...] = (-10.0, -5.0, 0.0, 5.0, 10.0)
    scales: tuple[float, ...] = (0.9, 1.0, 1.1, 1.25)
    pose_steps: int = 300
    grid_sigma: float | None = 4.0
    stretches: tuple[float, ...] = (1.0, 1.3)

    def __post_init__(self):
        check_positive(self, "shift_step")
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
class DynamicsConfig:
    """The guarded dynamics of a fit's settle and relaxation stages (:mod:`jaxmesh.fitting.relax`).

    Attributes
    ----------
    dt, kv, steps
        Time step (at most: each stage takes at most 90% of its scene's stability bound), drag, max steps
        per stage.
    integrator : str
        Integrator of the stages (``"euler"``, paper eq. 4, by default). ``kv`` may be 0 (no drag).
    speed_tol : float
        A stage has converged when the largest node speed falls below this, px (mm with ``pixel_mm``) per
        time unit.
    """

    dt: float = 0.1
    integrator: str = "euler"
    kv: float = 1.0
    steps: int = 150
    speed_tol: float = 0.02

    def __post_init__(self):
        check_positive(self, "dt", "kv", "speed_tol", zero_ok=("kv",))
        _int_at_least(self.steps, 1, "steps")


@dataclasses.dataclass(frozen=True)
class RelaxConfig:
    """The closing relaxation of every fit: bounded plastic creep (:func:`jaxmesh.fitting.relax.relax`).

    Attributes
    ----------
    ks : float or None
        Spring softening factor (flat name ``relax_ks``; None: no relaxation).
    shear_ks : float or None
        The shear springs' softening factor (``relax_shear_ks``; None: ``ks``). Softer shear springs let the
        boundary slide along the medial axis, so a thinner or more curled subject is reached while the
        bend, thickness and boundary springs keep the outline smooth. The dynamic fit's default is 0.1,
        the gradient fit's None (its stages already fit the shape; on dev 0.1 lowered its Dice
        0.9558 -> 0.9545).
    rounds : int
        Rounds (``relax_rounds``); each resets the rest lengths to the current lengths.
    bound : float or None
        Each reset keeps every rest length within a factor ``1 + bound`` of the rest lengths the
        relaxation started from (``relax_bound``); None: unbounded.
    k_reg : float or None
        Strength of the region term in the relaxation (``relax_k_reg``; None: the energy's ``k_reg``).
    """

    ks: float | None = 0.3
    shear_ks: float | None = 0.1
    rounds: int = 3
    bound: float | None = 0.3
    k_reg: float | None = None

    def __post_init__(self):
        for name in ("ks", "shear_ks"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and 0 < v <= 1):
                raise ValueError(f"relax_{name}={v!r} must be in (0, 1] or None")
        for name, none_means in (("bound", ""), ("k_reg", " (None: k_reg)")):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v >= 0):
                raise ValueError(f"relax_{name}={v!r} must be a finite number >= 0 or None{none_means}")
        _int_at_least(self.rounds, 0, "relax_rounds")


@dataclasses.dataclass(frozen=True)
class EndsConfig:
    """The refits of the structure's ends that close the fits without a shape model
    (:mod:`jaxmesh.fitting.splenium`).

    Attributes
    ----------
    splenium_scale : float or None
        Amplitude K of eq. 6 of the splenium refit (:func:`jaxmesh.fitting.splenium.refit_splenium`);
        None turns it off. 1.4 (tuned on dev: the thick-splenium probe and the dev split).
    genu_scale : float or None
        The same at the anterior end (:func:`jaxmesh.fitting.splenium.refit_genu`); None (default) turns it off.
    """

    splenium_scale: float | None = 1.4
    genu_scale: float | None = None

    def __post_init__(self):
        for name, end in (("splenium_scale", "splenium"), ("genu_scale", "genu")):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))
                                  or not (np.isfinite(v) and v > 0)):
                raise ValueError(f"{name}={v!r} must be a finite number > 0 (eq. 6's amplitude; > 1 enlarges) "
                                 f"or None (no {end} refit)")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The mesh of a fit's start, and the shape model's active modes when a model is given.

    Attributes
    ----------
    n_medial : int
        Medial nodes of the mesh built from the init mask (a model's own when a model is given).
    levels : tuple of int
        Levels of the shape model's hierarchy whose regional models are fitted (``model_levels``;
        0: one model per spring type over the whole axis).
    modes : "kept", "all" or int
        Modes per regional model (``model_modes``; see :meth:`jaxmesh.ShapeModel.basis`).
    bound : float
        Mode weights are kept within ``+-bound`` standard deviations (``mode_bound``).
    start_thickness : {"standard", "init"}
        The thickness of the start built from the init mask: ``"standard"`` (default) keeps the init's
        medial axis only, with the standard thickness profile (:mod:`jaxmesh.fitting.start`); ``"init"``
        keeps the init's own boundary. A given ``init_mesh`` and the fits with a model use their mesh as given.
    """

    n_medial: int = 30
    levels: tuple[int, ...] = (0,)
    modes: Any = "kept"
    bound: float = 3.0
    start_thickness: str = "standard"

    def __post_init__(self):
        if not (np.isfinite(self.bound) and self.bound >= 0):
            raise ValueError(f"mode_bound={self.bound!r} must be a finite number >= 0 (standard deviations)")
        if not self.levels or any(int(v) < 0 for v in self.levels):
            raise ValueError(f"model_levels={self.levels!r} must be a non-empty tuple of levels >= 0")
        if self.start_thickness not in ("standard", "init"):
            raise ValueError(f"start_thickness={self.start_thickness!r} must be 'standard' (the standard thickness "
                             "on the init's medial axis) or 'init' (the init's own boundary)")


@dataclasses.dataclass(frozen=True)
class EquilibriumConfig:
    """The static equilibrium inside the gradient fit's energy, and its gradient.

    Attributes
    ----------
    method : str
        ``"implicit"`` (Newton + implicit gradient; flat name ``equilibrium``) or ``"bptt"`` (eq. 4 +
        backprop through the scan, the reference).
    eps : float
        Tether stiffness of the equilibrium.
    newton_iters : int
        Most Newton iterations per solve (warm-started from the previous one).
    newton_tol : float
        The tolerance on the force residual (:func:`jaxmesh.equilibrium.force_residual`, force units):
        Newton stops there, and a stage of either path whose final residual is above it is reported as
        not converged (its status and ``info.warnings``): the implicit gradient is exact only at the
        equilibrium.
    bptt_steps, bptt_dt, bptt_kv, bptt_tol
        The eq. 4 path: at most ``bptt_steps`` steps of ``bptt_dt`` with drag ``bptt_kv``, masked once the
        largest node speed is below ``bptt_tol`` (px, or mm with ``pixel_mm``, per time unit).
    """

    method: str = "implicit"
    eps: float = 0.05
    newton_iters: int = 8
    newton_tol: float = 1e-3
    bptt_steps: int = 400
    bptt_dt: float = 0.1
    bptt_kv: float = 1.0
    bptt_tol: float = 1e-3

    def __post_init__(self):
        if self.method not in ("implicit", "bptt"):
            raise ValueError(f"equilibrium={self.method!r} is unknown; use 'implicit' or 'bptt'")
        if isinstance(self.newton_iters, bool) or int(self.newton_iters) < 1:
            raise ValueError(f"newton_iters={self.newton_iters!r} must be an int >= 1")
        check_positive(self, "newton_tol", "bptt_tol")


#: Every option's flat name -> (part, field): the one table that ``jm.segment(**options)``, :func:`of`,
#: :func:`replace`, the presets, the command line's overrides and the error messages use. A configuration
#: has the options of the parts it has (the gradient fit's ``equilibrium`` and ``optim`` parts are its own).
OPTIONS = {
    **{n: ("energy", n) for n in ("sigmas", "image_term", "polarity", "k_ext", "k_reg", "spacing")},
    **{n: ("pose", n) for n in ("shift", "shift_step", "angles", "scales", "pose_steps", "grid_sigma", "stretches")},
    **{n: ("dynamics", n) for n in ("dt", "integrator", "kv", "steps", "speed_tol")},
    **{f"relax_{n}": ("relax", n) for n in ("ks", "shear_ks", "rounds", "bound", "k_reg")},
    **{n: ("ends", n) for n in ("splenium_scale", "genu_scale")},
    "n_medial": ("model", "n_medial"), "model_levels": ("model", "levels"), "model_modes": ("model", "modes"),
    "mode_bound": ("model", "bound"), "start_thickness": ("model", "start_thickness"),
    "equilibrium": ("equilibrium", "method"),
    **{n: ("equilibrium", n) for n in ("eps", "newton_iters", "newton_tol", "bptt_steps", "bptt_dt", "bptt_kv",
                                       "bptt_tol")},
    **{n: ("optim", n) for n in ("optimizer", "stages", "lr_pose", "lr_modes", "lr_ops", "operators",
                                 "prior_weight", "op_weight", "energy_rtol")},
}


def _fields(cfg_or_cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cfg_or_cls)}


def replace(cfg, what: str = "option", **options):
    """``cfg`` with options overridden, by flat name (:data:`OPTIONS`) or by part (``relax=RelaxConfig(...)``).

    A name the configuration does not have raises one ValueError that lists it and names the class.
    """
    own = _fields(cfg)

    def is_direct(n, v):  # a field of cfg itself; "equilibrium" is both a part and the flat name of its method
        return n in own and (n not in OPTIONS or dataclasses.is_dataclass(v))

    unknown = sorted(n for n, v in options.items()
                     if not is_direct(n, v) and not (n in OPTIONS and OPTIONS[n][0] in own))
    if unknown:
        raise ValueError(f"unknown {what}(s) {unknown}; see jm.{type(cfg).__name__} (its options: "
                         "jaxmesh.fitting.OPTIONS)")
    direct = {n: v for n, v in options.items() if is_direct(n, v)}
    parts: dict[str, dict] = {}
    for n, v in options.items():
        if not is_direct(n, v):
            part, field = OPTIONS[n]
            parts.setdefault(part, {})[field] = v
    for part, fields in parts.items():
        direct[part] = dataclasses.replace(direct.get(part, getattr(cfg, part)), **fields)
    return dataclasses.replace(cfg, **direct) if direct else cfg


def of(cls, **options):
    """``cls()`` with options overridden by flat name or by part (:func:`replace`)."""
    return replace(cls(), **options)


def resolve(cls, config=None, what: str = "option", **options):
    """``config`` (default ``cls()``) with options overridden (:func:`replace`)."""
    cfg = config if config is not None else cls()
    return replace(cfg, what, **options) if options else cfg


def flat(cfg) -> dict:
    """Every option of ``cfg`` by flat name (:data:`OPTIONS`), with ``pixel_mm``: a record's view."""
    own = _fields(cfg)
    out = {n: getattr(getattr(cfg, part), field) for n, (part, field) in OPTIONS.items() if part in own}
    return {**out, "pixel_mm": cfg.pixel_mm}


def coarse_grid_sigma(cfg) -> float:
    """The sigma the coarse pose grid runs at: ``pose.grid_sigma``, or ``energy.sigmas[0]`` if None."""
    return float(cfg.energy.sigmas[0] if cfg.pose.grid_sigma is None else cfg.pose.grid_sigma)


def in_pixels(cfg):
    """``cfg`` with its mm lengths in px of a ``pixel_mm`` image (and ``pixel_mm=None``).

    Every option of :data:`LENGTHS` that the configuration has is divided by ``pixel_mm`` (with the
    floor given there): the smoothing ``sigmas`` and ``grid_sigma``, the pose grid's ``shift`` and
    ``shift_step``, the boundary samples' ``spacing``, and the speeds that end a stage, ``speed_tol``
    and ``bptt_tol`` (mm per time unit). The one conversion of the units contract: the fits call it
    once, at their entry. Idempotent, and the identity for ``pixel_mm`` None or 1.
    """
    p = cfg.pixel_mm
    if p is None:
        return cfg
    if p == 1.0:
        return dataclasses.replace(cfg, pixel_mm=None)
    own, new = _fields(cfg), {}
    for name, floor in LENGTHS.items():
        part, field = OPTIONS[name]
        v = getattr(getattr(cfg, part), field) if part in own else None
        if v is None:
            continue
        new[name] = tuple(max(s / p, floor) for s in v) if isinstance(v, tuple) else max(v / p, floor)
    return replace(cfg, pixel_mm=None, **new)


def composed(cls):
    """Make ``cls``, a fit's configuration of parts plus ``pixel_mm``, a frozen dataclass with the option
    methods: ``of``, ``resolve`` (classmethods), ``replace``, ``flat``, ``in_pixels`` and the property
    ``coarse_grid_sigma`` (the functions of this module), and a check of ``pixel_mm``. A decorator, not a base
    class: no configuration inherits from another."""

    def __post_init__(self):
        check_pixel_mm(self.pixel_mm)

    cls.__post_init__ = __post_init__
    cls = dataclasses.dataclass(frozen=True)(cls)
    cls.of, cls.resolve = classmethod(of), classmethod(resolve)
    cls.replace, cls.flat, cls.in_pixels = replace, flat, in_pixels
    cls.coarse_grid_sigma = property(coarse_grid_sigma)
    return cls


def check_pixel_mm(pixel_mm) -> None:
    """ValueError unless ``pixel_mm`` is None or a positive finite pixel size, mm."""
    if pixel_mm is not None and not (np.isfinite(pixel_mm) and pixel_mm > 0):
        raise ValueError(f"pixel_mm={pixel_mm!r} must be a positive pixel size in mm, or None")
