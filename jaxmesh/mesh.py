"""The medial spring-mass mesh (paper sec. 2, Figs. 1, 2b and 9).

A :class:`Mesh` is an immutable pytree: every array is a leaf, so a mesh goes
through ``jax.jit``, ``jax.vmap`` and ``jax.grad`` unchanged, and
``dataclasses.replace(mesh, rest=...)`` makes a new mesh with some fields
replaced. Connectivity is integer array data (it gets no gradient, and a mesh
with the same sizes reuses a compiled program); the only static field is the
optional :class:`Ladder` layout descriptor, which selects the slice-based fast
path in the dynamics.

Coordinates are ``(row, col)`` pixels, like scikit-image. Walking along the
medial axis with unit tangent ``t = (t_row, t_col)``, "left" is always
``n = (-t_col, t_row)``: the tangent rotated by +90 degrees counterclockwise as
the image is displayed (from +col toward -row).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import weakref
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .geometry import TINY, concrete, default_float, safe_norm, to_device

__all__ = ["Ladder", "Mesh", "SpringKind", "is_concrete", "ladder_groups", "ladder_springs", "make_mesh"]


class SpringKind(enum.IntEnum):
    """Spring kinds of the medial mesh (paper sec. 3.2 and Fig. 9).

    STRETCH connects consecutive medial nodes; BEND is a hinge between
    non-consecutive medial nodes (k to k+2); THICKNESS_LEFT / THICKNESS_RIGHT
    connect a medial node to its boundary node on each side; BOUNDARY connects
    consecutive boundary nodes on one side; SHEAR (cross) springs connect a
    medial node to the neighbouring boundary nodes, for structural integrity.
    """

    STRETCH = 0
    BEND = 1
    THICKNESS_LEFT = 2
    THICKNESS_RIGHT = 3
    BOUNDARY = 4
    SHEAR = 5


_FLOAT_FIELDS = ("x", "v", "mass", "rest", "ks", "kd")
_INT_FIELDS = ("springs", "kind", "medial", "left", "right")
_FIELDS = ("x", "v", "mass", "springs", "rest", "ks", "kd", "kind", "medial", "left", "right")
_VALUE_FIELDS = _FIELDS[2:]  # the fields with value checks (Mesh._check_values)

#: (field, shape of x, layout) -> weak reference to a jax array whose values passed that field's checks.
#: jax arrays are immutable, so the same array in a new mesh (``dataclasses.replace(mesh, x=...)``,
#: every step of a fit) need not be read back from the device again. An entry dies with its array.
_CHECKED: dict = {}


def _already_checked(key, leaf) -> bool:
    ref = _CHECKED.get(key)
    return ref is not None and ref() is leaf


def _mark_checked(key, leaf):
    if not isinstance(leaf, jax.Array):  # numpy arrays can be changed in place: checked every time
        return

    def forget(ref, key=key):
        if _CHECKED.get(key) is ref:
            del _CHECKED[key]

    _CHECKED[key] = weakref.ref(leaf, forget)


@dataclasses.dataclass(frozen=True)
class Ladder:
    """Static description of the regular medial ladder topology.

    Nodes are ordered ``medial (0..M-1), left (M..2M-1), right (2M..3M-1)`` and
    springs are grouped by kind in the order of :func:`ladder_springs`. When a
    mesh carries this descriptor the dynamics use contiguous slices instead of
    gather/scatter; the general path gives the same forces (tested to 1e-12).

    Parameters
    ----------
    n_medial : int
        Number of medial nodes M (>= 2).
    kinds : tuple of SpringKind
        Which spring kinds are present, in canonical order.
    """

    n_medial: int
    kinds: tuple[int, ...]

    def __post_init__(self):
        if int(self.n_medial) < 2:
            raise ValueError(f"Ladder n_medial={self.n_medial} is too small; use n_medial >= 2")
        bad = [k for k in self.kinds if k not in tuple(SpringKind)]
        if bad:
            raise ValueError(f"Ladder kinds contain unknown spring kinds {bad}; use jm.SpringKind values")
        ordered = tuple(int(k) for k in SpringKind if k in set(int(k) for k in self.kinds))
        object.__setattr__(self, "n_medial", int(self.n_medial))
        object.__setattr__(self, "kinds", ordered)


def ladder_groups(n_medial: int, kinds=tuple(SpringKind)) -> list[tuple[int, int, int, int, int, int]]:
    """Canonical spring groups of the medial ladder, as node-block slices.

    Nodes are ordered in three blocks of M: medial (block 0), left (block 1) and
    right (block 2). Each group is ``(kind, block_i, start_i, block_j, start_j,
    count)``: springs ``(block_i*M + start_i + k, block_j*M + start_j + k)`` for
    ``k < count``. The canonical order is: stretch ``m_k - m_{k+1}``; bend
    ``m_k - m_{k+2}``; thickness left ``m_k - l_k``; thickness right ``m_k - r_k``;
    boundary ``l_k - l_{k+1}`` then ``r_k - r_{k+1}``; shear ``m_k - l_{k+1}``,
    ``l_k - m_{k+1}``, ``m_k - r_{k+1}``, ``r_k - m_{k+1}``.
    """
    m = int(n_medial)
    kinds = set(int(k) for k in kinds)
    table = [
        (SpringKind.STRETCH, 0, 0, 0, 1, m - 1),
        (SpringKind.BEND, 0, 0, 0, 2, m - 2),
        (SpringKind.THICKNESS_LEFT, 0, 0, 1, 0, m),
        (SpringKind.THICKNESS_RIGHT, 0, 0, 2, 0, m),
        (SpringKind.BOUNDARY, 1, 0, 1, 1, m - 1),
        (SpringKind.BOUNDARY, 2, 0, 2, 1, m - 1),
        (SpringKind.SHEAR, 0, 0, 1, 1, m - 1),
        (SpringKind.SHEAR, 1, 0, 0, 1, m - 1),
        (SpringKind.SHEAR, 0, 0, 2, 1, m - 1),
        (SpringKind.SHEAR, 2, 0, 0, 1, m - 1),
    ]
    return [(int(k), *rest) for k, *rest in table if int(k) in kinds and rest[-1] > 0]


def ladder_springs(n_medial: int, kinds=tuple(SpringKind)) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Canonical spring groups of the medial ladder as ``(kind, i, j)`` node-index arrays.

    See :func:`ladder_groups` for the order.
    """
    m = int(n_medial)
    out = []
    for kind, bi, si, bj, sj, count in ladder_groups(m, kinds):
        k = np.arange(count, dtype=np.int32)
        out.append((kind, bi * m + si + k, bj * m + sj + k))
    return out


@functools.lru_cache(maxsize=64)
def ladder_table(n_medial: int, kinds: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Cached (S, 2) springs and (S,) kinds of a ladder (read-only arrays)."""
    groups = ladder_springs(n_medial, kinds)
    springs = np.concatenate([np.stack([i, j], 1) for _, i, j in groups]).astype(np.int32)
    kind = np.concatenate([np.full(len(i), k, np.int32) for k, i, _ in groups])
    springs.flags.writeable = False
    kind.flags.writeable = False
    return springs, kind


def _is_array(a: Any) -> bool:
    return isinstance(a, (np.ndarray, jax.Array))


#: True when no leaf of the trees given is a JAX tracer (value checks are allowed): :func:`jaxmesh.geometry.concrete`.
is_concrete = concrete


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A medial spring-mass mesh (paper sec. 2).

    Attributes
    ----------
    x, v : (N, 2) float
        Node positions and velocities, ``(row, col)`` pixels and pixels per unit time.
    mass : (N,) float
        Node masses m_i > 0.
    springs : (S, 2) int
        Terminal node indices ``(i, j)`` of each spring s_ij.
    rest : (S,) float
        Rest lengths r_ij >= 0, pixels.
    ks, kd : (S,) float
        Hooke's spring constant and damping constant of each spring (eq. 2), >= 0.
    kind : (S,) int
        :class:`SpringKind` of each spring.
    medial, left, right : (M,), (L,), (R,) int
        Node indices of the medial and the left/right boundary nodes, each ordered
        along the medial axis from ``medial[0]`` to ``medial[-1]``.
    layout : Ladder or None, static
        Optional descriptor of the regular ladder topology (fast path).

    Construction validates the mesh: wrong shapes, spring indices out of range,
    self-springs, duplicate springs, mass <= 0, or negative rest length,
    stiffness or damping raise a ValueError naming the field. Shape checks allow
    leading batch axes (a stacked batch for ``vmap``); value checks run only on
    concrete arrays, never on tracers. JAX's own rebuilding of the pytree (the outputs of
    ``jit``, ``tree_map``) does not check again (a check reads every value back from the device).

    Examples
    --------
    >>> import dataclasses, jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=11)
    >>> longer = dataclasses.replace(mesh, rest=1.1 * mesh.rest)
    """

    x: Any
    v: Any
    mass: Any
    springs: Any
    rest: Any
    ks: Any
    kd: Any
    kind: Any
    medial: Any
    left: Any
    right: Any
    layout: Ladder | None = dataclasses.field(default=None, metadata=dict(static=True))

    def __post_init__(self):
        # JAX rebuilds pytrees through the constructor with arbitrary leaves
        # (tracers, None, sentinels, batched arrays), so only check real arrays.
        for name in _FIELDS:
            val = getattr(self, name)
            if isinstance(val, (list, tuple)):
                object.__setattr__(self, name, np.asarray(val))
        if not all(_is_array(getattr(self, n)) for n in _FIELDS):
            return
        if any(getattr(self, n).dtype == jax.dtypes.float0 for n in _FIELDS):
            return  # a tangent / cotangent of a mesh (autodiff), not a mesh
        self._check_shapes()
        if is_concrete(*(getattr(self, n) for n in _FIELDS)):
            self._check_values()

    # -- validation -----------------------------------------------------------------
    def _check_shapes(self):
        x = self.x
        if x.ndim < 2 or x.shape[-1] != 2:
            raise ValueError(f"Mesh field 'x' has shape {x.shape}; expected (N, 2) (row, col) positions")
        batch, n = x.shape[:-2], x.shape[-2]
        s = self.springs.shape[-2] if self.springs.ndim >= 2 else None
        want = {
            "v": batch + (n, 2),
            "mass": batch + (n,),
            "springs": batch + (s, 2),
            "rest": batch + (s,),
            "ks": batch + (s,),
            "kd": batch + (s,),
            "kind": batch + (s,),
        }
        for name, shape in want.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(
                    f"Mesh field '{name}' has shape {got}; expected {shape} for {n} nodes"
                    + (f" and {s} springs" if s is not None else " and (S, 2) springs")
                )
        for name in ("medial", "left", "right"):
            got = getattr(self, name).shape
            if len(got) != len(batch) + 1 or got[:-1] != batch:
                raise ValueError(f"Mesh field '{name}' has shape {got}; expected {batch + ('K',)} node indices")
        for name in _INT_FIELDS:
            if not jnp.issubdtype(getattr(self, name).dtype, jnp.integer):
                raise ValueError(
                    f"Mesh field '{name}' has dtype {getattr(self, name).dtype}; expected an integer array"
                )
        for name in _FLOAT_FIELDS:
            if not jnp.issubdtype(getattr(self, name).dtype, jnp.floating):
                raise ValueError(
                    f"Mesh field '{name}' has dtype {getattr(self, name).dtype}; expected a floating array"
                )
        if self.layout is not None and not batch:
            m = self.layout.n_medial
            ns = len(ladder_table(m, self.layout.kinds)[0])
            if n != 3 * m or s != ns:
                raise ValueError(
                    f"Mesh layout {self.layout} needs {3 * m} nodes and {ns} springs, got {n} and {s}; "
                    "use layout=None for a general topology"
                )

    def _check_values(self):
        n = self.x.shape[-2]
        # the positions and velocities have no value checks; a field whose (immutable) jax array passed
        # them in another mesh of the same shape is not read back again (no wait on the device)
        keys = {f: (f, self.x.shape, self.layout if f == "springs" else None) for f in _VALUE_FIELDS}
        todo = [f for f in _VALUE_FIELDS if not _already_checked(keys[f], getattr(self, f))]
        if not todo:
            return
        host = dict(zip(todo, jax.device_get(tuple(getattr(self, f) for f in todo))))
        self._check_host_values(host, n)
        for f in todo:
            _mark_checked(keys[f], getattr(self, f))

    def _check_host_values(self, host, n):
        """The value checks of the fields in ``host`` (name -> numpy array), for ``n`` nodes."""
        if "mass" in host:
            mass = np.asarray(host["mass"])
            if not np.all(mass > 0):
                raise ValueError(f"Mesh field 'mass' must be > 0 everywhere; smallest value is {mass.min()!r}")
        for name in ("rest", "ks", "kd"):
            if name not in host:
                continue
            a = np.asarray(host[name])
            if not np.all(np.isfinite(a)) or (a.size and a.min() < 0):
                bad = a[~np.isfinite(a)][:1] if not np.all(np.isfinite(a)) else [a.min()]
                raise ValueError(f"Mesh field '{name}' must be finite and >= 0; found {bad[0]!r}")
        springs = np.asarray(host["springs"]) if "springs" in host else None
        if springs is not None and springs.size:
            if springs.min() < 0 or springs.max() >= n:
                raise ValueError(
                    f"Mesh field 'springs' has node index {springs.min() if springs.min() < 0 else springs.max()} "
                    f"out of range for {n} nodes; indices must be in [0, {n - 1}]"
                )
            flat = springs.reshape(-1, springs.shape[-2], 2).astype(np.int64)
            for sp in flat:
                self_loop = sp[:, 0] == sp[:, 1]
                if self_loop.any():
                    k = int(np.argmax(self_loop))
                    raise ValueError(
                        f"Mesh field 'springs' row {k} connects node {sp[k, 0]} to itself; remove self-springs"
                    )
                key = np.sort(np.minimum(sp[:, 0], sp[:, 1]) * n + np.maximum(sp[:, 0], sp[:, 1]))
                dup = np.flatnonzero(key[1:] == key[:-1])
                if dup.size:
                    a, b = divmod(int(key[dup[0]]), n)
                    raise ValueError(
                        f"Mesh field 'springs' has duplicate springs between nodes {a} and "
                        f"{b}; each node pair may be connected once"
                    )
        kind = np.asarray(host.get("kind", np.zeros(0, np.int32)))
        if kind.size and (kind.min() < 0 or kind.max() > max(SpringKind)):
            raise ValueError(f"Mesh field 'kind' has value {kind.max()!r} outside jm.SpringKind (0..5)")
        for name in ("medial", "left", "right"):
            if name not in host:
                continue
            idx = np.asarray(host[name])
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise ValueError(f"Mesh field '{name}' has node indices outside [0, {n - 1}]")
        if springs is not None and self.layout is not None and self.x.ndim == 2:
            want = ladder_table(self.layout.n_medial, self.layout.kinds)[0]
            if not np.array_equal(springs, want):
                raise ValueError(
                    "Mesh field 'springs' does not match its Ladder layout; "
                    "pass layout=None when changing the connectivity"
                )

    # -- convenience ------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        """Number of nodes N."""
        return self.x.shape[-2]

    @property
    def n_springs(self) -> int:
        """Number of springs S."""
        return self.springs.shape[-2]

    @property
    def dtype(self):
        """Floating dtype of the positions."""
        return self.x.dtype

    def lengths(self):
        """Current spring lengths ``|x_i - x_j|``, (S,) pixels (zero-safe)."""
        if is_concrete(self.x, self.springs):  # numpy on concrete meshes (no compiled program per call)
            x, sp = np.asarray(self.x), np.asarray(self.springs)
            d = (x[..., sp[..., 0], :] - x[..., sp[..., 1], :]).astype(np.float64)
            h = np.sum(d * d, axis=-1)
            return to_device(np.where(h > TINY, np.sqrt(np.where(h > TINY, h, 1.0)), 0.0), x.dtype)
        d = self.x[..., self.springs[..., 0], :] - self.x[..., self.springs[..., 1], :]
        return safe_norm(d, axis=-1)

    def at_rest(self) -> Mesh:
        """The same mesh with rest lengths set to the current spring lengths and v = 0."""
        return dataclasses.replace(self, rest=self.lengths(), v=jnp.zeros_like(self.v))

    def outline_index(self):
        """Node indices of the closed outline ``medial[0], left..., medial[-1], right reversed...``, (P,) int.

        The one definition of the boundary polygon's order: :meth:`boundary_polygon`, the image
        terms' polygon samples, :func:`jaxmesh.rasterize` and the measures all use it. A numpy array
        for a concrete mesh (its callers index with it in numpy), a JAX array under a trace.
        """
        parts = (self.medial, self.left, self.right)
        xp = np if is_concrete(parts) else jnp
        med, left, right = (xp.asarray(a) for a in parts)
        return xp.concatenate([med[..., :1], left, med[..., -1:], right[..., ::-1]], axis=-1)

    def boundary_polygon(self):
        """Closed outline ``medial[0], left..., medial[-1], right reversed...``, (P, 2) (row, col)."""
        idx = self.outline_index()
        if is_concrete(self.x, idx):
            x, i = np.asarray(self.x), np.asarray(idx)
            return to_device(x[..., i, :] if x.ndim == 2 else np.take_along_axis(x, i[..., None], -2))
        return self.x[..., idx, :] if self.x.ndim == 2 else jnp.take_along_axis(self.x, idx[..., None], -2)

    def astype(self, dtype) -> Mesh:
        """The same mesh with every floating field cast to ``dtype``."""
        return dataclasses.replace(self, **{n: jnp.asarray(getattr(self, n), dtype) for n in _FLOAT_FIELDS})


def _mesh_flatten_with_keys(mesh):
    return tuple((jax.tree_util.GetAttrKey(n), getattr(mesh, n)) for n in _FIELDS), mesh.layout


def _mesh_flatten(mesh):
    return tuple(getattr(mesh, n) for n in _FIELDS), mesh.layout


def _mesh_unflatten(layout, leaves):
    """A Mesh from JAX's pytree machinery (jit outputs, tree_map, vmap): the leaves are set without the
    constructor's checks, which would read back every array of every intermediate mesh (about 2 ms each)."""
    mesh = object.__new__(Mesh)
    for name, leaf in zip(_FIELDS, leaves, strict=True):
        object.__setattr__(mesh, name, leaf)
    object.__setattr__(mesh, "layout", layout)
    return mesh


jax.tree_util.register_pytree_with_keys(Mesh, _mesh_flatten_with_keys, _mesh_unflatten, _mesh_flatten)


def make_mesh(
    x,
    springs,
    *,
    kind,
    rest=None,
    ks=1.0,
    kd=0.0,
    mass=1.0,
    v=None,
    medial=(),
    left=(),
    right=(),
    dtype=None,
    layout=None,
) -> Mesh:
    """Build a :class:`Mesh` from array-likes, broadcasting scalar parameters.

    Parameters
    ----------
    x : (N, 2) array-like, (row, col) pixels
    springs : (S, 2) int array-like
    kind : int or (S,) int array-like of :class:`SpringKind`
    rest : (S,) or None
        Rest lengths; by default the current spring lengths (the mesh is at rest).
    ks, kd, mass : float or array-like
        Broadcast to (S,), (S,) and (N,).
    v : (N, 2) or None
        Velocities, zero by default.
    medial, left, right : int array-likes
        Node roles, ordered along the medial axis.
    dtype : floating dtype or None
        Defaults to JAX's default float (float32 unless x64 is enabled).
    """
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    x = jnp.asarray(x, dtype)
    springs = jnp.asarray(np.asarray(springs, dtype=np.int64).reshape(-1, 2), jnp.int32)
    n, s = x.shape[0], springs.shape[0]
    if rest is None:
        d = np.asarray(x)[np.asarray(springs[:, 0])] - np.asarray(x)[np.asarray(springs[:, 1])]
        rest = np.sqrt(np.sum(d * d, axis=-1))
    return Mesh(
        x=x,
        v=jnp.zeros_like(x) if v is None else jnp.asarray(v, dtype),
        mass=jnp.broadcast_to(jnp.asarray(mass, dtype), (n,)),
        springs=springs,
        rest=jnp.broadcast_to(jnp.asarray(rest, dtype), (s,)),
        ks=jnp.broadcast_to(jnp.asarray(ks, dtype), (s,)),
        kd=jnp.broadcast_to(jnp.asarray(kd, dtype), (s,)),
        kind=jnp.broadcast_to(jnp.asarray(kind, jnp.int32), (s,)),
        medial=jnp.asarray(np.asarray(medial, dtype=np.int64), jnp.int32),
        left=jnp.asarray(np.asarray(left, dtype=np.int64), jnp.int32),
        right=jnp.asarray(np.asarray(right, dtype=np.int64), jnp.int32),
        layout=layout,
    )
