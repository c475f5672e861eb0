"""Mesh generation from segmented masks, and rasterization back to masks (paper sec. 4, Fig. 16).

:func:`mesh_from_mask` follows the pipeline of paper section 4 and Fig. 16:

1. **Clean-up.** The mask is binarized (non-binary input is thresholded, with a
   warning), its largest 4-connected component is kept (a warning names how
   many were dropped) and its holes are filled: the mesh describes the outer
   boundary of a simply connected object.
2. **Boundary** (Fig. 16b). The spatially ordered boundary is the 0.5
   iso-contour of the zero-padded mask (``skimage.measure.find_contours``): it
   runs half-way between inside and outside pixel centres, so a 3 px thick
   object is 3 px thick, and an object touching the image border is closed
   along the border's outer pixel edge.
3. **Skeleton** (Fig. 16c). ``skimage.morphology.skeletonize``.
4. **Pruned skeleton / medial axis** (Fig. 16d). The skeleton pixels form a
   graph (m-adjacency: 4-neighbours, plus diagonal neighbours that share no
   4-neighbour in the skeleton; edge lengths 1 and sqrt 2). Spurs are removed
   (end branches shorter than 1.5 times the distance to the background at
   their junction, repeated until none is left) and the longest path is kept:
   the shortest path between the two mutually farthest pixels (double-sweep
   Dijkstra). A skeleton with loops is cut at its loops (holes are filled
   first, so loops can only be small digital ones, but the path search does
   not rely on that). Near each end a skeleton may still bend into a corner
   of the object's tip, so the path is cut at its innermost point (within its
   first half) whose maximal inscribed disc still contains the end pixel. The
   path is smoothed (Gaussian, sigma half the median half-width, at least
   1 px) and **extended to the object's tips** along its end tangents: both
   end medial nodes lie on the 0.5 iso-contour. A blob whose skeleton has no
   usable length (a disc) gets a straight medial axis along its principal
   axis through its centroid.
5. **Sampling.** ``n_medial`` points are sampled on the medial path, always
   including both tips, by one of four methods (``sampling=``):

   ``"uniform"``
       equal arc length;
   ``"curvature"``
       non-uniform: the sample density is proportional to
       ``1/2 + 1/2 |kappa(s)| / mean |kappa|`` (the curvature smoothed over
       about one sample spacing), so high-curvature parts get up to many
       times more samples and straight parts at least half the mean density;
   ``"critical"``
       critical-point detection: the local maxima of the smoothed ``|kappa|``
       whose turning angle over one sample spacing on each side exceeds
       ``CRITICAL_ANGLE`` are pinned as samples (highest curvature first, at
       most ``n_medial // 2``, at least one uniform spacing apart), and the
       other samples are spread uniformly between them;
   ``"douglas_peucker"``
       line-segment fitting: the vertices of the Douglas-Peucker
       simplification of the medial path (``cv2.approxPolyDP``, tolerance
       ``DP_TOLERANCE`` px, raised until there are at most ``n_medial // 2``
       vertices) are pinned, and the other samples are spread uniformly along
       the segments.

   In the pinned methods the remaining samples go to the segments between
   pinned points in proportion to their lengths (largest remainder).
6. **Boundary nodes** (Fig. 16e). For each medial sample the boundary node on
   each side is where the line normal to the medial axis first leaves the
   object on that side (a point of the 0.5 iso-contour, so it is on the line
   and on the boundary). The end medial nodes are the tips; their left/right
   nodes are taken on the normal half-way between the tip and the next medial
   sample, so that no thickness spring has zero length. Where normals of
   neighbouring samples cross before reaching the boundary (the inner side of
   a tight bend), the nodes are kept in order along the boundary (isotonic
   repair of their contour positions, at least ``0.1`` px apart); the number
   of repaired nodes is reported in :class:`MeshingInfo`.
7. **Topology** (Fig. 16e-f). The mesh is built by :func:`jaxmesh.templates.from_medial`:
   the fixed template connectivity of paper Fig. 9 (stretch, bend, thickness
   left/right, boundary, shear), the same for every mask with the same
   ``n_medial``, so meshes from different masks correspond node for node.

Node ordering convention
------------------------
Nodes are ``medial (0..M-1), left (M..2M-1), right (2M..3M-1)``, each ordered
along the medial axis from ``medial[0]`` to ``medial[-1]``. Walking along the
medial axis with unit tangent ``t = (t_row, t_col)``, left is always
``n = (-t_col, t_row)``. ``medial[0]`` is, by default (``start="max_col"``),
the tip with the larger column (ties: the smaller row). For the corpus callosum
shown as ``np.rot90`` of a sagittal slice (anterior at higher col) this puts
``medial[0]`` at the genu end (the rostrum tip) and the axis runs to the
splenium; left is then the inferior side. ``start`` overrides the rule (see
:func:`mesh_from_mask`).

Coordinates are ``(row, col)`` pixels throughout; OpenCV's ``(x, y) = (col,
row)`` is converted in :mod:`.sampling` only. Nothing here is jitted: the work
is data-dependent and runs in numpy, scikit-image, SciPy and OpenCV, and the
output (a :class:`~jaxmesh.mesh.Mesh` of fixed size for a given ``n_medial``)
is what jitted code sees.
"""

from .build import FALLBACK_WARNING as FALLBACK_WARNING
from .build import MeshingInfo as MeshingInfo
from .build import mesh_from_mask as mesh_from_mask
from .medial import MaskGeometry as MaskGeometry
from .medial import mask_geometry as mask_geometry
from .raster import rasterize as rasterize
from .sampling import CRITICAL_ANGLE as CRITICAL_ANGLE
from .sampling import DP_TOLERANCE as DP_TOLERANCE
from .sampling import SAMPLING_METHODS as SAMPLING_METHODS

__all__ = [
    "CRITICAL_ANGLE", "DP_TOLERANCE", "FALLBACK_WARNING", "MaskGeometry", "MeshingInfo", "SAMPLING_METHODS",
    "mask_geometry", "mesh_from_mask", "rasterize",
]
