"""Image forces (paper eq. 3): smoothing, the gradient-magnitude potential, C1 sampling.

Precomputation (data-dependent, numpy/scikit-image, outside jit):

* :func:`normalize_image` maps intensities to [0, 1] by robust percentiles, so
  contrast, offset and bit depth (8-bit, 16-bit, float) do not change ``k_ext``;
* :func:`smooth` is the Gaussian smoothing ``I_s`` of width ``sigma`` px;
* :func:`image_potential` builds ``P = ||grad I_s||``, divided by its 99th
  percentile so that ``P`` is O(1) on any image, and samples it in JAX.

Sampling (pure JAX, differentiable with respect to positions): an
:class:`ImageField` holds one or more channels and interpolates them with Keys'
cubic convolution kernel (a = -1/2), which is C1: values and first derivatives
are continuous across pixel boundaries (plain bilinear is only C0, which breaks
Newton solves, implicit gradients and finite-difference tests). Outside the
image, positions are clamped to the border: the field is constant there and
exerts no force.

Force terms for :func:`jaxmesh.simulate` (``forces=(...)``):

* :class:`EdgeForce`: paper eq. 3 exactly, ``f_i = k_ext grad P(x_i)`` at the
  chosen nodes (by default the boundary nodes, tips included);
* :class:`PolygonEdgeForce`: eq. 3 sampled densely along the boundary polygon
  (about one point per px of arc length) and distributed to the two nodes of
  each edge: the force is ``-grad`` of ``E = -k_ext sum_s w_s P(p_s)``;
* :class:`PolarityEdgeForce`: the polarity-aware variant. ``P`` has two ridges
  along a thin bright band such as the corpus callosum, and a node a few px off
  can lock onto the wrong one. This uses the signed derivative of ``I_s``
  along the polygon's outward normal: ``E = k_ext sum_s w_s * polarity *
  (grad I_s(p_s) . n_out)``, minimised where the intensity falls (bright
  inside, polarity +1) or rises (dark inside, polarity -1) outward;
* :class:`MedialRidgeForce`: optional attraction of medial nodes to the ridge of
  the (polarity-signed) smoothed intensity, ``f = k_med * polarity * grad I_s``;
* :class:`RegionForce`: a region term beyond the paper (Chan-Vese-like):
  ``E = -k_reg integral over the mesh of f``, ``f = polarity (I_s - tau) /
  contrast``, so the mesh grows over pixels brighter than ``tau`` and shrinks
  off darker ones. The area integral is a boundary integral (divergence
  theorem, ``integral f dA = contour integral G n_row ds`` with ``dG/drow = f``),
  evaluated on the same polygon samples, so it costs no more than an edge term.

All coordinates are (row, col) pixels.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from skimage.filters import gaussian

from .forces import perp

__all__ = [
    "EdgeForce",
    "ImageField",
    "MedialRidgeForce",
    "PolarityEdgeForce",
    "PolygonEdgeForce",
    "RegionForce",
    "region_field",
    "boundary_nodes",
    "estimate_polarity",
    "image_force",
    "image_potential",
    "intensity_field",
    "normalize_image",
    "polygon_samples",
    "smooth",
]


# ------------------------------------------------------------------------------------------
# precomputation (numpy)
# ------------------------------------------------------------------------------------------
def _as_image(image, name="image") -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[-1] in (3, 4):
        rgb = a[..., :3].astype(np.float64)
        a = rgb @ np.array([0.2125, 0.7154, 0.0721])  # luminance, as skimage.color.rgb2gray
    if a.ndim != 2:
        raise ValueError(f"{name} has shape {a.shape}; expected a 2-D grayscale (H, W) or RGB (H, W, 3) image")
    if min(a.shape) < 4:
        raise ValueError(f"{name} has shape {a.shape}; it must be at least 4 x 4 pixels")
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise ValueError(f"{name} has dtype {a.dtype}; expected numbers")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains {int(np.sum(~np.isfinite(a)))} NaN/inf pixels; fill or mask them first")
    return a


def normalize_image(image, *, lo: float = 0.5, hi: float = 99.5) -> np.ndarray:
    """Intensities mapped to [0, 1] by the ``lo``/``hi`` percentiles (then clipped).

    Makes ``k_ext`` independent of contrast, offset and bit depth. A constant
    image maps to all zeros (it has no edges).

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array-like
        Any numeric dtype; RGB is converted to luminance.

    Returns
    -------
    (H, W) float64
    """
    a = _as_image(image)
    p0, p1 = np.percentile(a, [lo, hi])
    if p1 - p0 <= 1e-12 * max(1.0, abs(p1)):
        return np.zeros_like(a)
    return np.clip((a - p0) / (p1 - p0), 0.0, 1.0)


def smooth(image, sigma: float) -> np.ndarray:
    """Gaussian-smoothed image ``I_s`` (paper eq. 3), ``sigma`` in pixels (0 = no smoothing)."""
    sigma = float(sigma)
    if not np.isfinite(sigma) or sigma < 0:
        raise ValueError(f"sigma={sigma!r} must be finite and >= 0 (pixels)")
    a = _as_image(image)
    if sigma == 0:
        return a
    return gaussian(a, sigma=sigma, mode="nearest", preserve_range=True)


def _grad(a):
    gr, gc = np.gradient(a)
    return gr, gc


# ------------------------------------------------------------------------------------------
# C1 sampling (JAX)
# ------------------------------------------------------------------------------------------
def _keys_weights(t):
    """Keys (a = -1/2) cubic convolution weights for taps at -1, 0, 1, 2 given frac t in [0, 1)."""
    t2, t3 = t * t, t * t * t
    w0 = -0.5 * t3 + t2 - 0.5 * t
    w1 = 1.5 * t3 - 2.5 * t2 + 1.0
    w2 = -1.5 * t3 + 2.0 * t2 + 0.5 * t
    w3 = 0.5 * t3 - 0.5 * t2
    return jnp.stack([w0, w1, w2, w3], axis=-1)


def _keys_derivatives(t):
    """First and second derivatives in t of the Keys weights, (..., 4) each."""
    t2 = t * t
    d1 = jnp.stack([-1.5 * t2 + 2.0 * t - 0.5, 4.5 * t2 - 5.0 * t, -4.5 * t2 + 4.0 * t + 0.5, 1.5 * t2 - t], axis=-1)
    d2 = jnp.stack([-3.0 * t + 2.0, 9.0 * t - 5.0, -9.0 * t + 4.0, 3.0 * t - 1.0], axis=-1)
    return d1, d2


#: Sub-pixel lattice (per axis, in each cell) on which :meth:`ImageField.derivative_bounds` samples.
_BOUND_LATTICE = 5

#: Image force terms bound their stiffness by the field's curvature within this many px of the
#: mesh's bounding box (where the mesh is and moves in a typical run), not over the whole image,
#: whose strongest edges may lie far away. A mesh that travels further can meet stiffer edges
#: than the bound saw; :func:`jaxmesh.simulate`'s energy check after the scan covers that.
STIFFNESS_REACH = 8.0


@jax.jit
def _derivative_bounds(data, box):
    """Max of ``|grad u|`` and ``||Hessian u||_2`` of each channel's interpolant ``u`` over the cells in ``box``."""
    h, w = data.shape[-2] - 4, data.shape[-1] - 4
    rows = jnp.arange(h, dtype=data.dtype)[:, None]
    cols = jnp.arange(w, dtype=data.dtype)[None, :]
    # a cell (row, col) covers [row, row + 1] x [col, col + 1]
    inside = (rows + 1 >= box[0]) & (rows <= box[1]) & (cols + 1 >= box[2]) & (cols <= box[3])
    t = jnp.linspace(0.0, 1.0, _BOUND_LATTICE).astype(data.dtype)
    ts = jnp.stack(jnp.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2)

    def at(tt):
        w0r, w0c = _keys_weights(tt[0]), _keys_weights(tt[1])
        (w1r, w2r), (w1c, w2c) = _keys_derivatives(tt[0]), _keys_derivatives(tt[1])
        acc = {k: 0.0 for k in ("r", "c", "rr", "cc", "rc")}
        for a in range(4):
            for b in range(4):
                f = data[:, 1 + a:1 + a + h, 1 + b:1 + b + w]  # f at (row + a - 1, col + b - 1)
                acc["r"] = acc["r"] + w1r[a] * w0c[b] * f
                acc["c"] = acc["c"] + w0r[a] * w1c[b] * f
                acc["rr"] = acc["rr"] + w2r[a] * w0c[b] * f
                acc["cc"] = acc["cc"] + w0r[a] * w2c[b] * f
                acc["rc"] = acc["rc"] + w1r[a] * w1c[b] * f
        grad = jnp.sqrt(acc["r"] ** 2 + acc["c"] ** 2)
        hess = jnp.abs(0.5 * (acc["rr"] + acc["cc"])) + jnp.sqrt(0.25 * (acc["rr"] - acc["cc"]) ** 2 + acc["rc"] ** 2)
        return (jnp.max(jnp.where(inside[None], grad, 0.0), axis=(1, 2)),
                jnp.max(jnp.where(inside[None], hess, 0.0), axis=(1, 2)))

    grads, hessians = jax.lax.map(at, ts)
    return jnp.max(grads, axis=0), jnp.max(hessians, axis=0)


def _reach_box(x, reach=STIFFNESS_REACH):
    """(row_min, row_max, col_min, col_max) of (N, 2) positions, widened by ``reach`` px."""
    lo, hi = jnp.min(x, axis=0), jnp.max(x, axis=0)
    return jnp.stack([lo[0] - reach, hi[0] + reach, lo[1] - reach, hi[1] + reach])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ImageField:
    """Channels of an image, sampled with C1 cubic convolution at (row, col) points.

    Attributes
    ----------
    data : (C, H + 4, W + 4) float
        The channels, edge-padded by 2 px on each side (for the 4 x 4 kernel).
    scale : float
        The normaliser the potential was divided by (informational).
    """

    data: Any
    scale: Any = 1.0

    @classmethod
    def from_arrays(cls, *channels, dtype=None, scale=1.0) -> ImageField:
        """Build a field from (H, W) numpy arrays (padded here)."""
        stack = np.stack([np.asarray(c, np.float64) for c in channels])
        padded = np.pad(stack, ((0, 0), (2, 2), (2, 2)), mode="edge")
        dtype = jnp.dtype(dtype) if dtype is not None else jnp.zeros(()).dtype
        return cls(data=jnp.asarray(padded, dtype), scale=jnp.asarray(scale, dtype))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the underlying image."""
        return (self.data.shape[-2] - 4, self.data.shape[-1] - 4)

    def sample(self, pts):
        """Values of every channel at ``pts``.

        Parameters
        ----------
        pts : (..., 2) float, (row, col) pixels

        Returns
        -------
        (C, ...) float
        """
        pts = jnp.asarray(pts, self.data.dtype)
        h, w = self.shape
        flat = pts.reshape(-1, 2)
        r = jnp.clip(flat[:, 0], 0.0, h - 1.0)
        c = jnp.clip(flat[:, 1], 0.0, w - 1.0)
        r0, c0 = jnp.floor(r), jnp.floor(c)
        wr, wc = _keys_weights(r - r0), _keys_weights(c - c0)
        ri = r0.astype(jnp.int32)[:, None] + jnp.arange(-1, 3)[None, :] + 2
        ci = c0.astype(jnp.int32)[:, None] + jnp.arange(-1, 3)[None, :] + 2
        patch = self.data[:, ri[:, :, None], ci[:, None, :]]  # (C, P, 4, 4)
        vals = jnp.einsum("cpab,pa,pb->cp", patch, wr, wc)
        return vals.reshape((self.data.shape[0],) + pts.shape[:-1])

    def value(self, pts, channel: int = 0):
        """One channel at ``pts`` (..., 2) -> (...)."""
        return self.sample(pts)[channel]

    def derivative_bounds(self, box=None):
        """Largest gradient norm and Hessian norm of every interpolated channel.

        The exact first and second derivatives of the cubic-convolution
        interpolant, maximised over a 5 x 5 lattice of every pixel cell (the
        second derivative jumps at pixel boundaries: each cell's own polynomial
        is used up to its edges); a sampled maximum, tight in practice rather
        than a proof. They give the stiffness of the image force
        terms (``max_stiffness``), which :func:`jaxmesh.simulate` adds to its
        stability bound. Pure JAX: works on concrete and traced fields.

        Parameters
        ----------
        box : (4,) float or None
            ``(row_min, row_max, col_min, col_max)`` pixels: only cells meeting
            this box count; None takes the whole image.

        Returns
        -------
        grad : (C,) float
            ``max |grad u|``, channel units per px.
        hess : (C,) float
            ``max ||Hessian u||_2``, channel units per px^2.
        """
        if box is None:
            box = jnp.asarray([-jnp.inf, jnp.inf, -jnp.inf, jnp.inf], self.data.dtype)
        return _derivative_bounds(self.data, jnp.asarray(box, self.data.dtype))

    def reach_bounds(self, mesh):
        """:meth:`derivative_bounds` within :data:`STIFFNESS_REACH` px of the mesh's bounding box."""
        return self.derivative_bounds(_reach_box(jnp.asarray(mesh.x, self.data.dtype)))

    def gradient(self, pts, channel: int = 0):
        """Spatial gradient ``(d/drow, d/dcol)`` of one channel at ``pts`` (..., 2) -> (..., 2).

        The exact derivative of the C1 interpolant (autodiff), so it is
        continuous and consistent with :meth:`value`.
        """
        pts = jnp.asarray(pts, self.data.dtype)
        flat = pts.reshape(-1, 2)
        g = jax.vmap(jax.grad(lambda p: self.sample(p)[channel]))(flat)
        return g.reshape(pts.shape)


def image_potential(image, sigma: float = 2.0, *, normalize: bool = True, dtype=None) -> ImageField:
    """The potential ``P = ||grad I_s||`` of paper eq. 3 as an :class:`ImageField`.

    Parameters
    ----------
    image : (H, W) array-like
        Any numeric dtype (RGB is converted to gray).
    sigma : float
        Gaussian smoothing width, pixels.
    normalize : bool
        Normalise intensities (:func:`normalize_image`) and divide ``P`` by its
        99th percentile, so that ``k_ext`` means the same on images of
        different contrast, bit depth and size. A constant image gives P = 0.

    Returns
    -------
    ImageField
        One channel, ``P``.
    """
    a = normalize_image(image) if normalize else _as_image(image)
    gr, gc = _grad(smooth(a, sigma))
    p = np.sqrt(gr * gr + gc * gc)
    scale = 1.0
    if normalize:
        q = float(np.percentile(p, 99.0))
        scale = q if q > 1e-12 else 1.0
        p = p / scale
    return ImageField.from_arrays(p, dtype=dtype, scale=scale)


def intensity_field(image, sigma: float = 2.0, *, normalize: bool = True, dtype=None) -> ImageField:
    """``I_s`` and its derivatives as a 3-channel :class:`ImageField`: ``(I_s, dI_s/drow, dI_s/dcol)``.

    The derivative channels are precomputed (central differences of ``I_s``)
    and interpolated with the same C1 kernel, so the signed normal derivative
    used by :class:`PolarityEdgeForce` is itself C1. Derivatives are divided by
    the 99th percentile of ``||grad I_s||`` (as in :func:`image_potential`).
    """
    a = normalize_image(image) if normalize else _as_image(image)
    s = smooth(a, sigma)
    gr, gc = _grad(s)
    scale = 1.0
    if normalize:
        q = float(np.percentile(np.sqrt(gr * gr + gc * gc), 99.0))
        scale = q if q > 1e-12 else 1.0
    return ImageField.from_arrays(s, gr / scale, gc / scale, dtype=dtype, scale=scale)


def image_force(field: ImageField, x, k_ext):
    """Paper eq. 3: ``f_i = k_ext grad P(x_i)`` at points ``x`` (..., 2) (row, col) -> (..., 2)."""
    return k_ext * field.gradient(x)


def _dilate(mask, radius: int) -> np.ndarray:
    """Binary dilation by a disc of ``radius`` px (OpenCV; fast for large radii)."""
    import cv2

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(np.asarray(mask, np.uint8), k) > 0


def estimate_polarity(image, mask, *, ring: int = 3) -> float:
    """+1 if the object in ``mask`` is brighter than a ``ring``-px band around it, else -1.

    Parameters
    ----------
    image : (H, W) array-like
    mask : (H, W) bool array-like
        The (rough) initial object.
    """
    a = _as_image(image)
    m = np.asarray(mask).astype(bool)
    if m.shape != a.shape:
        raise ValueError(f"mask has shape {m.shape}; expected the image's shape {a.shape}")
    if not m.any() or m.all():
        raise ValueError("mask is empty or covers the whole image; polarity cannot be estimated")
    band = _dilate(m, ring) & ~m
    if not band.any():
        return 1.0
    return 1.0 if float(np.median(a[m])) >= float(np.median(a[band])) else -1.0


# ------------------------------------------------------------------------------------------
# force terms
# ------------------------------------------------------------------------------------------
def boundary_nodes(mesh) -> np.ndarray:
    """Default nodes that feel image forces: left and right boundary nodes plus both tips."""
    return np.unique(np.concatenate([np.asarray(mesh.left), np.asarray(mesh.right),
                                     np.asarray(mesh.medial)[[0, -1]]])).astype(np.int32)


def polygon_samples(mesh, *, spacing: float = 1.0, min_per_edge: int = 1, per_edge: int | None = None):
    """Fixed sampling of the boundary polygon at about ``spacing`` px of arc length.

    The polygon is ``medial[0], left..., medial[-1], right reversed...`` (closed).
    Returns ``(a, b, tau, w)``: sample ``s`` lies at ``(1 - tau_s) x[a_s] + tau_s
    x[b_s]`` on the edge from node ``a_s`` to ``b_s``; ``w_s = 1/n_edge`` so each
    edge carries the weight of one node. Counts come from the mesh's current
    edge lengths (numpy, outside jit), or are ``per_edge`` on every edge (a
    fixed sample count, so that meshes of one topology share one compiled
    program); the parametric positions then move with the nodes.
    """
    idx = np.concatenate([np.asarray(mesh.medial)[:1], np.asarray(mesh.left), np.asarray(mesh.medial)[-1:],
                          np.asarray(mesh.right)[::-1]]).astype(np.int32)
    x = np.asarray(mesh.x, np.float64)
    a, b = idx, np.roll(idx, -1)
    lengths = np.linalg.norm(x[b] - x[a], axis=1)
    if per_edge is not None:
        counts = np.full(len(a), max(1, int(per_edge)))
    else:
        counts = np.maximum(min_per_edge, np.ceil(lengths / float(spacing)).astype(int))
    aa = np.repeat(a, counts)
    bb = np.repeat(b, counts)
    tau = np.concatenate([(np.arange(n) + 0.5) / n for n in counts])
    w = np.repeat(1.0 / counts, counts)
    return aa, bb, tau, w


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EdgeForce:
    """Paper eq. 3 at nodes: ``f_i = k_ext grad P(x_i)`` for ``i`` in ``nodes``.

    Build with :meth:`create`; by default ``nodes`` are the boundary nodes and
    both tips (:func:`boundary_nodes`).
    """

    field: ImageField
    k_ext: Any
    nodes: Any

    @classmethod
    def create(cls, field, mesh, *, k_ext=1.0, nodes=None):
        nodes = boundary_nodes(mesh) if nodes is None else np.asarray(nodes, np.int32)
        return cls(field=field, k_ext=jnp.asarray(k_ext, mesh.x.dtype), nodes=jnp.asarray(nodes))

    def __call__(self, x, v, t, mesh):
        pts = x[:, self.nodes].T
        f = image_force(self.field, pts, self.k_ext).astype(x.dtype)
        return jnp.zeros_like(x).at[:, self.nodes].add(f.T)

    def energy(self, x):
        """The potential of the force, ``E = -k_ext sum_i P(x_i)`` over ``nodes``, for (2, N) positions."""
        return -self.k_ext * jnp.sum(self.field.value(x[:, self.nodes].T))

    def max_stiffness(self, mesh):
        """Bound of the force's Jacobian norm, ``|k_ext| max ||Hessian P||`` (force per px).

        The max is taken within :data:`STIFFNESS_REACH` px of the mesh's bounding box.
        :func:`jaxmesh.simulate` adds it to the stiffest spring mode in its stability bound.
        """
        return jnp.abs(self.k_ext) * self.field.reach_bounds(mesh)[1][0]


def _node_load(mesh, a, b, tau, w):
    """Largest ``sum_s w_s c_i(s)`` over nodes i, c = 1 - tau at node a_s and tau at b_s.

    With the per-sample Hessians bounded by ``h``, the Jacobian of a polygon
    term ``sum_s w_s F(p_s)`` is bounded by ``h`` times this (block Gershgorin,
    since the two coefficients of a sample sum to 1).
    """
    n = mesh.x.shape[-2]
    load = jnp.zeros((n,), w.dtype).at[a].add(w * (1 - tau)).at[b].add(w * tau)
    return jnp.max(load)


def _polygon_points(x, a, b, tau):
    """(2, N) positions -> (P, 2) sample points on the polygon edges."""
    xa, xb = x[:, a], x[:, b]
    return (xa * (1 - tau)[None, :] + xb * tau[None, :]).T


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PolygonEdgeForce:
    """Eq. 3 sampled densely along the boundary polygon: ``-grad`` of ``-k_ext sum_s w_s P(p_s)``.

    Each sample ``p_s`` on the edge ``(a_s, b_s)`` passes ``k_ext w_s grad P(p_s)``
    to its two nodes with weights ``1 - tau_s`` and ``tau_s``. Build with
    :meth:`create` (sampling from :func:`polygon_samples`).
    """

    field: ImageField
    k_ext: Any
    a: Any
    b: Any
    tau: Any
    w: Any

    @classmethod
    def create(cls, field, mesh, *, k_ext=1.0, spacing=1.0, per_edge=None):
        a, b, tau, w = polygon_samples(mesh, spacing=spacing, per_edge=per_edge)
        dt = mesh.x.dtype
        return cls(field=field, k_ext=jnp.asarray(k_ext, dt), a=jnp.asarray(a), b=jnp.asarray(b),
                   tau=jnp.asarray(tau, dt), w=jnp.asarray(w, dt))

    def energy(self, x):
        """``E = -k_ext sum_s w_s P(p_s)`` for (2, N) positions."""
        return -self.k_ext * jnp.sum(self.w * self.field.value(_polygon_points(x, self.a, self.b, self.tau)))

    def __call__(self, x, v, t, mesh):
        return -jax.grad(self.energy)(x).astype(x.dtype)

    def max_stiffness(self, mesh):
        """Bound of the force's Jacobian norm, ``|k_ext| max ||Hessian P|| max_i load_i`` (force per px).

        The max is taken within :data:`STIFFNESS_REACH` px of the mesh's bounding box.
        """
        load = _node_load(mesh, self.a, self.b, self.tau, self.w)
        return jnp.abs(self.k_ext) * self.field.reach_bounds(mesh)[1][0] * load


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PolarityEdgeForce:
    """Polarity-aware edge force: ``-grad`` of ``E = k_ext sum_s w_s polarity (grad I_s(p_s) . n_out,s)``.

    ``n_out`` is the outward unit normal of the polygon edge carrying sample
    ``s`` (``perp`` of the edge direction: the polygon ``medial[0], left...,
    medial[-1], right reversed`` runs counterclockwise around the left side's
    normal). With ``polarity = +1`` (bright object) ``E`` is lowest where the
    intensity falls most steeply outward, so a node near the band's *inner*
    ridge of ``||grad I_s||`` is not trapped there. ``field`` is an
    :func:`intensity_field` (channels ``I_s, dI/drow, dI/dcol``).
    """

    field: ImageField
    k_ext: Any
    polarity: Any
    a: Any
    b: Any
    tau: Any
    w: Any

    @classmethod
    def create(cls, field, mesh, *, polarity=1.0, k_ext=1.0, spacing=1.0, per_edge=None):
        a, b, tau, w = polygon_samples(mesh, spacing=spacing, per_edge=per_edge)
        dt = mesh.x.dtype
        return cls(field=field, k_ext=jnp.asarray(k_ext, dt), polarity=jnp.asarray(polarity, dt),
                   a=jnp.asarray(a), b=jnp.asarray(b), tau=jnp.asarray(tau, dt), w=jnp.asarray(w, dt))

    def energy(self, x):
        pts = _polygon_points(x, self.a, self.b, self.tau)
        g = self.field.sample(pts)[1:]  # (2, P)
        e = x[:, self.b] - x[:, self.a]
        sq = jnp.sum(e * e, axis=0)
        ok = sq > 1e-20
        inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
        n_out = perp(e, axis=0) * inv[None, :]
        dn = jnp.sum(g * n_out, axis=0)
        return self.k_ext * self.polarity * jnp.sum(self.w * dn)

    def __call__(self, x, v, t, mesh):
        return -jax.grad(self.energy)(x).astype(x.dtype)

    def max_stiffness(self, mesh):
        """The field part of the force's Jacobian norm: ``|k_ext| max ||Hessian (n . grad I_s)|| max_i load_i``.

        The max is taken within :data:`STIFFNESS_REACH` px of the mesh's bounding
        box. This is the part that grows with ``k_ext`` and as ``sigma`` shrinks.
        The part from turning the edge normals (about ``k_ext |grad I_s| /
        |edge|``) is left out: it is large on very short edges, yet bounded
        in force (normals are unit vectors), so it does not make the
        dynamics diverge, and counting it would reject time steps that work.
        """
        hess = self.field.reach_bounds(mesh)[1]
        load = _node_load(mesh, self.a, self.b, self.tau, self.w)
        return jnp.abs(self.k_ext * self.polarity) * jnp.sqrt(hess[1] ** 2 + hess[2] ** 2) * load


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MedialRidgeForce:
    """Optional medial-feature force: ``f_i = k_med polarity grad I_s(x_i)`` on medial nodes.

    Pulls medial nodes up the intensity ridge of a bright band (polarity +1) or
    down a dark valley (-1); the tips are excluded by default because they sit
    on the boundary. ``field`` is an :func:`intensity_field`.
    """

    field: ImageField
    k_med: Any
    polarity: Any
    nodes: Any

    @classmethod
    def create(cls, field, mesh, *, k_med=0.5, polarity=1.0, include_tips=False):
        med = np.asarray(mesh.medial)
        nodes = med if include_tips else med[1:-1]
        dt = mesh.x.dtype
        return cls(field=field, k_med=jnp.asarray(k_med, dt), polarity=jnp.asarray(polarity, dt),
                   nodes=jnp.asarray(nodes.astype(np.int32)))

    def __call__(self, x, v, t, mesh):
        g = self.field.sample(x[:, self.nodes].T)[1:]  # (2, K)
        return jnp.zeros_like(x).at[:, self.nodes].add((self.k_med * self.polarity * g).astype(x.dtype))

    def max_stiffness(self, mesh):
        """Bound of the force's Jacobian norm, ``|k_med| max ||d(grad I_s)/dx||_F`` (force per px).

        The max is taken within :data:`STIFFNESS_REACH` px of the mesh's bounding box.
        """
        grad = self.field.reach_bounds(mesh)[0]
        return jnp.abs(self.k_med * self.polarity) * jnp.sqrt(grad[1] ** 2 + grad[2] ** 2)


def region_field(image, sigma: float, init_mask, *, polarity: float = 1.0, window: int = 12, dtype=None):
    """Field of the region term: channel 0 is ``G(r, c) = integral_{-1/2}^{r} f(rho, c) d rho``.

    ``f = polarity (I_s - tau) / contrast`` with ``tau`` the Otsu threshold of
    ``I_s`` within ``window`` px of the init mask (a local object/background
    split that tolerates a shifted init) and ``contrast`` the difference of the
    two classes' medians, so ``f`` is about +-1/2 on either side.

    Returns
    -------
    ImageField
        One channel, ``G`` (its row derivative is ``f``).
    """
    from skimage.filters import threshold_otsu

    a = normalize_image(image)
    s = smooth(a, sigma)
    m = np.asarray(init_mask).astype(bool)
    if m.shape != a.shape:
        raise ValueError(f"init mask has shape {m.shape}; expected the image's shape {a.shape}")
    roi = _dilate(m, int(window)) if m.any() else np.ones_like(m)
    vals = s[roi]
    tau = float(threshold_otsu(vals)) if np.ptp(vals) > 1e-12 else float(vals.mean())
    hi, lo = vals[vals > tau], vals[vals <= tau]
    contrast = float(np.median(hi) - np.median(lo)) if hi.size and lo.size else 1.0
    f = float(polarity) * (s - tau) / max(contrast, 1e-6)
    g = np.cumsum(f, axis=0) - 0.5 * f
    return ImageField.from_arrays(g, dtype=dtype, scale=contrast)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RegionForce:
    """Region term: ``-grad`` of ``E = -k_reg integral_mesh f dA`` (see :func:`region_field`).

    The area integral is evaluated as ``sum_s G(p_s) (-e_col,s) w_s`` over the
    polygon samples: the divergence theorem with the outward normal
    ``perp(e)`` of each edge ``e`` (the polygon runs counterclockwise as
    displayed). With ``f = 1`` it is the polygon's area.
    """

    field: ImageField
    k_reg: Any
    a: Any
    b: Any
    tau: Any
    w: Any

    @classmethod
    def create(cls, field, mesh, *, k_reg=1.0, spacing=1.0, per_edge=None):
        a, b, tau, w = polygon_samples(mesh, spacing=spacing, per_edge=per_edge)
        dt = mesh.x.dtype
        return cls(field=field, k_reg=jnp.asarray(k_reg, dt), a=jnp.asarray(a), b=jnp.asarray(b),
                   tau=jnp.asarray(tau, dt), w=jnp.asarray(w, dt))

    def integral(self, x):
        """``integral over the polygon of f dA`` for (2, N) positions."""
        g = self.field.value(_polygon_points(x, self.a, self.b, self.tau))
        e = x[:, self.b] - x[:, self.a]
        return jnp.sum(self.w * g * (-e[1]))

    def energy(self, x):
        return -self.k_reg * self.integral(x)

    def __call__(self, x, v, t, mesh):
        return -jax.grad(self.energy)(x).astype(x.dtype)
