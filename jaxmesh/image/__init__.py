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

All coordinates are (row, col) pixels. Modules: :mod:`.preprocess` (numpy), :mod:`.field` (the
C1 fields), :mod:`.terms` (the force terms).
"""

from .field import FIELD_BUCKET as FIELD_BUCKET
from .field import STIFFNESS_REACH as STIFFNESS_REACH
from .field import ImageField as ImageField
from .field import bucket_size as bucket_size
from .field import image_force as image_force
from .field import image_potential as image_potential
from .field import intensity_field as intensity_field
from .field import intensity_from_smoothed as intensity_from_smoothed
from .field import region_field as region_field
from .field import region_from_smoothed as region_from_smoothed
from .preprocess import as_image as as_image
from .preprocess import binarize as binarize
from .preprocess import estimate_polarity as estimate_polarity
from .preprocess import normalize_image as normalize_image
from .preprocess import smooth as smooth
from .terms import EdgeForce as EdgeForce
from .terms import MedialRidgeForce as MedialRidgeForce
from .terms import PolarityEdgeForce as PolarityEdgeForce
from .terms import PolygonEdgeForce as PolygonEdgeForce
from .terms import RegionForce as RegionForce
from .terms import boundary_nodes as boundary_nodes
from .terms import polygon_samples as polygon_samples

__all__ = [
    "EdgeForce", "FIELD_BUCKET", "ImageField", "MedialRidgeForce", "PolarityEdgeForce", "PolygonEdgeForce",
    "RegionForce", "STIFFNESS_REACH", "as_image", "binarize", "boundary_nodes", "bucket_size", "estimate_polarity",
    "image_force", "image_potential", "intensity_field", "intensity_from_smoothed", "normalize_image",
    "polygon_samples", "region_field", "region_from_smoothed", "smooth",
]
