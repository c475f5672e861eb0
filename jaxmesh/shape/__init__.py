"""Hierarchical regional PCA of spring rest lengths (paper sec. 3.4, eq. 11-20) and statistical actuation.

The model is fitted in numpy (:meth:`ShapeModel.fit`); mode weights become rest
lengths in JAX (:func:`rest_lengths`), differentiably, so that a fit can move
along the modes by dynamics (:mod:`jaxmesh.fitting.model_dynamic`) or by autodiff.

Training set
    Corresponding meshes: ladder meshes with the full spring structure of Fig. 9
    and the same ``n_medial`` M (:func:`jaxmesh.mesh_from_mask` makes them from
    masks, all with the same topology). The statistics use each mesh's rest
    lengths (``mesh.rest``; a mesh built from a mask is at rest, so these are its
    spring lengths).

Vectors (eq. 11-13)
    Per deformation type ``def``: ``"S"`` stretch (M - 1 springs ``m_k - m_{k+1}``),
    ``"B"`` bend (M - 2 hinge springs, one per ``(k, k + 2)``, ordered by k),
    ``"TL"`` and ``"TR"`` thickness left and right (M springs ``m_k - l_k`` and
    ``m_k - r_k``), each ordered along the medial axis from ``medial[0]``. In a
    ladder mesh they are the first ``4M - 3`` springs, in this order (the
    "modelled" vector, :data:`DEFS`).

Scale alignment (sec. 3.4: "aligned only with respect to scale")
    Stretch and thickness lengths of every training sample are divided by its
    total medial length ``L_j`` (the sum of its stretch rest lengths), so the
    normalised stretch lengths of every sample, and of the mean, sum to 1. Each
    bend length is aligned by the local scale instead: divided by the two
    stretch lengths its hinge spans, ``b_k = B_k / (S_k + S_{k+1})`` (1 for a
    straight hinge, ``cos(tau/2)`` for equal halves turning by tau). A bend
    spring spans two stretch springs, ``B_k = S_k + S_{k+1} - O(tau^2)``, so with
    the global scale alone its length would carry the stretch variation: on the
    phantom population of ``experiments/figures_pca.py`` (varying splenium
    length) 98 % of the bend variance was that stretch, a bend mode alone
    stretched the mesh past the triangle inequality, and a stretch mode alone
    (bend lengths held) curled it up.
    Lengths are rotation and translation invariant, so nothing else is aligned.
    Actuation undoes it: rest lengths in pixels are ``S = s r_S``, ``TL = s r_TL``,
    ``TR = s r_TR`` and ``B_k = b_k (S_k + S_{k+1})``, with ``s = exp(log_scale)``
    the medial length in px of the mesh being driven (a fitted parameter: the
    scale of the similarity that places the model, then the current medial
    length). So an actuated stretch mode keeps the hinge ratios: the bend
    springs follow the stretch springs they span, and the mesh stretches.

Regions and levels (eq. 15-17)
    For each def with ``N_def`` springs the regions form a documented hierarchy
    (:func:`hierarchy`): level 0 is the whole axis (``loc = 0, scl = N_def``);
    level l has ``scl = ceil(N_def / 2**l)`` and overlapping locations about
    ``scl / 2`` apart, spread evenly from ``loc = 0`` to ``loc = N_def - scl``
    (loc is 0-based, eq. 16: springs ``loc .. loc + scl - 1``). Levels stop
    before ``scl`` falls below ``min_scale`` (default 4).

Statistics (eq. 18-20)
    Each regional model ``(def, loc, scl)`` stores the mean of its springs'
    normalised lengths (``b`` for bend) over the training set (eq. 18), the
    covariance with ``N - 1`` (eq. 20) of the data it models, its eigenvectors and eigenvalues
    (eq. 19, descending) and the variance each explains (``lambda / trace C``).
    Modes with ``lambda <= 1e-6 lambda_max`` (``lambda_max`` the model's largest)
    are dropped, and so are modes at the numerical noise floor (a standard
    deviation ``sqrt(lambda)`` below 1e-9 of the def's RMS mean normalised
    length, e.g. the rounding left by the scale alignment of scaled copies of
    one shape): every stored lambda is > 0, so ``sum w^2 / lambda`` never
    divides by zero. A model has at most ``N - 1`` modes; 2 training meshes are
    enough, 4 or more make sense.

Combining levels (residual hierarchy)
    Level 0 models the centred data. Level l + 1 models the *residual* of
    level l: the data minus the level's reconstruction with its first
    ``n_keep`` modes (the fewest that explain ``keep`` = 90 % of the model's
    variance), the reconstruction of a spring being the mean over the level's
    regions that cover it. Deviations of different levels therefore add with
    no double counting: the coarser levels with their kept modes plus the
    finest with all of its modes reproduce every training sample. A fit activates one level at a
    time (:mod:`jaxmesh.fitting.model_dynamic`), the coarser levels' deviations frozen in the
    basis offset.

Statistical actuation and the combination rule
    :meth:`ShapeModel.basis` selects active models (a static choice) and
    returns a :class:`ModeBasis`, a pytree of constants. With weights ``w`` the
    normalised modelled lengths are ``r = offset + sum_models A_model M_model
    w_model`` (eq. 15 for one model: ``r = rbar + M w`` on that model's springs
    only, every other modelled spring untouched; in pixels a stretch model also
    moves the bend springs that span its springs, at their unchanged hinge
    ratios). Springs shared by several active models of the same level get the
    *mean* of those models' deviations
    (``A`` holds ``1 / (number of active models of that level and def covering
    the spring)``); deviations of different levels add. Weights are bounded to
    ``+-bound sqrt(lambda)``, ``bound = 3`` by default (:data:`DEFAULT_BOUND`;
    every function takes ``bound=`` to override it).

Springs no model covers (boundary and shear)
    They are re-derived from the geometry that the modelled lengths imply
    (:func:`implied_positions`): the medial chain from the stretch lengths and
    the turning angles that the stretch and bend lengths give by the law of
    cosines (the sign of each turn, which a length cannot carry, is the mean
    shape's), and the boundary nodes at the thickness lengths in the mean
    shape's directions relative to the medial tangent. So boundary and shear
    springs never fight the modes: with consistent lengths the mesh has a
    zero-energy equilibrium, the implied geometry. The turn signs are the mean
    shape's by default; a fit passes those of the mesh it drives, and a
    projected sample its own (:func:`turn_signs`), since at nearly straight
    nodes samples differ in them. Bend ratios are clamped at 1 (a straight
    hinge); a ratio past the folded limit is clamped for the geometry (turn
    pi), the bend spring keeping its modelled length.

Placing the model on an image
    The model stores the mean node positions (generalised Procrustes mean of the
    training meshes, each normalised to unit medial length, rotation-aligned).
    :meth:`ShapeModel.place` fits the least-squares similarity (Umeyama, no
    reflection) from the mean shape to a target mesh (or to the mesh of an init
    mask) and returns the mean mesh at that pose with rest lengths
    ``s * implied(rbar)``: a model trained at 1 mm/px placed on a 2 mm/px image
    gets rest lengths half as long.

Everything in JAX here (:func:`rest_lengths`, :func:`project`,
:func:`clip_weights`, :func:`mahalanobis`, :func:`implied_positions`) is pure,
jit/vmap/grad-friendly, with weights as arrays and the statistics as pytree
leaves. Lengths are pixels; positions ``(row, col)`` pixels.
"""

from ..geometry import similarity_fit as similarity_fit
from .model import MODEL_FORMAT as MODEL_FORMAT
from .model import MODEL_FORMAT_VERSION as MODEL_FORMAT_VERSION
from .model import ShapeModel as ShapeModel
from .modelfile import load_model as load_model
from .modelfile import mask_files as mask_files
from .modelfile import train_from_masks as train_from_masks
from .modes import HINGE_H0 as HINGE_H0
from .modes import ModeBasis as ModeBasis
from .modes import clip_weights as clip_weights
from .modes import hinge_sqrt as hinge_sqrt
from .modes import implied_positions as implied_positions
from .modes import mahalanobis as mahalanobis
from .modes import medial_log_scale as medial_log_scale
from .modes import modelled_lengths as modelled_lengths
from .modes import project as project
from .modes import rest_lengths as rest_lengths
from .modes import turn_signs as turn_signs
from .pca import DEF_KINDS as DEF_KINDS
from .pca import DEFAULT_BOUND as DEFAULT_BOUND
from .pca import DEFS as DEFS
from .pca import RegionalModel as RegionalModel
from .pca import def_sizes as def_sizes
from .pca import def_slices as def_slices
from .pca import hierarchy as hierarchy
from .pca import normalise_lengths as normalise_lengths
from .pca import unit_lengths as unit_lengths
from .placement import Placement as Placement

__all__ = [
    "DEFAULT_BOUND", "DEFS", "DEF_KINDS", "HINGE_H0", "MODEL_FORMAT", "MODEL_FORMAT_VERSION", "ModeBasis",
    "Placement", "RegionalModel", "ShapeModel", "clip_weights", "def_sizes", "def_slices", "hierarchy",
    "hinge_sqrt", "implied_positions", "load_model", "mahalanobis", "mask_files", "medial_log_scale",
    "modelled_lengths", "normalise_lengths", "project", "rest_lengths", "similarity_fit", "train_from_masks",
    "turn_signs", "unit_lengths",
]
