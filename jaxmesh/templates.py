"""Synthetic medial meshes: the ribbon of paper Fig. 8a, an arch, and the structures of Fig. 1.

Every template is a regular medial *ladder*: M medial nodes, M left and M right
boundary nodes (nodes ``0..M-1``, ``M..2M-1``, ``2M..3M-1``), joined by the
spring kinds of paper Fig. 9. Built meshes are at rest (rest lengths equal the
current lengths, velocities zero) and carry a :class:`~jaxmesh.mesh.Ladder`
layout for the fast path.

Template defaults: ``ks = 10`` and ``kd = 1`` for every spring, ``mass = 1``
for every node (time in arbitrary units; with these, eq. 4 is stable up to
``dt`` of about 0.2 on a ribbon with 5-10 px spacing).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from .geometry import default_float, to_device
from .mesh import Ladder, Mesh, SpringKind, ladder_table

__all__ = ["STRUCTURES", "arch", "check_n_medial", "from_medial", "ribbon"]

K = SpringKind

#: Spring structures of paper Fig. 1, from the loosest to the full mesh. The
#: "thickness" structure (medial chain plus thickness springs) is a mechanism:
#: it can fold at every medial node. Each level adds one kind.
STRUCTURES: dict[str, tuple[int, ...]] = {
    "thickness": (K.STRETCH, K.THICKNESS_LEFT, K.THICKNESS_RIGHT),
    "boundary": (K.STRETCH, K.THICKNESS_LEFT, K.THICKNESS_RIGHT, K.BOUNDARY),
    "shear": (K.STRETCH, K.THICKNESS_LEFT, K.THICKNESS_RIGHT, K.BOUNDARY, K.SHEAR),
    "full": tuple(K),
}

DEFAULT_KS = 10.0
DEFAULT_KD = 1.0
DEFAULT_MASS = 1.0


def check_n_medial(n_medial):
    """``n_medial`` as an int, or a ValueError unless it is an int >= 3."""
    if isinstance(n_medial, bool) or not isinstance(n_medial, (int, np.integer)) or n_medial < 3:
        raise ValueError(f"n_medial={n_medial!r} must be an int >= 3")
    return int(n_medial)



def _kinds(structure) -> tuple[int, ...]:
    if isinstance(structure, str):
        if structure not in STRUCTURES:
            raise ValueError(f"structure={structure!r} is unknown; choose one of {sorted(STRUCTURES)}")
        return STRUCTURES[structure]
    kinds = tuple(int(k) for k in structure)
    bad = [k for k in kinds if k not in tuple(K)]
    if bad or not kinds:
        raise ValueError(f"structure={structure!r} must name SpringKind values or a preset {sorted(STRUCTURES)}")
    return kinds


def _per_kind(value, kind: np.ndarray, name: str) -> np.ndarray:
    if isinstance(value, Mapping):
        out = np.empty(kind.shape, np.float64)
        for k in np.unique(kind):
            if int(k) not in {int(q) for q in value}:
                raise ValueError(f"{name} mapping has no entry for {SpringKind(int(k)).name}")
            out[kind == k] = float({int(q): v for q, v in value.items()}[int(k)])
        return out
    v = float(value)
    return np.full(kind.shape, v)


def from_medial(
    medial,
    left,
    right,
    *,
    structure="full",
    ks=DEFAULT_KS,
    kd=DEFAULT_KD,
    mass=DEFAULT_MASS,
    dtype=None,
) -> Mesh:
    """Build a ladder mesh from medial and left/right boundary points.

    Parameters
    ----------
    medial, left, right : (M, 2) array-like, (row, col) pixels
        Node positions, each ordered along the medial axis. ``left`` must be on
        the side of ``n = (-t_col, t_row)`` for the medial tangent ``t``.
    structure : str or sequence of SpringKind
        A preset of :data:`STRUCTURES` (``"thickness"``, ``"boundary"``,
        ``"shear"``, ``"full"``) or the spring kinds to include.
    ks, kd : float or mapping {SpringKind: float}
        Hooke and damping constants (eq. 2), per kind if a mapping.
    mass : float or (3M,) array-like
        Node masses.
    dtype : floating dtype or None
        JAX's default float when None.

    Returns
    -------
    Mesh
        At rest, with a Ladder layout; nodes ordered medial, left, right.
    """
    med = np.asarray(medial, np.float64)
    lef = np.asarray(left, np.float64)
    rig = np.asarray(right, np.float64)
    if med.ndim != 2 or med.shape[1] != 2 or med.shape[0] < 2:
        raise ValueError(f"medial has shape {med.shape}; expected (M, 2) with M >= 2 (row, col) points")
    if lef.shape != med.shape or rig.shape != med.shape:
        raise ValueError(f"left {lef.shape} and right {rig.shape} must have the medial shape {med.shape}")
    m = med.shape[0]
    kinds = _kinds(structure)
    layout = Ladder(m, kinds)
    springs, kind = ladder_table(m, layout.kinds)
    x = np.concatenate([med, lef, rig])
    d = x[springs[:, 0]] - x[springs[:, 1]]
    rest = np.sqrt(np.sum(d * d, axis=1))
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    n = 3 * m
    mass = np.broadcast_to(np.asarray(mass, np.float64), (n,))
    return Mesh(
        x=to_device(x, dtype),
        v=to_device(np.zeros((n, 2)), dtype),
        mass=to_device(mass, dtype),
        springs=to_device(springs),
        rest=to_device(rest, dtype),
        ks=to_device(_per_kind(ks, kind, "ks"), dtype),
        kd=to_device(_per_kind(kd, kind, "kd"), dtype),
        kind=to_device(kind),
        medial=to_device(np.arange(0, m), np.int32),
        left=to_device(np.arange(m, 2 * m), np.int32),
        right=to_device(np.arange(2 * m, 3 * m), np.int32),
        layout=layout,
    )


def _tangent(psi):
    """Unit tangent at angle psi (radians, CCW as displayed, 0 = +col) in (row, col)."""
    return np.stack([-np.sin(psi), np.cos(psi)], axis=-1)


def _check_geometry(n_medial, length, width):
    if isinstance(n_medial, bool) or int(n_medial) != n_medial or n_medial < 2:
        raise ValueError(f"n_medial={n_medial!r} must be an int >= 2")
    if not np.isfinite(length) or length <= 0:
        raise ValueError(f"length={length!r} must be finite and > 0 (pixels)")
    if not np.isfinite(width) or width <= 0:
        raise ValueError(f"width={width!r} must be finite and > 0 (pixels, full width left to right)")


def ribbon(
    n_medial: int = 21,
    length: float = 200.0,
    width: float = 40.0,
    center: Sequence[float] = (128.0, 128.0),
    angle: float = 0.0,
    *,
    structure="full",
    ks=DEFAULT_KS,
    kd=DEFAULT_KD,
    mass=DEFAULT_MASS,
    dtype=None,
) -> Mesh:
    """A straight ribbon, the synthetic object of paper Fig. 8a.

    Parameters
    ----------
    n_medial : int
        Number of medial nodes M; the mesh has 3M nodes.
    length : float
        Medial axis length, pixels (``medial[0]`` to ``medial[-1]``).
    width : float
        Full width, left boundary to right boundary, pixels.
    center : (2,) float
        Centre, (row, col) pixels.
    angle : float
        Direction of the medial axis in radians, positive counterclockwise as
        displayed (from +col toward -row). ``angle=0`` lays the axis along +col,
        so the left nodes are on the -row side (above, as displayed).
    structure, ks, kd, mass, dtype
        See :func:`from_medial`. Defaults: ks = 10, kd = 1, mass = 1.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> mesh = jm.ribbon(n_medial=21, length=200.0, width=40.0, center=(128.0, 128.0), angle=0.0)
    >>> mesh.x.shape
    (63, 2)
    """
    _check_geometry(n_medial, length, width)
    m = int(n_medial)
    t = _tangent(float(angle))
    n = np.array([-t[1], t[0]])
    s = np.linspace(-length / 2, length / 2, m)[:, None]
    c = np.asarray(center, np.float64)
    med = c + s * t
    return from_medial(
        med, med + 0.5 * width * n, med - 0.5 * width * n, structure=structure, ks=ks, kd=kd, mass=mass,
        dtype=dtype,
    )


def arch(
    n_medial: int = 21,
    length: float = 200.0,
    width: float = 30.0,
    bend: float = np.pi / 2,
    center: Sequence[float] = (128.0, 128.0),
    angle: float = 0.0,
    *,
    taper: float = 0.0,
    structure="full",
    ks=DEFAULT_KS,
    kd=DEFAULT_KD,
    mass=DEFAULT_MASS,
    dtype=None,
) -> Mesh:
    """A curved (worm-shaped) ribbon: a circular arc of total turning angle ``bend``.

    The medial tangent turns counterclockwise (toward the left side) by
    ``bend`` radians from ``medial[0]`` to ``medial[-1]``; ``bend < 0`` turns
    clockwise. ``angle`` is the tangent direction at the arc's midpoint
    (radians, counterclockwise as displayed, 0 = +col). For ``bend > 0`` the
    centre of curvature is on the left side, so the arch bows toward the right
    side: with ``angle=0`` it sags toward +row; with ``angle=pi`` (axis running
    toward -col, like a corpus callosum from genu to splenium in ``np.rot90``
    view) it arches up toward -row, and its left side is the inferior one.
    ``taper`` in [0, 1) narrows the width linearly from ``medial[0]`` (full
    width) to ``medial[-1]`` (``(1 - taper) * width``).

    Parameters
    ----------
    n_medial, length, width, center, angle, structure, ks, kd, mass, dtype
        As in :func:`ribbon`; ``length`` is the arc length of the medial axis.
    bend : float
        Total turning angle of the medial tangent, radians.
    """
    _check_geometry(n_medial, length, width)
    if not 0.0 <= taper < 1.0:
        raise ValueError(f"taper={taper!r} must be in [0, 1)")
    m = int(n_medial)
    s = np.linspace(0.0, 1.0, m)
    psi = float(angle) + float(bend) * (s - 0.5)
    # integrate the tangent exactly for a circular arc (straight line when bend = 0)
    fine = np.linspace(0.0, 1.0, 40 * (m - 1) + 1)
    psi_f = float(angle) + float(bend) * (fine - 0.5)
    tf = _tangent(psi_f)
    seg = 0.5 * (tf[1:] + tf[:-1]) * (length / (len(fine) - 1))
    curve = np.concatenate([np.zeros((1, 2)), np.cumsum(seg, axis=0)])[:: 40]
    curve = curve - curve.mean(axis=0) + np.asarray(center, np.float64)
    t = _tangent(psi)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    half = 0.5 * width * (1.0 - taper * s)[:, None]
    return from_medial(
        curve, curve + half * n, curve - half * n, structure=structure, ks=ks, kd=kd, mass=mass, dtype=dtype
    )
