"""The studio's state and physics: one open document, its edit history, and every edit as JAX dynamics.

Physics choice: the server runs the reference dynamics, ``jm.simulate`` (paper
eq. 1, 2 and 4, ``integrator="euler"``), and the page only draws. No spring is
integrated in JavaScript, so there is one implementation of the model.

- **Drag** (sec. 3.1, Fig. 3): each update runs ``steps_per_update`` steps of
  ``jm.simulate`` with one ``jm.forces.user_force`` (a zero-rest-length spring of
  stiffness ``mouse_k`` from the node to the mouse point), drag ``kv``, and the
  anchor of :mod:`jaxmesh.studio.anchor` that holds the mesh beyond the drag's
  reach where it was (a free mesh under one force would follow it bodily). The
  node index, the point and the stiffnesses are traced arrays of fixed shape and
  ``dt`` is fixed per document, so one compiled program serves the whole drag
  (and the settling after it: the same program with the stiffnesses 0).
- **Release**: by default the drag is plastic, as a correction should be: the
  rest lengths become the current lengths (the mesh keeps the dragged shape)
  and the mesh settles under drag. ``elastic`` keeps the rest lengths, so the
  springs pull the mesh back (the paper's Fig. 3 behaviour).
- **Operators** (sec. 3.2, eq. 5-10, and global scale) and **modes**
  (sec. 3.4, eq. 15) change rest lengths; ``jm.actuate`` (a fixed number of
  steps, one compiled program) takes the mesh to the new equilibrium.
- **Fit from here**: ``jm.segment(image, rasterize(mesh), init_mesh=mesh)``
  with the pose grid shrunk about the current pose (:func:`local_fit_options`).

On opening, the mesh is put at rest (rest lengths = current lengths, v = 0):
the shape on screen is the shape the springs hold, so an operator at K = 1 or
a mode slider at its start leaves it exactly where it is. Image forces act
only in the fit, never while editing.

The history is a list of (mesh, edit) entries; slider moves of one operator or
one mode region coalesce into one entry (a *group*) until another kind of edit,
``apply``, undo or redo closes it. The edit record of an export is the list of
the edits up to the current entry.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from typing import Any

import jax.numpy as jnp
import numpy as np

from .anchor import anchor
from .measures import live_measures
from .modes import ModeEditor
from .sources import stage_record

__all__ = ["OPERATORS", "Physics", "Session", "local_fit_options"]



def local_fit_options() -> dict:
    """Options of "fit from here": ``jm.DynamicConfig``'s pose grid shrunk about the current pose.

    The grid keeps its shape (as many shifts, angles and scales as the default,
    so the compiled grid search of the first fit is reused: a new grid shape
    compiles for 20-40 s on 2 cores) but spans +-0.4 px (mm when the document's pixel size is known),
    +-1 degree and scales 0.99-1.02, and the current shape is not stretched (``stretches=(1.0,)``: a correction stays
    the shape it is); the pose dynamics and the deformation stages are the default fit's.
    """
    import jaxmesh as jm

    cfg = jm.DynamicConfig()
    n_shift = len(np.arange(-cfg.pose.shift, cfg.pose.shift + 1e-9, cfg.pose.shift_step))
    return dict(shift=0.4, shift_step=0.8 / max(n_shift - 1, 1),
                angles=tuple(float(a) for a in np.linspace(-1.0, 1.0, len(cfg.pose.angles))),
                scales=tuple(float(s) for s in np.linspace(0.99, 1.02, len(cfg.pose.scales))), stretches=(1.0,))

#: Operators of the page: name -> (jaxmesh function name, uses a region).
OPERATORS = {"bulge": ("bulge", True), "stretch": ("stretch", True), "local_scale": ("local_scale", True),
             "bend": ("bend", True), "taper": ("taper", True), "scale": ("scale", False)}


@dataclasses.dataclass(frozen=True)
class Physics:
    """Constants of the interactive dynamics (time in the simulation's units, lengths in px).

    Attributes
    ----------
    kv : float
        Viscous drag (as ``jm.DynamicConfig``).
    mouse_k : float
        Stiffness of the mouse spring (force per px).
    anchor_k : float
        Stiffness of the anchor far from the grabbed node (:mod:`jaxmesh.studio.anchor`).
    reach : float
        Default reach of a drag, px: nodes within about this distance follow the mouse.
    steps_per_update : int
        Steps of ``jm.simulate`` per drag update.
    settle_updates : int
        Updates per frame while the mesh settles after a release.
    settle_tol : float
        Settled when the largest node speed is below this (px per time unit).
    settle_frames : int
        At most this many settle frames.
    actuate_steps : int
        Steps of ``jm.actuate`` per operator or mode change.
    dt_fraction : float
        dt is this fraction of ``jm.max_stable_dt`` of the mesh with the mouse spring.
    """

    kv: float = 1.0
    mouse_k: float = 20.0
    anchor_k: float = 2.0
    reach: float = 15.0
    steps_per_update: int = 8
    settle_updates: int = 4
    settle_tol: float = 0.02
    settle_frames: int = 60
    actuate_steps: int = 600
    dt_fraction: float = 0.9


@dataclasses.dataclass
class Entry:
    mesh: Any
    edit: dict
    group: str | None = None


def _xy(x) -> list:
    return np.round(np.asarray(x, np.float64), 3).tolist()


class Session:
    """One open document and its history (see the module docstring). Thread-safe: one edit at a time.

    Parameters
    ----------
    doc : Document
    model : jm.ShapeModel or None
    physics : Physics
    """

    def __init__(self, doc, *, model=None, physics: Physics | None = None):
        self.physics = physics or Physics()
        self.model = model
        self.lock = threading.RLock()
        self.open(doc)

    # -- documents ----------------------------------------------------------------------------------
    def open(self, doc):
        """Open ``doc``: new history, dt for its mesh, the model checked against its topology."""
        import jaxmesh as jm

        with self.lock:
            mesh = doc.mesh.at_rest()
            p = self.physics
            probe = jm.forces.user_force(0, [[0.0, 0.0]], stiffness=p.mouse_k, dtype=mesh.x.dtype)
            hold = anchor(mesh.x, 0, reach=1e-3, k=p.anchor_k)
            self.dt = p.dt_fraction * float(jm.max_stable_dt(mesh, kv=p.kv, forces=(probe, hold)))
            self.doc = doc
            self.entries = [Entry(mesh, dict(doc.opened))]
            self.i = 0
            self.serial = 0
            self.overrides = {}
            self.drag = None
            self.modes, self.model_error = None, None
            if self.model is not None:
                try:
                    self.model.check_mesh(mesh)
                    self.modes = ModeEditor(self.model)
                except ValueError as e:
                    self.model_error = str(e)

    @property
    def mesh(self):
        """The mesh on screen: the current history entry's, or the one being dragged."""
        return self.entries[self.i].mesh if self.drag is None else self.drag["mesh"]

    def warm(self):
        """Run a drag, its release and settling, and an actuation once and forget them, so that every
        program and array operation an edit uses is compiled before the first real edit."""
        with self.lock:
            saved = (list(self.entries), self.i, self.serial)
            m = self.entries[self.i].mesh
            for plastic in (True, False):
                self.drag_start(0)
                self.drag_to(np.asarray(m.x[0]))
                self.release(plastic)
                while not self.settle_frame()[2]:
                    pass
            self._actuate(m, m.rest)
            self.entries, self.i, self.serial = saved
            self.entries[self.i].group = None
            if self.modes is not None:
                catalogue = self.modes.catalogue()
                if catalogue:
                    self.modes.target_rest(m, catalogue[0]["regions"][0]["key"], {})
                self.modes.feasibility(m)

    # -- the dynamics -----------------------------------------------------------------------------
    def _step(self, mesh, node, point, stiffness, hold, steps=None, force=None):
        import jaxmesh as jm

        if force is None:
            force = jm.forces.user_force(int(node), [np.asarray(point, np.float64)], stiffness=stiffness,
                                  dtype=mesh.x.dtype)
        out = mesh
        for _ in range(steps or 1):
            out = jm.simulate(out, dt=self.dt, steps=self.physics.steps_per_update, kv=self.physics.kv,
                              forces=(force, hold), check_stability=False)
        return out

    def _actuate(self, base, rest):
        import jaxmesh as jm

        out = jm.actuate(base, rest, dt=self.dt, steps=self.physics.actuate_steps, kv=self.physics.kv, tol=None)
        x = np.asarray(out.x)
        if not np.all(np.isfinite(x)):
            raise ValueError("the actuated mesh became NaN; choose an amplitude nearer 1")
        return dataclasses.replace(out, v=jnp.zeros_like(out.v))

    # -- history ----------------------------------------------------------------------------------
    def _close(self):
        self.serial += 1
        self.overrides = {}
        for e in self.entries:
            e.group = None

    def _base(self, group):
        top = self.entries[self.i]
        return self.entries[self.i - 1].mesh if (group is not None and top.group == group) else top.mesh

    def _push(self, mesh, edit, group=None):
        top = self.entries[self.i]
        if group is not None and top.group == group:
            self.entries[self.i] = Entry(mesh, edit, group)
            return
        del self.entries[self.i + 1:]
        self.entries.append(Entry(mesh, edit, group))
        self.i += 1

    def undo(self) -> bool:
        """Back one entry; False when at the start."""
        with self.lock:
            self._end_drag()
            self._close()
            if self.i == 0:
                return False
            self.i -= 1
            return True

    def redo(self) -> bool:
        """Forward one entry; False when at the end."""
        with self.lock:
            self._end_drag()
            self._close()
            if self.i == len(self.entries) - 1:
                return False
            self.i += 1
            return True

    def apply(self):
        """Close the open slider group (its entry stays; the next slider move starts a new one)."""
        with self.lock:
            self._close()

    def edits(self) -> list:
        """The edit record: the edits from the opening to the current entry."""
        return [dict(e.edit) for e in self.entries[: self.i + 1]]

    @property
    def dirty(self) -> bool:
        """True when the current entry is not the opening one."""
        return self.i > 0

    # -- dragging (sec. 3.1) -------------------------------------------------------------------------
    def _clamp(self, point):
        h, w = self.doc.image.shape
        p = np.asarray(point, np.float64).reshape(-1)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"drag point {point!r} must be two finite numbers (row, col)")
        return np.array([np.clip(p[0], -0.5, h - 0.5), np.clip(p[1], -0.5, w - 0.5)])

    def drag_start(self, node, reach=None):
        """Grab node ``node`` (an int in [0, N)); nodes within about ``reach`` px follow it (default
        :attr:`Physics.reach`)."""
        import jaxmesh as jm

        with self.lock:
            self._end_drag()
            self._close()
            base = self.entries[self.i].mesh
            n = int(base.n_nodes)
            if isinstance(node, bool) or not isinstance(node, (int, np.integer)) or not 0 <= node < n:
                raise ValueError(f"node {node!r} must be an int in [0, {n - 1}]")
            reach = self.physics.reach if reach is None else float(reach)
            hold = anchor(base.x, int(node), reach=reach, k=self.physics.anchor_k)
            free = dataclasses.replace(hold, stiffness=jnp.zeros_like(hold.stiffness))
            force = jm.forces.user_force(int(node), [np.asarray(base.x[int(node)], np.float64)],
                                  stiffness=self.physics.mouse_k, dtype=base.x.dtype)
            self.drag = dict(node=int(node), base=base, mesh=base, start=_xy(base.x[int(node)]), to=None,
                             updates=0, hold=hold, free=free, reach=reach, force=force)

    def drag_to(self, point):
        """One drag update toward ``point`` (row, col) px; returns the new positions (N, 2)."""
        with self.lock:
            if self.drag is None:
                raise ValueError("no node is being dragged; press on a node first")
            p = self._clamp(point)
            d = self.drag
            force = dataclasses.replace(d["force"], points=jnp.asarray(p[None, :], d["mesh"].x.dtype))
            d["mesh"] = self._step(d["mesh"], d["node"], p, self.physics.mouse_k, d["hold"], force=force)
            self.drag["to"] = _xy(p)
            self.drag["updates"] += 1
            return np.asarray(self.drag["mesh"].x)

    def release(self, plastic: bool = True):
        """Let go: with ``plastic`` the rest lengths become the current lengths (the shape stays)."""
        with self.lock:
            if self.drag is None:
                raise ValueError("no node is being dragged")
            m = self.drag["mesh"]
            if plastic:
                m = dataclasses.replace(m, rest=m.lengths())
            self.drag.update(mesh=m, plastic=bool(plastic))

    def settle_frame(self):
        """One settle frame after a release -> (positions, largest speed, settled)."""
        with self.lock:
            if self.drag is None:
                raise ValueError("nothing to settle")
            d = self.drag
            d["mesh"] = self._step(d["mesh"], d["node"], d["mesh"].x[d["node"]], 0.0, d["free"],
                                   self.physics.settle_updates)
            d["frames"] = d.get("frames", 0) + 1
            speed = float(np.max(np.linalg.norm(np.asarray(d["mesh"].v), axis=1)))
            done = speed < self.physics.settle_tol or d["frames"] >= self.physics.settle_frames
            if done:
                self._end_drag()
            return np.asarray(self.mesh.x), speed, done

    def _end_drag(self):
        d = self.drag
        if d is None:
            return
        self.drag = None
        if d["to"] is None:
            return
        m = d["mesh"]
        if "plastic" not in d:
            m = dataclasses.replace(m, rest=m.lengths())
            d["plastic"] = True
        mesh = dataclasses.replace(m, v=jnp.zeros_like(m.v))
        role = self.role(d["node"])
        self._push(mesh, dict(op="drag", node=d["node"], role=role, start=d["start"], to=d["to"], reach=d["reach"],
                              release="plastic" if d["plastic"] else "elastic", updates=d["updates"]))
        self._close()

    def role(self, node) -> str:
        """``"medial 3"``, ``"left 3"`` or ``"right 3"`` for a node index."""
        m = self.entries[0].mesh
        for name in ("medial", "left", "right"):
            idx = np.asarray(getattr(m, name))
            hit = np.nonzero(idx == node)[0]
            if hit.size:
                return f"{name} {int(hit[0])}"
        return f"node {node}"

    # -- operators (sec. 3.2) ---------------------------------------------------------------------
    def operator_call(self, base, params: dict):
        """The operator of ``params`` on ``base`` -> (mesh with the new rest lengths, edit, region)."""
        import jaxmesh as jm

        name = params.get("op")
        if name not in OPERATORS:
            raise ValueError(f"operator {name!r} is unknown; choose one of {', '.join(OPERATORS)}")
        fn = getattr(jm, OPERATORS[name][0])
        num = {}
        for k in ("at", "radius", "amplitude", "angle", "factor"):
            if params.get(k) is not None:
                v = float(params[k])
                if not math.isfinite(v):
                    raise ValueError(f"{name}: {k}={params[k]!r} must be a finite number")
                num[k] = v
        if name == "scale":
            f = num.get("factor", 1.0)
            return fn(base, factor=f), dict(op=name, factor=f), None
        at = min(max(num.get("at", 0.5), 0.0), 1.0)
        center = np.asarray(jm.operators.medial_point(base, at), np.float64)
        kw = dict(center=center, radius=num.get("radius", 30.0), amplitude=num.get("amplitude", 1.0))
        edit = dict(op=name, at=at, center=_xy(center), radius=kw["radius"], amplitude=kw["amplitude"])
        if name in ("stretch", "taper"):
            lo, hi = (np.asarray(jm.operators.medial_point(base, min(max(at + s, 0.0), 1.0)), np.float64)
                      for s in (-0.02, 0.02))
            t = (hi - lo) / max(float(np.linalg.norm(hi - lo)), 1e-9)
            a = math.radians(num.get("angle", 0.0))
            # rotate the medial tangent by `angle`, counterclockwise as displayed ((row, col): up is -row)
            d = np.array([t[0] * math.cos(a) - t[1] * math.sin(a), t[1] * math.cos(a) + t[0] * math.sin(a)])
            kw["direction"] = d
            edit.update(angle=num.get("angle", 0.0), direction=_xy(d))
        return fn(base, **kw), edit, dict(center=_xy(center), radius=kw["radius"])

    def operator(self, params: dict):
        """Preview (and record) an operator edit from the open group's base; returns its region or None."""
        with self.lock:
            self._end_drag()
            group = f"op:{params.get('op')}:{self.serial}"
            base = self._base(group)
            target, edit, region = self.operator_call(base, params)
            self._push(self._actuate(base, target.rest), edit, group)
            return region

    # -- modes (sec. 3.4) -------------------------------------------------------------------------
    def _need_modes(self):
        if self.modes is None:
            raise ValueError(self.model_error or "no shape model: restart with --model MODEL to use the modes")
        return self.modes

    def mode(self, key, index, value):
        """Set mode ``index`` of region ``key`` to ``value`` standard deviations (clamped at +-3)."""
        with self.lock:
            self._end_drag()
            editor = self._need_modes()
            key = editor.check_key(key)
            group = f"mode:{key}:{self.serial}"
            if self.entries[self.i].group != group:
                self.overrides = {}
            base = self._base(group)
            v = float(value)
            if not math.isfinite(v):
                raise ValueError(f"mode value {value!r} must be a finite number of standard deviations")
            self.overrides[int(index)] = float(np.clip(v, -3.0, 3.0))
            rest = editor.target_rest(base, key, self.overrides)
            edit = dict(op="mode", key=list(key), values={str(k): v for k, v in sorted(self.overrides.items())})
            self._push(self._actuate(base, rest), edit, group)

    def sliders(self, key):
        """The current shape's weights (in sd, unclamped) of region ``key``'s modes."""
        with self.lock:
            return self._need_modes().sliders(self.entries[self.i].mesh, key)

    # -- fit --------------------------------------------------------------------------------------
    def fit(self, use_model: bool = False) -> dict:
        """Fit from the current shape (``jm.segment`` with :func:`local_fit_options`); returns the fit's edit."""
        import jaxmesh as jm

        with self.lock:
            self._end_drag()
            self._close()
            mesh = self.entries[self.i].mesh
            mask = jm.rasterize(mesh, self.doc.image.shape)
            if not np.asarray(mask).any():
                raise ValueError("the mesh covers no pixel of the image; undo the last edits before fitting")
            kw = local_fit_options()
            if self.doc.pixel_mm is not None:  # the units contract: the fit's lengths in mm (its shift: 0.4 mm)
                kw["pixel_mm"] = float(self.doc.pixel_mm)
            if use_model:
                kw["model"] = self._need_modes().model
            _, fitted, info = jm.segment(self.doc.image, mask, init_mesh=mesh, **kw)
            if not np.all(np.isfinite(np.asarray(fitted.x))):
                raise ValueError("the fit returned NaN positions; undo and fit from a closer shape")
            edit = dict(op="fit", method=info.method, seconds=round(float(info.seconds), 3),
                        stages=[stage_record(s) for s in info.stages])
            self._push(fitted.at_rest(), edit)
            self._close()
            return edit

    # -- what the page sees -------------------------------------------------------------------------
    def measures(self, mesh=None) -> dict:
        """The live measures of ``mesh`` (default: the current one). The one call site of the measures."""
        return live_measures(self.mesh if mesh is None else mesh, pixel_mm=self.doc.pixel_mm)

    def morphometry(self, mesh=None) -> dict:
        """:func:`jaxmesh.measure` of ``mesh`` (default: the current one): the 100-point profile and the
        subdivisions, for each completed edit (a drag frame shows only :meth:`measures`, which is cheap).
        A mesh that cannot be measured (folded beyond its mask) gives ``{"error": message}``."""
        import jaxmesh as jm

        mesh = self.mesh if mesh is None else mesh
        try:
            return jm.measure(mesh, pixel_mm=self.doc.pixel_mm or 1.0, anterior="right",
                              shape=self.doc.image.shape).to_dict()
        except ValueError as e:
            return {"error": str(e).splitlines()[0]}

    def frame(self, phase: str) -> dict:
        """A drawing update: positions and measures (``phase``: drag, settle or actuate)."""
        with self.lock:
            return dict(type="frame", phase=phase, x=_xy(self.mesh.x), measures=self.measures())

    def topology(self) -> dict:
        """Springs, kinds, node roles, the outline's node order and the kinds' colours (jaxmesh.viz)."""
        from jaxmesh.viz import KIND_COLORS

        m = self.entries[0].mesh
        poly = np.concatenate([np.asarray(m.medial)[:1], np.asarray(m.left), np.asarray(m.medial)[-1:],
                               np.asarray(m.right)[::-1]])
        return dict(springs=np.asarray(m.springs).tolist(), kind=np.asarray(m.kind).tolist(),
                    medial=np.asarray(m.medial).tolist(), left=np.asarray(m.left).tolist(),
                    right=np.asarray(m.right).tolist(), polygon=poly.tolist(),
                    colors={str(int(k)): c for k, c in KIND_COLORS.items()},
                    kind_names={str(int(k)): k.name.lower().replace("_", " ") for k in KIND_COLORS})

    def state(self) -> dict:
        """Everything the page draws, as JSON-able values."""
        with self.lock:
            mesh = self.mesh
            out = dict(type="state", x=_xy(mesh.x), measures=self.measures(), morphometry=self.morphometry(mesh),
                       history=dict(index=self.i, length=len(self.entries),
                                    edits=[_label(e.edit) for e in self.entries],
                                    group=(self.entries[self.i].group or "").split(":")[0] or None),
                       physics=dict(dt=self.dt, **dataclasses.asdict(self.physics)),
                       model=None, model_error=self.model_error)
            if self.modes is not None:
                out["model"] = dict(catalogue=self.modes.catalogue(), feasibility=self.modes.feasibility(mesh),
                                    band=self.modes.thickness_band(mesh),
                                    n_levels=int(self.model.n_levels))
            return out


def _label(edit: dict) -> str:
    op = edit.get("op")
    if op == "open":
        return f"open {edit.get('what', '')}".strip()
    if op == "drag":
        return f"drag {edit['role']}"
    if op == "mode":
        return f"mode {edit['key'][0]} {edit['key'][1]}+{edit['key'][2]}"
    if op == "fit":
        return f"fit ({edit['method']})"
    if op == "scale":
        return f"scale x{edit['factor']:.3g}"
    return f"{op} K={edit.get('amplitude', 1.0):.3g}"
