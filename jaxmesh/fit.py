"""Fitting a medial mesh to an image: segmentation by dynamics (paper sec. 2, 3.1 and 3.3).

:func:`segment` with ``method="dynamic"`` runs the paper's physics end to end:

1. **Start.** The init mask is meshed (:func:`jaxmesh.mesh_from_mask`) and used
   as a rough location, size and shape only.
2. **Pose search.** A coarse grid over translation, rotation and scale of the
   starting mesh keeps the pose with the lowest boundary energy at the coarsest
   smoothing (``sigmas[0]``). This gives the capture range for starts that are
   several px off, rotated or 10% too small; image forces alone reach only a
   few sigma.
3. **Pose dynamics** (sec. 3.3). The mesh moves as a rigid body under the net
   translation force and torque of the image forces (the rotation and
   translation forces of Fig. 10), and scales by global rest-length actuation
   (``r = S r_old``) driven by their net dilation. Generalised coordinates
   ``q = (t_row, t_col, angle, log S)``, masses ``sum m``, ``sum m |x - c|^2``,
   integrated with paper eq. 4 and damping.
4. **Deformation** (sec. 2, eq. 1-4). Full mesh dynamics, internal springs at the
   posed rest lengths plus image forces, with sigma running coarse to fine
   (``sigmas[1:]``), each stage until max |v| < ``tol``.
5. **Relaxation.** Rest lengths are relaxed to the current lengths and the
   springs softened (``relax_ks``), so that the boundary can follow the image
   where the subject's shape differs from the init (thickness, arch height),
   while the bend and shear springs keep it smooth: a weak or missing edge does
   not let it leak.

The output mask is ``rasterize(fitted mesh)``: the model is the product.
The image force is the polarity-aware edge force by default
(:class:`jaxmesh.image.PolarityEdgeForce`); ``image_term="potential"`` uses paper
eq. 3 sampled along the boundary polygon and ``"nodes"`` eq. 3 at the nodes only.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .forces import perp
from .image import (
    EdgeForce,
    PolarityEdgeForce,
    PolygonEdgeForce,
    RegionForce,
    _as_image,
    estimate_polarity,
    image_potential,
    intensity_field,
    region_field,
)
from .integrate import NonFiniteError, max_stable_dt, simulate
from .mesh import Mesh

__all__ = ["DynamicConfig", "ImageEnergyConfig", "SegmentInfo", "boundary_energy_fn", "segment", "transform_mask"]

IMAGE_TERMS = ("polarity", "potential", "nodes")


@dataclasses.dataclass(frozen=True)
class ImageEnergyConfig:
    """Options both fits share: the mesh, the image energy and the pose grid.

    Attributes
    ----------
    n_medial : int
        Medial nodes of the mesh built from the init mask.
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
    shift, shift_step : float
        Pose grid: translations in ``[-shift, shift]`` px every ``shift_step`` px.
    angles : tuple of float
        Pose grid rotations, degrees.
    scales : tuple of float
        Pose grid scale factors.
    spacing : float
        Boundary samples per px of arc length (about).
    """

    n_medial: int = 30
    sigmas: tuple[float, ...] = (3.0, 2.0, 1.0)
    image_term: str = "polarity"
    polarity: float | None = None
    k_ext: float = 20.0
    k_reg: float = 0.05
    shift: float = 16.0
    shift_step: float = 4.0
    angles: tuple[float, ...] = (-10.0, -5.0, 0.0, 5.0, 10.0)
    scales: tuple[float, ...] = (0.9, 1.0, 1.1, 1.25)
    spacing: float = 1.0

    def __post_init__(self):
        if self.image_term not in IMAGE_TERMS:
            raise ValueError(f"image_term={self.image_term!r} is unknown; choose one of {IMAGE_TERMS}")
        if not self.sigmas or any(not (s > 0 and np.isfinite(s)) for s in self.sigmas):
            raise ValueError(f"sigmas={self.sigmas!r} must be a non-empty tuple of positive px values")
        self._check_positive("k_ext", "shift_step", "spacing")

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

    def _check_positive(self, *names):
        for name in names:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0) and not (name in ("kv", "k_ext") and v == 0):
                raise ValueError(f"{name}={v!r} must be a positive finite number")


@dataclasses.dataclass(frozen=True)
class DynamicConfig(ImageEnergyConfig):
    """Options of the dynamic segmentation (``segment(..., method="dynamic")``).

    Attributes
    ----------
    n_medial, sigmas, image_term, polarity, k_ext, k_reg, shift, shift_step, angles, scales, spacing
        See :class:`ImageEnergyConfig`.
    dt, kv, steps, tol
        Time step (the largest used: each stage takes at most 90% of its
        scene's stability bound), drag, maximum steps per stage, and the
        convergence tolerance on max |v| (px per time unit).
    integrator : str
        Integrator of the deformation stages (``"euler"``, paper eq. 4, by default).
    pose_steps : int
        Steps of pose dynamics after the grid.
    relax_ks : float or None
        Spring softening factor of the relaxation stage (None: no relaxation).
    relax_rounds : int
        Relaxation rounds; each resets the rest lengths to the current lengths
        (plastic creep), so the shape can drift further from the init's.
    """

    dt: float = 0.1
    integrator: str = "euler"
    kv: float = 1.0
    steps: int = 400
    tol: float = 0.02
    pose_steps: int = 300
    relax_ks: float | None = 0.3
    relax_rounds: int = 3

    def __post_init__(self):
        super().__post_init__()
        self._check_positive("dt", "kv", "tol")
        if self.relax_ks is not None and not 0 < self.relax_ks <= 1:
            raise ValueError(f"relax_ks={self.relax_ks!r} must be in (0, 1] or None")


@dataclasses.dataclass
class SegmentInfo:
    """What :func:`segment` reports besides the mask and mesh.

    Attributes
    ----------
    method : str
    polarity : float
    pose : dict
        ``translation`` (row, col) px, ``angle`` rad, ``scale`` found by the pose stages.
    stages : list of dict
        Per stage: name, sigma, steps taken, status, energy.
    seconds : float
        Wall time of the fit (after meshing the init).
    energy : float
        Final boundary energy at the finest sigma.
    """

    method: str
    polarity: float
    pose: dict
    stages: list
    seconds: float
    energy: float
    init_mesh: Any = None


def _per_edge(mesh, spacing):
    """Fixed samples per polygon edge (quantised, so similar meshes share compiled programs)."""
    poly = np.asarray(mesh.boundary_polygon(), np.float64)
    per = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1).mean() / float(spacing)
    for q in (1, 2, 3, 4, 6, 8, 12, 16):
        if q >= per:
            return q
    return 16


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Sum:
    """Sum of force terms with energies (one term, one energy)."""

    terms: tuple

    def energy(self, x):
        return sum(t.energy(x) for t in self.terms)

    def __call__(self, x, v, t, mesh):
        return sum(term(x, v, t, mesh) for term in self.terms)


class _Fields:
    """Image fields of one segmentation, computed once per sigma (numpy, outside jit)."""

    def __init__(self, cfg, image, init_mask, dtype):
        self.cfg, self.image, self.init_mask, self.dtype = cfg, image, init_mask, dtype
        self._cache = {}

    def get(self, kind, sigma):
        key = (kind, float(sigma))
        if key not in self._cache:
            if kind == "intensity":
                f = intensity_field(self.image, sigma, dtype=self.dtype)
            elif kind == "potential":
                f = image_potential(self.image, sigma, dtype=self.dtype)
            else:
                f = region_field(self.image, sigma, self.init_mask, polarity=1.0, dtype=self.dtype)
            self._cache[key] = f
        return self._cache[key]

    def terms(self, sigma, mesh, *, polarity, per_edge):
        """The scene's image terms at ``sigma``: the edge term, plus the region term if ``k_reg > 0``."""
        cfg = self.cfg
        if cfg.image_term == "polarity":
            edge = PolarityEdgeForce.create(self.get("intensity", sigma), mesh, polarity=polarity, k_ext=cfg.k_ext,
                                            spacing=cfg.spacing, per_edge=per_edge)
        elif cfg.image_term == "potential":
            edge = PolygonEdgeForce.create(self.get("potential", sigma), mesh, k_ext=cfg.k_ext, spacing=cfg.spacing,
                                           per_edge=per_edge)
        else:
            edge = EdgeForce.create(self.get("potential", sigma), mesh, k_ext=cfg.k_ext)
        if not cfg.k_reg:
            return edge
        region = RegionForce.create(self.get("region", sigma), mesh, k_reg=cfg.k_reg * polarity,
                                    spacing=cfg.spacing, per_edge=per_edge)
        return _Sum((edge, region))


def boundary_energy_fn(term):
    """Scalar boundary energy ``E(x)`` of an image term, for (N, 2) positions.

    Polygon terms have an exact energy; for eq. 3 at nodes it is ``-k_ext sum P(x_i)``.
    """
    if hasattr(term, "energy"):
        return lambda x: term.energy(x.T)
    return lambda x: -term.k_ext * jnp.sum(term.field.value(x[term.nodes]))


def _similarity(x0, c0, q):
    """x = c0 + t + exp(log_s) R(angle) (x0 - c0), q = (t_row, t_col, angle, log_s); (N, 2)."""
    c = jnp.reshape(c0, (1, 2))
    d = x0 - c
    ca, sa = jnp.cos(q[2]), jnp.sin(q[2])
    rot = ca * d + sa * perp(d)
    return c + jnp.reshape(q[:2], (1, 2)) + jnp.exp(q[3]) * rot


@jax.jit
def _grid_energies(term, x0, c0, qs):
    energy = boundary_energy_fn(term)
    return jax.vmap(lambda q: energy(_similarity(x0, c0, q)))(qs)


#: The init's own contrast (:func:`jaxmesh.estimate_polarity`) decides the polarity unless the
#: opposite polarity's best grid energy is lower by more than this fraction of it. Near ties
#: happen where a dark band borders the bright object (the CC's lower edge is also the upper edge
#: of the dark band below it); a wrong estimate (an init lying mostly over a dark ventricle) loses
#: by 30-80% on the bundled slices and phantoms.
POLARITY_MARGIN = 0.05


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


def grid_search(fields, sigma, mesh, c0, grid, polarities, per_edge):
    """The lowest boundary energy over a pose grid, for the polarity :func:`choose_polarity` picks.

    ``polarities[0]`` is the estimate (the others are tried too). Returns
    ``(energy, polarity, pose, term)``. With ``image_term="polarity"`` the
    energy (edge and region terms alike) is linear in the polarity, so
    ``E(-p) = -E(p)`` and the second polarity costs no second pass over the grid.
    """
    grid = jnp.asarray(grid, mesh.x.dtype)
    linear = fields.cfg.image_term == "polarity"
    seen, terms = {}, {}
    for pol in polarities:
        terms[pol] = fields.terms(sigma, mesh, polarity=pol, per_edge=per_edge)
        if linear and -pol in seen:
            seen[pol] = -seen[-pol]
        else:
            seen[pol] = np.asarray(_grid_energies(terms[pol], mesh.x, c0, grid))
    pol = choose_polarity({p: float(e.min()) for p, e in seen.items()}, list(polarities))
    k = int(np.argmin(seen[pol]))
    return float(seen[pol][k]), pol, np.asarray(grid[k]), terms[pol]


@jax.jit
def _pose_dynamics(term, x0, c0, mass, q0, dt, gamma, steps_arr):
    """Rigid-body + scale dynamics of the mesh under its image forces (sec. 3.3), eq. 4 in q."""
    energy = boundary_energy_fn(term)
    d = x0 - jnp.reshape(c0, (1, 2))
    r2 = jnp.sum(mass[:, None] * d * d)
    msum = jnp.sum(mass)
    # generalised masses of (t_row, t_col, angle, log s) at q0's scale
    def gen_mass(q):
        s2 = jnp.exp(2 * q[3])
        return jnp.stack([msum, msum, s2 * r2, s2 * r2])

    def step(carry, _):
        q, p = carry
        force = -jax.grad(lambda qq: energy(_similarity(x0, c0, qq)))(q)  # J^T f: net force, torque, dilation
        acc = force / gen_mass(q) - gamma * p
        p = p + acc * dt
        q = q + p * dt
        return (q, p), None

    (q, _), _ = jax.lax.scan(step, (q0, jnp.zeros_like(q0)), None, length=steps_arr.shape[0])
    return q


def transform_mask(mask, *, angle=0.0, scale=1.0, translation=(0.0, 0.0), center=None) -> np.ndarray:
    """A mask moved by a similarity transform about its centroid (or ``center``), nearest-neighbour.

    ``angle`` radians counterclockwise as displayed, ``translation`` (row, col)
    px. Used to make perturbed initialisations.
    """
    from skimage.transform import warp

    m = np.asarray(mask).astype(bool)
    if center is None:
        rr, cc = np.nonzero(m)
        center = (rr.mean(), cc.mean())
    c = np.array([float(center[0]), float(center[1])])
    t = np.asarray(translation, float)
    ca, sa = np.cos(angle), np.sin(angle)

    def inverse(xy):
        # warp passes output (col, row) coordinates and wants input (col, row) back
        d = (xy[:, ::-1] - c - t) / scale
        src = c + np.stack([ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1]], axis=1)
        return src[:, ::-1]

    return warp(m.astype(float), inverse, order=0, mode="constant", cval=0.0, preserve_range=True) > 0.5


def _check_inputs(image, init_mask):
    img = _as_image(image)
    m = np.asarray(init_mask)
    if m.shape != img.shape:
        raise ValueError(f"init mask has shape {m.shape} but the image has shape {img.shape}; pass a mask of the "
                         "image's shape")
    if m.dtype != bool:
        if not np.all(np.isfinite(m.astype(float))):
            raise ValueError("init mask contains NaN/inf; pass a binary mask")
        m = m > (0.5 if m.max() <= 1 else m.max() / 2)
    if not m.any():
        raise ValueError("init mask is empty; draw a rough outline of the object")
    if m.all():
        raise ValueError("init mask covers the whole image; draw a rough outline of the object")
    return img, m


def _segment_dynamic(image, init_mask, cfg: DynamicConfig, *, init_mesh=None, dtype=None, deform=None):
    from .meshing import mesh_from_mask, rasterize
    from .pose import transform_mesh

    img, m = _check_inputs(image, init_mask)
    mesh0 = init_mesh if init_mesh is not None else mesh_from_mask(m, n_medial=cfg.n_medial, dtype=dtype)
    t0 = time.perf_counter()
    per_edge = _per_edge(mesh0, cfg.spacing)
    dt_ = mesh0.x.dtype
    stages = []

    # 2. pose search: a coarse grid (over both polarities unless given), then a fine one around the best
    fields = _Fields(cfg, img, m, dt_)
    x0 = mesh0.x
    c0 = jnp.mean(x0, axis=0)
    shifts = np.arange(-cfg.shift, cfg.shift + 1e-9, cfg.shift_step)
    coarse_grid = np.array([[tr, tc, np.deg2rad(a), np.log(s)] for tr in shifts for tc in shifts
                            for a in cfg.angles for s in cfg.scales])
    guess = estimate_polarity(img, m)
    candidates = [float(cfg.polarity)] if cfg.polarity is not None else [guess, -guess]
    _, polarity, q, coarse = grid_search(fields, cfg.sigmas[0], mesh0, c0, coarse_grid, candidates, per_edge)
    half = cfg.shift_step / 2
    da = np.deg2rad(np.diff(cfg.angles).min() / 2) if len(cfg.angles) > 1 else 0.0
    ds = np.log(cfg.scales[1] / cfg.scales[0]) / 2 if len(cfg.scales) > 1 else 0.0
    steps1 = np.linspace(-half, half, 5)
    fine_grid = np.array([q + np.array([a, b, c, d]) for a in steps1 for b in steps1 for c in (-da, 0.0, da)
                          for d in (-ds, 0.0, ds)])
    energies = np.asarray(_grid_energies(coarse, x0, c0, jnp.asarray(fine_grid, dt_)))
    q = fine_grid[int(np.argmin(energies))]
    stages.append(dict(stage="pose grid", sigma=cfg.sigmas[0], steps=len(coarse_grid) * len(candidates) +
                       len(fine_grid), status="OK", energy=float(energies.min())))

    # 3. pose dynamics: translation and rotation forces plus global scale actuation
    if cfg.pose_steps:
        e_grid = stages[-1]["energy"]
        q_dyn = np.asarray(_pose_dynamics(coarse, x0, c0, mesh0.mass, jnp.asarray(q, dt_), jnp.asarray(0.5, dt_),
                                          jnp.asarray(0.5, dt_), jnp.zeros(cfg.pose_steps)), np.float64)
        e = float(boundary_energy_fn(coarse)(_similarity(x0, c0, jnp.asarray(q_dyn, dt_))))
        # the pose dynamics must not undo the grid: a non-finite or higher-energy pose (very strong image
        # forces make the rigid-body dynamics unstable) is reported and the grid's pose kept
        ok = bool(np.all(np.isfinite(q_dyn))) and np.isfinite(e) and e <= e_grid
        if ok:
            q = q_dyn
        stages.append(dict(stage="pose dynamics", sigma=cfg.sigmas[0], steps=cfg.pose_steps,
                           status="OK" if ok else "REVERTED to the grid pose", energy=e if ok else e_grid))
    mesh = transform_mesh(mesh0, angle=float(q[2]), scale=float(np.exp(q[3])), translation=tuple(q[:2]),
                          center=tuple(np.asarray(c0)))

    # 4. deformation, coarse to fine
    def run(mesh, sigma, name):
        term = fields.terms(sigma, mesh, polarity=polarity, per_edge=per_edge)
        return settle(mesh, term, cfg, stages, name=name, sigma=sigma)

    energy = stages[-1]["energy"]
    if deform is not None:  # a replacement deformation stage (the model-driven one of jaxmesh.model_fit)
        mesh, energy = deform(mesh, fields=fields, polarity=polarity, per_edge=per_edge, stages=stages)
    else:
        for sigma in cfg.sigmas[1:] or cfg.sigmas[:1]:
            mesh, energy = run(mesh, sigma, "deform")
    # 5. relaxation: rest lengths relaxed to the current shape, springs softened
    if cfg.relax_ks is not None:
        ks0 = mesh.ks
        for _ in range(cfg.relax_rounds):
            mesh = dataclasses.replace(mesh, rest=mesh.lengths(), ks=ks0 * cfg.relax_ks, v=jnp.zeros_like(mesh.v))
            mesh, energy = run(mesh, cfg.sigmas[-1], "relax")
        mesh = dataclasses.replace(mesh, ks=ks0)
    mesh = dataclasses.replace(mesh, v=jnp.zeros_like(mesh.v))
    seconds = time.perf_counter() - t0
    mask = rasterize(mesh, img.shape)
    info = SegmentInfo(method="dynamic", polarity=polarity,
                       pose=dict(translation=(float(q[0]), float(q[1])), angle=float(q[2]),
                                 scale=float(np.exp(q[3]))),
                       stages=stages, seconds=seconds, energy=energy, init_mesh=mesh0)
    return mask, mesh, info


#: How often :func:`settle` halves dt after a run the guard caught before it gives up.
SETTLE_RETRIES = 4


def settle(mesh, term, cfg, stages, *, name, sigma):
    """Dynamics (eq. 4 by default) to equilibrium under the internal and image forces.

    dt is at most ``cfg.dt`` and at most 90% of the scene's stability bound
    (strong image forces lower it). The bound is linear: a run that the guard
    still catches (non-finite, diverged, or an energy gain in a conservative,
    damped scene, i.e. a step overshooting the nonlinear image force) is rerun
    from the same start at half the dt, up to :data:`SETTLE_RETRIES` times, and
    the stage records the dt it used. Returns ``(mesh, energy)``; appends the
    stage to ``stages``. Raises :class:`jaxmesh.NonFiniteError` when every try fails.
    """
    from .integrate import Status

    dt = min(cfg.dt, 0.9 * max_stable_dt(mesh, integrator=cfg.integrator, kv=cfg.kv, forces=(term,)))
    bad = (Status.NONFINITE, Status.DIVERGED, Status.ENERGY_GAIN)
    for attempt in range(SETTLE_RETRIES + 1):
        out, info = simulate(mesh, dt=dt, steps=cfg.steps, kv=cfg.kv, forces=(term,), tol=cfg.tol,
                             integrator=cfg.integrator, return_info=True, raise_on_nonfinite=False)
        code = int(info.status)
        if code not in bad and np.all(np.isfinite(np.asarray(out.x))):
            break
        if attempt == SETTLE_RETRIES:
            raise NonFiniteError(f"{name} stage (sigma {sigma}): the dynamics ended {Status(code).name} even at "
                                 f"dt={dt:.4g} ({SETTLE_RETRIES} halvings); lower k_ext (now {cfg.k_ext}) or raise "
                                 f"kv (now {cfg.kv})")
        dt = dt / 2
    e = float(boundary_energy_fn(term)(out.x))
    status = _status_name(code) + (f" (dt halved {attempt}x after the guard caught a step)" if attempt else "")
    stages.append(dict(stage=name, sigma=sigma, steps=int(info.steps_taken), dt=dt, status=status, energy=e))
    return out, e


def _status_name(code):
    from .integrate import Status

    return Status(code).name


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
        ``"dynamic"``: the physics of the paper (see the module docstring);
        ``"gradient"``: autodiff of the boundary energy with optax
        (:func:`jaxmesh.gradfit.fit_gradient`; ``config`` is then a
        :class:`jaxmesh.GradientConfig`).
    model : jm.ShapeModel, path or None
        A statistical shape model (or its file): the fit then follows the
        paper's model-driven schedule (:func:`jaxmesh.model_fit.segment_with_model`);
        ``n_medial`` is the model's.
    config : DynamicConfig or None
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
    if method not in ("dynamic", "gradient"):
        raise ValueError(f"method={method!r} is unknown; use method='dynamic' or 'gradient'")
    if method == "gradient":
        from .gradfit import fit_gradient

        if model is not None and not hasattr(model, "basis"):
            from .shape_model import load_model

            model = load_model(model)
        return fit_gradient(image, init_mask, model=model, config=config, init_mesh=init_mesh, dtype=dtype,
                            **options)
    if model is not None:
        from .model_fit import segment_with_model

        return segment_with_model(image, init_mask, model, config, init_mesh=init_mesh, dtype=dtype, **options)
    cfg = DynamicConfig.resolve(config, "segment option", **options)
    return _segment_dynamic(image, init_mask, cfg, init_mesh=init_mesh, dtype=dtype)
