"""Numerical stability at the extremes: for every integrator, which runs are stable, which the guard
refuses (and with which message), and which diverge and are caught.

Usage::

    python experiments/stability.py [--out results/stability] [--quick]

Writes ``stability.md`` (the tables) and ``stability.json`` (every cell: outcome, message, energies,
status) to ``--out``. ``--quick`` runs a subset of every axis in float32 only (for the tests; the
full run takes both dtypes, every value, the 5000-node mesh and the polarity and polygon image terms).

Each cell is one scene (a mesh, its forces, dt, steps) run twice:

1. as a user runs it, ``jm.simulate(..., return_info=True)`` with its checks on: it either returns
   (status OK or CONVERGED), or refuses dt before running (``ValueError``, the stability guard), or
   raises ``jm.NonFiniteError`` after the scan (the state became NaN/inf, or diverged while finite);
2. with every check off (``check_stability=False, raise_on_nonfinite=False``), to learn what would
   have happened; this is the ground truth, judged by this script, not by the library.

Ground truth. Every scene here is conservative plus dissipative (springs with damping, drag, image
potentials, a fixed user spring): its total energy ``E = spring + kinetic + image`` cannot grow. A
run *diverged* when its final state is NaN/inf, or when ``E`` grew by more than
``GAIN_RTOL * (|spring| + |image| + kinetic)`` of the start (``GAIN_RTOL_UNDAMPED`` for the one
undamped scene). For eq. 4 and Verlet the kinetic part includes the integrator's modified-energy
term (see :func:`energies`), which a stable run conserves exactly on linear forces, so a stable run
near the bound does not look like a gain; on nonlinear springs it still oscillates by O((w dt)^2),
which only matters without damping. A numerically
unstable run gains energy: a silent one is a run the library returned as OK although it diverged.

Cell codes: ``ok`` stable (``ok~``: not at rest at the end, max |v| > 1e-2 px/time); ``guard`` the
stability guard refused dt and the run would have diverged; ``guard°`` the guard refused a run that
would have stayed stable (the bound is conservative); ``NaN`` / ``div`` the run diverged and
NonFiniteError reported it (non-finite / finite but torn); ``gain`` an implicit run gained energy and
NonFiniteError reported it (``Status.ENERGY_GAIN``); ``rej`` the input was rejected with a
ValueError naming it; ``SILENT`` the run diverged and the library did not say so (a defect; the
tests assert there is none); ``alarm`` the library reported a divergence that did not happen.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh.image import EdgeForce, PolarityEdgeForce, PolygonEdgeForce, image_potential, intensity_field  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402

INTEGRATORS = ("euler", "forward_euler", "verlet", "rk4", "implicit_euler")
DTYPES = ("float32", "float64")
GAIN_RTOL = 1e-3
GAIN_RTOL_UNDAMPED = 0.05  # an undamped symplectic run: its modified energy still oscillates by O((w dt)^2)
SETTLED_SPEED = 1e-2  # px per time unit
STEPS = 2000
CENTER = (64.0, 64.0)


# -----------------------------------------------------------------------------------------
# Scenes
# -----------------------------------------------------------------------------------------
@dataclasses.dataclass
class Spec:
    """One run: the mesh and the keyword arguments of jm.simulate (``integrator`` excluded)."""

    mesh: object
    kw: dict


@dataclasses.dataclass
class Scene:
    axis: str
    label: str
    build: object  # (dtype, integrator) -> Spec
    integrators: tuple = INTEGRATORS
    grid: tuple | None = None  # (k_ext, sigma) for the image-force grids


def _jitter(mesh, scale=1.0, seed=0):
    r = np.random.default_rng(seed).normal(size=mesh.x.shape) * scale
    return dataclasses.replace(mesh, x=mesh.x + jnp.asarray(r, mesh.x.dtype))


def ribbon(dtype, n_medial=9, length=80.0, width=20.0, center=CENTER, jitter=1.0, **kw):
    """The base scene: a 9 x 3 node ribbon, 80 x 20 px, ks = 10, kd = 1, m = 1, jittered by 1 px."""
    m = jm.ribbon(n_medial=n_medial, length=length, width=width, center=center, dtype=dtype, **kw)
    return _jitter(m, jitter) if jitter else m


def bound_of(mesh, integrator, kv=0.5, forces=()):
    """The guard's stability bound for a scene (implicit Euler: eq. 4's, as a scale)."""
    integ = "euler" if integrator == "implicit_euler" else integrator
    _, info = jm.simulate(mesh, dt=1e-6, steps=1, integrator=integ, kv=kv, forces=forces, return_info=True,
                          raise_on_nonfinite=False)
    return float(info.dt_bound)


def base_kw(**kw):
    out = dict(dt=0.05, steps=STEPS, kv=0.5)
    out.update(kw)
    return out


def scenes_stiffness(quick):
    values = [1e-3, 10.0, 1e3, 1e6] if quick else [1e-3, 1e-2, 1e-1, 1.0, 10.0, 1e2, 1e3, 1e4, 1e5, 1e6]
    for ks in values:
        yield Scene("stiffness ks (dt = 0.05)", f"ks = {ks:g}",
                    lambda d, i, ks=ks: Spec(ribbon(d, ks=ks), base_kw()))


def scenes_dt(quick):
    absolute = [1e-5, 0.05] if quick else [1e-5, 1e-4, 1e-3, 1e-2, 0.05]
    relative = [0.9, 1.1, 10.0] if quick else [0.5, 0.9, 0.99, 1.01, 1.1, 2.0, 10.0]
    for dt in absolute:
        yield Scene("time step dt (ks = 10)", f"dt = {dt:g}", lambda d, i, dt=dt: Spec(ribbon(d), base_kw(dt=dt)))
    for f in relative:
        def build(d, i, f=f):
            mesh = ribbon(d)
            return Spec(mesh, base_kw(dt=f * bound_of(mesh, i)))
        yield Scene("time step dt (ks = 10)", f"dt = {f:g} x bound", build)


def scenes_mass(quick):
    values = [1e-3, 1.0, 1e3] if quick else [1e-3, 1e-2, 1e-1, 1.0, 10.0, 1e2, 1e3]
    for m in values:
        yield Scene("mass m (dt = 0.05)", f"m = {m:g}", lambda d, i, m=m: Spec(ribbon(d, mass=m), base_kw()))


def _operator(name, mesh, k):
    c = np.asarray(jm.operators.medial_point(mesh, 0.5))
    if name == "bulge":
        return jm.bulge(mesh, center=c, radius=30.0, amplitude=k)
    if name == "stretch":
        return jm.stretch(mesh, center=c, radius=30.0, amplitude=k, direction=(0.0, 1.0))
    if name == "local_scale":
        return jm.local_scale(mesh, center=c, radius=30.0, amplitude=k)
    if name == "bend":
        return jm.bend(mesh, center=c, radius=30.0, amplitude=k)
    if name == "taper":
        return jm.taper(mesh, center=c, radius=60.0, amplitude=k)
    return jm.scale(mesh, factor=k)


def scenes_operators(quick):
    names = ["bulge", "scale"] if quick else ["bulge", "stretch", "local_scale", "bend", "taper", "scale"]
    amps = [0.01, 100.0] if quick else [0.01, 0.1, 0.5, 2.0, 10.0, 100.0]
    for name in names:
        for k in amps:
            def build(d, i, name=name, k=k):
                mesh = ribbon(d)
                # a step change of the rest lengths at t = 0 (the harshest actuation)
                return Spec(dataclasses.replace(mesh, rest=_operator(name, mesh, k).rest), base_kw())
            label = f"{name} K = {k:g}" if name != "scale" else f"scale S = {k:g}"
            yield Scene("operator amplitude (rest lengths changed at t = 0)", label, build)


def scenes_geometry(quick):
    def coincident_pair(d, i):
        mesh = ribbon(d)
        k = int(mesh.medial[4])
        return Spec(dataclasses.replace(mesh, x=mesh.x.at[int(mesh.left[4])].set(mesh.x[k])), base_kw())

    def all_coincident(d, i):
        mesh = ribbon(d, jitter=0.0)
        return Spec(dataclasses.replace(mesh, x=jnp.broadcast_to(jnp.asarray(CENTER, mesh.x.dtype), mesh.x.shape)),
                    base_kw())

    def zero_rest_thickness(d, i):
        mesh = ribbon(d)
        thick = (mesh.kind == jm.SpringKind.THICKNESS_LEFT) | (mesh.kind == jm.SpringKind.THICKNESS_RIGHT)
        return Spec(dataclasses.replace(mesh, rest=jnp.where(thick, 0.0, mesh.rest)), base_kw())

    def zero_rest_all(d, i):
        mesh = ribbon(d)
        return Spec(dataclasses.replace(mesh, rest=jnp.zeros_like(mesh.rest)), base_kw())

    def long_springs(d, i):
        return Spec(ribbon(d, length=1e5, width=2e4, center=(1e5, 1e5), jitter=100.0), base_kw())

    def far_away(d, i):
        return Spec(ribbon(d, center=(1e6, 1e6)), base_kw())

    cases = [("two coincident nodes", coincident_pair), ("all nodes coincident", all_coincident),
             ("zero rest length (thickness springs)", zero_rest_thickness), ("zero rest length (all)", zero_rest_all),
             ("very long springs (~1e4 px)", long_springs), ("far from the origin (1e6 px)", far_away)]
    if quick:
        cases = [cases[0], cases[1], cases[3], cases[4]]
    for label, build in cases:
        yield Scene("degenerate geometry", label, build)


def five_nodes(d):
    """The smallest mesh here: 5 nodes on a circle, every pair joined (10 springs)."""
    ang = np.linspace(0, 2 * np.pi, 5, endpoint=False)
    x = np.stack([CENTER[0] + 10 * np.sin(ang), CENTER[1] + 10 * np.cos(ang)], 1)
    pairs = [(i, j) for i in range(5) for j in range(i + 1, 5)]
    mesh = jm.mesh.make_mesh(x, pairs, kind=jm.SpringKind.STRETCH, ks=10.0, kd=1.0, medial=[0, 1, 2, 3, 4], dtype=d)
    return _jitter(mesh, 1.0)


def scenes_size(quick):
    sizes = [5, 1002] if quick else [5, 30, 300, 3000, 5001]
    for n in sizes:
        def build(d, i, n=n):
            if n == 5:
                return Spec(five_nodes(d), base_kw())
            m = n // 3
            steps = STEPS if n <= 300 else (100 if i == "implicit_euler" or quick else 400)
            return Spec(ribbon(d, n_medial=m, length=10.0 * (m - 1), center=(64.0, 5.0 * (m - 1))),
                        base_kw(steps=steps))
        # quick: two integrators only (each new mesh size compiles every program anew)
        yield Scene("mesh size (nodes)", f"N = {n}", build,
                    integrators=("euler", "implicit_euler") if quick else INTEGRATORS)


# -- images ------------------------------------------------------------------------------
IMAGE_SHAPE = (128, 128)


def bar_image():
    """A bright bar whose edges lie 0.5 px outside the ribbon's boundary nodes (image intensity 0/1)."""
    img = np.zeros(IMAGE_SHAPE)
    img[54:75, 23:106] = 1.0
    return img


def image_scene(d, term, k_ext, sigma, image=None, normalize=True):
    mesh = ribbon(d, center=(64.0, 64.0))
    img = bar_image() if image is None else image
    if term == "polarity":
        force = PolarityEdgeForce.create(intensity_field(img, sigma, normalize=normalize, dtype=d), mesh,
                                         k_ext=k_ext, polarity=1.0)
    else:
        field = image_potential(img, sigma, normalize=normalize, dtype=d)
        cls = EdgeForce if term == "nodes" else PolygonEdgeForce
        force = cls.create(field, mesh, k_ext=k_ext)
    return Spec(mesh, base_kw(kv=1.0, forces=(force,)))


def scenes_images(quick):
    img8 = np.round(bar_image() * 200 + 20).astype(np.uint8)
    img16 = np.round(bar_image() * 60000 + 2000).astype(np.uint16)
    cases = [("constant image (zero gradient)", np.full(IMAGE_SHAPE, 0.5), True),
             ("8-bit image", img8, True), ("16-bit image (0..65535)", img16, True),
             ("16-bit image, normalize=False", img16, False)]
    if quick:
        cases = [cases[0], cases[2], cases[3]]
    for label, img, norm in cases:
        yield Scene("images (eq. 3 at the nodes, k_ext = 10, sigma = 2 px)", label,
                    lambda d, i, img=img, norm=norm: image_scene(d, "nodes", 10.0, 2.0, image=img, normalize=norm))


IMAGE_TERMS = {"nodes": "eq. 3 at the nodes (EdgeForce)", "polygon": "eq. 3 along the outline (PolygonEdgeForce)",
               "polarity": "polarity edge force (PolarityEdgeForce)"}


def image_grid(quick):
    ks = [0.0, 100.0, 1e4] if quick else [0.0, 1.0, 10.0, 100.0, 1e3, 1e4]
    sigmas = [0.5, 20.0] if quick else [0.5, 1.0, 2.0, 5.0, 20.0]
    terms = ["nodes"] if quick else list(IMAGE_TERMS)
    return ks, sigmas, terms


def scenes_image_force(quick):
    ks, sigmas, terms = image_grid(quick)
    for term in terms:
        for k in ks:
            for s in sigmas:
                yield Scene(f"image force: {IMAGE_TERMS[term]}", f"k_ext = {k:g}, sigma = {s:g}",
                            lambda d, i, term=term, k=k, s=s: image_scene(d, term, k, s), grid=(k, s))


def scenes_user_force(quick):
    for ku in ([] if quick else [1.0, 1e2, 1e4]):
        def build(d, i, ku=ku):
            mesh = ribbon(d)
            target = np.asarray(mesh.x[0]) + np.array([0.0, -10.0])
            return Spec(mesh, base_kw(forces=(jm.forces.user_force(0, target, stiffness=ku, dtype=d),)))
        yield Scene("user force (a fixed mouse spring on node 0)", f"stiffness = {ku:g}", build)


def scenes_rollout(quick):
    integ = ("euler", "verlet") if quick else INTEGRATORS
    yield Scene("rollouts of 1e5 steps, recording every 100th", "damped (kd = 1, kv = 0.5), dt = 0.05",
                lambda d, i: Spec(ribbon(d), base_kw(steps=100_000, record_every=100)), integrators=integ)
    if not quick:
        def undamped(d, i):
            mesh = ribbon(d, kd=0.0)
            return Spec(mesh, dict(dt=0.05, steps=100_000, kv=None, record_every=100))
        yield Scene("rollouts of 1e5 steps, recording every 100th", "undamped (kd = 0, no drag), dt = 0.05",
                    undamped)


AXES = [scenes_stiffness, scenes_dt, scenes_mass, scenes_operators, scenes_geometry, scenes_size, scenes_images,
        scenes_image_force, scenes_user_force, scenes_rollout]


# -----------------------------------------------------------------------------------------
# Running and judging
# -----------------------------------------------------------------------------------------
def term_energy(term, x):
    """Potential energy of a force term at (N, 2) positions (every term used here is conservative)."""
    if hasattr(term, "energy"):
        return float(term.energy(x.T))
    if isinstance(term, EdgeForce):  # f = k grad P  <=>  U = -k P
        return float(-term.k_ext * jnp.sum(term.field.value(x[term.nodes])))
    if isinstance(term, jm.UserForce):  # a zero-length spring to a fixed point
        d = x[term.node] - term.target(0.0)
        return float(0.5 * term.stiffness * jnp.sum(d * d))
    raise TypeError(f"no energy for {type(term).__name__}")


def energies(mesh, x, v, forces, integrator=None, dt=0.0):
    """(spring, kinetic, external) energies of a state, in float64.

    With ``integrator`` the kinetic part carries the integrator's modified-energy term, so that
    a stable run's energy does not appear to grow between steps: eq. 4 (symplectic Euler)
    conserves ``E + (dt/2) F . v`` and velocity Verlet ``E - (dt^2/8) sum |F|^2 / m`` exactly on
    linear forces (F the conservative force); RK4 and the Euler variants have no such term.
    """
    m = dataclasses.replace(mesh.astype(jnp.float64), x=jnp.asarray(x, jnp.float64), v=jnp.asarray(v, jnp.float64))
    ext = sum(term_energy(t, m.x) for t in forces)
    ke = float(jm.forces.kinetic_energy(m))
    if integrator in ("euler", "verlet"):
        xt, zero = m.x.T, jnp.zeros_like(m.x.T)
        f = jm.forces.spring_forces(xt, zero, m.springs, m.rest, m.ks, jnp.zeros_like(m.kd))
        for t in forces:
            f = f + jnp.asarray(t(xt, zero, 0.0, m), jnp.float64)
        if integrator == "euler":
            ke += float(0.5 * dt * jnp.sum(f * m.v.T))
        else:
            ke -= float(dt * dt / 8.0 * jnp.sum(f * f / m.mass[None, :]))
    return float(jm.forces.spring_energy(m)), ke, float(ext)


def judge(spec, out, info, integrator):
    """Ground truth of one unchecked run: did it diverge (see the module docstring)?"""
    forces = spec.kw.get("forces", ())
    x1, v1 = np.asarray(out.x, np.float64), np.asarray(out.v, np.float64)
    finite = bool(np.all(np.isfinite(x1)) and np.all(np.isfinite(v1)))
    traj = info.trajectory
    res = dict(finite=finite, status=jm.stability.Status(int(info.status)).name, max_speed=float(info.max_speed))
    if traj is not None:
        res["frames"] = int(traj.shape[0])
        res["trajectory_finite"] = bool(np.all(np.isfinite(np.asarray(traj))))
    dt = float(spec.kw["dt"])
    us0, ke0, ue0 = energies(spec.mesh, spec.mesh.x, spec.mesh.v, forces, integrator, dt)
    res.update(E0=us0 + ke0 + ue0)
    if not finite:
        res.update(E1=None, gain=None, diverged=True)
        return res
    with np.errstate(over="ignore", invalid="ignore"):
        us1, ke1, ue1 = energies(spec.mesh, x1, v1, forces, integrator, dt)
    e1 = us1 + ke1 + ue1
    gain = e1 - res["E0"]
    damped = bool(np.max(np.asarray(spec.mesh.kd), initial=0.0) > 0 or (spec.kw.get("kv") or 0.0) > 0)
    rtol = GAIN_RTOL if damped else GAIN_RTOL_UNDAMPED
    allowed = rtol * (abs(us0) + abs(ue0) + abs(ke0)) + 1e-9
    res.update(E1=e1, gain=gain, allowed_gain=allowed, diverged=bool(not np.isfinite(e1) or gain > allowed),
               settled=bool(res["max_speed"] <= SETTLED_SPEED))
    return res


def run_cell(scene, integ, dtype):
    """Run one scene as a user would (checks on) and unchecked; classify the outcome."""
    t0 = time.perf_counter()
    try:
        spec = scene.build(dtype, integ)
    except ValueError as e:
        return dict(code="rej", message=str(e).splitlines()[0], seconds=time.perf_counter() - t0)
    kw = dict(spec.kw, integrator=integ, return_info=True)
    lib, message, result = None, "", None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            result = jm.simulate(spec.mesh, **kw)
            lib = jm.stability.Status(int(result[1].status)).name
        except jm.NonFiniteError as e:
            text = str(e)
            lib = "nonfinite" if "NaN/inf" in text else ("energy" if "energy grew" in text else "diverged")
            message = text
        except ValueError as e:
            lib, message = ("guard" if "stability bound" in str(e) else "rejected"), str(e)
        if lib == "rejected":
            return dict(code="rej", message=message, seconds=time.perf_counter() - t0)
        if result is None:  # the checked call raised: run it again unchecked, for the ground truth
            result = jm.simulate(spec.mesh, **kw, check_stability=False, raise_on_nonfinite=False)
    truth = judge(spec, *result, integ)
    diverged = truth["diverged"]
    if lib == "guard":
        code = "guard" if diverged else "guard°"
    elif lib in ("nonfinite", "diverged", "energy"):
        code = {"nonfinite": "NaN", "diverged": "div", "energy": "gain"}[lib] if diverged else "alarm"
    elif diverged:
        code = "SILENT"
    else:
        code = "ok" if truth.get("settled", True) else "ok~"
    dt = spec.kw["dt"]
    return dict(code=code, library=lib, message=message, dt=float(dt), steps=int(spec.kw["steps"]),
                truth=truth, seconds=time.perf_counter() - t0)


def template(message):
    """A message with its numbers and integrator names replaced, to list each kind of message once."""
    return re.sub(r"-?\d+(\.\d+)?(e[-+]?\d+)?", "#", re.sub(r"'\w+'", "'#'", message))


# -----------------------------------------------------------------------------------------
# Tables
# -----------------------------------------------------------------------------------------
def cell_text(row, integ):
    r = row["cells"].get(integ)
    if r is None:
        return "—"
    codes = [c["code"] for c in r.values()]
    return codes[0] if len(set(codes)) == 1 else " / ".join(codes)


LETTERS = {"ok": "o", "ok~": "~", "guard": "G", "guard°": "g", "NaN": "N", "div": "D", "gain": "E", "rej": "R",
           "SILENT": "S", "alarm": "A"}


def grid_cell(row):
    """The integrators' outcomes as letters (in INTEGRATORS order), float32 / float64 when they differ."""
    dtypes = list(next(iter(row["cells"].values())))
    per = ["".join(LETTERS[row["cells"][i][d]["code"]] if i in row["cells"] else "-" for i in INTEGRATORS)
           for d in dtypes]
    return f"`{per[0]}`" if len(set(per)) == 1 else " / ".join(f"`{a}`" for a in per)


def grid_tables(rows):
    """Image-force rows as k_ext x sigma grids, one per force term."""
    lines = []
    for axis in dict.fromkeys(r["axis"] for r in rows if r.get("grid")):
        sub = [r for r in rows if r["axis"] == axis]
        ks = list(dict.fromkeys(r["grid"][0] for r in sub))
        sigmas = list(dict.fromkeys(r["grid"][1] for r in sub))
        at = {tuple(r["grid"]): r for r in sub}
        lines += ["", f"**{axis}** (bar image, the ribbon's outline 0.5-1.5 px inside its edges; kv = 1)", "",
                  "| k_ext \\ sigma (px) | " + " | ".join(f"{s_:g}" for s_ in sigmas) + " |",
                  "|---" * (len(sigmas) + 1) + "|"]
        for k in ks:
            lines.append(f"| {k:g} | " + " | ".join(grid_cell(at[(k, s_)]) for s_ in sigmas) + " |")
    return lines


def markdown(rows, quick, seconds, dtypes):
    lines = ["# Numerical stability at the extremes", "",
             f"Made by `python experiments/stability.py{' --quick' if quick else ''}` in {seconds:.0f} s "
             f"(jaxmesh {jm.__version__}, jax {jax.__version__}, CPU). Every cell is one scene run with "
             "each integrator, in " + " and ".join(dtypes) +
             (" (one code when both agree, else `float32 / float64`)." if len(dtypes) > 1 else "."),
             "",
             "Base scene unless the row says otherwise: ribbon of 9 x 3 nodes (80 x 20 px, ks = 10, kd = 1, "
             f"m = 1) jittered by 1 px, dt = 0.05, {STEPS} steps, drag kv = 0.5. Codes: `ok` stable (`ok~`: "
             "still moving at the end, max |v| > 1e-2 px/time); `guard` dt refused by the stability guard "
             "(ValueError) and the run would have diverged; `guard°` refused although it would have stayed "
             "stable (the bound is conservative); `NaN` / `div` / `gain` the run diverged and NonFiniteError "
             "reported it (non-finite / finite but torn / energy grew, implicit integrators); `rej` input "
             "rejected with a ValueError; `SILENT` diverged without a report (none may appear); `alarm` a "
             "reported divergence that did not happen.", "",
             "Ground truth (the same run with every check off, judged by the script): diverged = non-finite, "
             f"or the total energy (springs + kinetic + image potential) grew by more than {GAIN_RTOL:g} of "
             f"the start's energies ({GAIN_RTOL_UNDAMPED:g} for the undamped rollout), although every scene "
             "is conservative with damping (for eq. 4 and Verlet the energy includes their modified-energy "
             "term, which a stable run conserves). The library's own check after the scan "
             "(`Status.ENERGY_GAIN`, damped scenes whose forces all have an energy) uses the same "
             f"principle in the run's dtype with tolerance {jm.stability.ENERGY_GAIN_RTOL:g}.", ""]
    head = "| scene | " + " | ".join(INTEGRATORS) + " |"
    sep = "|---" * (len(INTEGRATORS) + 1) + "|"
    axis = None
    for row in rows:
        if row.get("grid"):
            continue
        if row["axis"] != axis:
            axis = row["axis"]
            lines += ["", f"**{axis}**", "", head, sep]
        lines.append(f"| {row['label']} | " + " | ".join(cell_text(row, i) for i in INTEGRATORS) + " |")
    lines += ["", "Image-force grids: each cell lists the integrators in the order " + ", ".join(INTEGRATORS) +
              " as letters: " + ", ".join(f"`{v}` {k}" for k, v in LETTERS.items()) + "."]
    lines += grid_tables(rows)
    counts = {}
    messages = {}
    for row in rows:
        for per in row["cells"].values():
            for r in per.values():
                counts[r["code"]] = counts.get(r["code"], 0) + 1
                if r.get("message"):
                    messages.setdefault(r["code"], {}).setdefault(template(r["message"]), r["message"])
    lines += ["", "**Totals** (cells x dtypes): " + ", ".join(f"`{k}` {v}" for k, v in sorted(counts.items())), "",
              "**Messages** (one example of each kind; numbers vary):", ""]
    for code in sorted(messages):
        for example in messages[code].values():
            lines.append(f"- `{code}`: {example}")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/stability", help="output folder (default: results/stability)")
    p.add_argument("--quick", action="store_true", help="a subset of every axis (for the tests)")
    args = p.parse_args(argv)
    out = Path(args.out)
    dtypes = DTYPES[:1] if args.quick else DTYPES
    t0 = time.perf_counter()
    rows = []
    for axis_fn in AXES:
        for scene in axis_fn(args.quick):
            row = dict(axis=scene.axis, label=scene.label, grid=scene.grid, cells={})
            for integ in scene.integrators:
                row["cells"][integ] = {d: run_cell(scene, integ, d) for d in dtypes}
            rows.append(row)
            print(f"{scene.axis:55s} {scene.label:38s} " + " ".join(f"{cell_text(row, i):>14s}" for i in INTEGRATORS),
                  flush=True)
    seconds = time.perf_counter() - t0
    text = markdown(rows, args.quick, seconds, dtypes)
    with atomic_write(out / "stability.md", "w") as fh:
        fh.write(text)
    with atomic_write(out / "stability.json", "w") as fh:
        json.dump(_finite(dict(quick=args.quick, integrators=INTEGRATORS, dtypes=dtypes, gain_rtol=GAIN_RTOL,
                               rows=rows, seconds=seconds)), fh, separators=(",", ":"), allow_nan=False)
    silent = [(r["label"], i, d) for r in rows for i, per in r["cells"].items() for d, c in per.items()
              if c["code"] in ("SILENT", "alarm")]
    print(text)
    print(f"wrote {out / 'stability.md'} and {out / 'stability.json'} in {seconds:.1f} s; "
          f"{len(silent)} silent divergences or false alarms")
    return 1 if silent else 0


def _finite(o):
    """JSON-safe copy: numpy scalars made Python, floats to 6 significant digits, non-finite floats
    written as the strings 'inf', 'nan' (a JSON NaN would be a silent NaN in an output file)."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        o = o.item()
    if isinstance(o, float):
        return float(f"{o:.6g}") if np.isfinite(o) else str(o)
    return o


if __name__ == "__main__":
    sys.exit(main())
