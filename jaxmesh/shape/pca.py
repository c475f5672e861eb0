"""The hierarchical regional PCA of spring rest lengths (paper sec. 3.4, eq. 11-20), in numpy.

The layout of the modelled vector (eq. 11-13: stretch, bend, left and right thickness lengths,
ordered along the medial axis), its scale alignment, the regions of each level (eq. 15-17) and
one regional PCA (eq. 18-20). :class:`jaxmesh.ShapeModel` (:mod:`jaxmesh.shape.model`) combines
them; the package docstring (:mod:`jaxmesh.shape`) gives the whole method.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import TINY
from ..mesh import SpringKind, is_concrete

__all__ = ["DEFAULT_BOUND", "DEFS", "DEF_KINDS", "FULL_KINDS", "RegionalModel", "def_sizes", "def_slices",
           "fit_regional_models", "hierarchy", "kept_modes", "model_key", "normalise_lengths", "pca",
           "unit_lengths"]

#: Deformation types (paper eq. 11-13), in the order of the modelled vector.
DEFS = ("S", "B", "TL", "TR")
DEF_KINDS = {"S": SpringKind.STRETCH, "B": SpringKind.BEND, "TL": SpringKind.THICKNESS_LEFT,
             "TR": SpringKind.THICKNESS_RIGHT}
#: Default weight bound, in standard deviations: ``|w_k| <= 3 sqrt(lambda_k)``.
DEFAULT_BOUND = 3.0
#: The spring kinds of a full ladder (paper Fig. 9), the only topology a model is fitted to.
FULL_KINDS = tuple(int(k) for k in SpringKind)

REL_DROP = 1e-6  # modes with lambda <= REL_DROP * lambda_max are dropped (issue rule)
NOISE = 1e-9  # and those with sqrt(lambda) <= NOISE * (RMS mean normalised length of the def): numerical zero


# ---------------------------------------------------------------------------------------------
# layout of the modelled vector and the hierarchy
# ---------------------------------------------------------------------------------------------
def def_sizes(n_medial: int) -> dict:
    """Springs per deformation type for M medial nodes: S M-1, B M-2, TL M, TR M."""
    m = int(n_medial)
    return {"S": m - 1, "B": m - 2, "TL": m, "TR": m}


def def_slices(n_medial: int) -> dict:
    """Slices of each deformation type in the modelled vector (the first 4M-3 springs of a full ladder)."""
    out, start = {}, 0
    for d, n in def_sizes(n_medial).items():
        out[d] = slice(start, start + n)
        start += n
    return out


def normalise_lengths(lengths, n_medial: int, log_scale=None):
    """Scale-aligned modelled vector of a length vector (pure jnp or numpy; see the module docstring).

    Parameters
    ----------
    lengths : (..., S) float, px
        Lengths of a full ladder mesh (at least its first 4M-3 springs).
    n_medial : int
    log_scale : float or None
        log of the scale s; by default the medial length (sum of the stretch lengths).

    Returns
    -------
    r : (..., 4M-3) float
        ``[S / s, B_k / (S_k + S_{k+1}), TL / s, TR / s]``.
    log_scale : float
    """
    xp = jnp if isinstance(lengths, jax.Array) or not is_concrete(lengths) else np
    m = int(n_medial)
    r = lengths[..., : 4 * m - 3]
    st = r[..., : m - 1]
    if log_scale is None:
        log_scale = xp.log(xp.maximum(xp.sum(st, axis=-1), TINY))
    inv = xp.exp(-xp.asarray(log_scale))[..., None]
    span = st[..., :-1] + st[..., 1:]
    b = r[..., m - 1: 2 * m - 3] / xp.where(span > TINY, span, 1.0)
    return xp.concatenate([st * inv, b, r[..., 2 * m - 3:] * inv], axis=-1), log_scale


def unit_lengths(r, n_medial: int):
    """Lengths at unit scale from a normalised modelled vector: bend ``B_k = b_k (S_k + S_{k+1})`` (pure jnp)."""
    m = int(n_medial)
    st = r[..., : m - 1]
    b = r[..., m - 1: 2 * m - 3] * (st[..., :-1] + st[..., 1:])
    return jnp.concatenate([st, b, r[..., 2 * m - 3:]], axis=-1)


def hierarchy(n: int, *, min_scale: int = 4, n_levels: int | None = None) -> list[list[tuple[int, int]]]:
    """Regions ``(loc, scl)`` of each level for a deformation type with ``n`` springs.

    Level 0 is ``[(0, n)]``. Level l has ``scl = ceil(n / 2**l)`` and
    ``ceil((n - scl) / ceil(scl / 2)) + 1`` locations spread evenly from 0 to
    ``n - scl`` (neighbours overlap by about half a region). Levels stop before
    ``scl < min_scale`` (or after ``n_levels``). loc is 0-based; a region covers
    springs ``loc .. loc + scl - 1`` (eq. 16).
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"hierarchy needs n >= 1 springs, got {n}")
    if int(min_scale) < 1:
        raise ValueError(f"min_scale={min_scale!r} must be >= 1")
    levels = [[(0, n)]]
    level = 1
    while n_levels is None or level < int(n_levels):
        scl = -(-n // (2 ** level))
        if scl < int(min_scale) or scl >= levels[-1][0][1]:
            break
        step = -(-scl // 2)
        count = -(-(n - scl) // step) + 1
        locs = sorted({int(round(v)) for v in np.linspace(0, n - scl, count)})
        levels.append([(loc, scl) for loc in locs])
        level += 1
    return levels


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RegionalModel:
    """One deformation-, location- and scale-specific PCA (eq. 15-20).

    Attributes
    ----------
    kind : str
        ``"S"``, ``"B"``, ``"TL"`` or ``"TR"``.
    loc, scl : int
        Springs ``loc .. loc + scl - 1`` of that type (0-based, eq. 16).
    level : int
        Level of the hierarchy (0: the whole axis).
    mean : (scl,) float
        Mean normalised length of its springs over the training set (eq. 18).
    eigenvalues : (K,) float
        Eigenvalues of the covariance (eq. 19-20) of the data this model
        describes (level 0: the lengths; finer levels: the residual of the
        coarser level), descending, all > 0.
    modes : (scl, K) float
        Orthonormal eigenvectors, columns (the columns of M in eq. 15).
    explained : (K,) float
        Variance explained by each mode, ``lambda / trace C``.
    total_variance : float
        ``trace C`` of the modelled data (normalised units squared).
    region_variance : float
        Trace of the covariance of the raw normalised lengths in the region.
    n_keep : int
        Modes this level explains before handing the residual to the next one.
    """

    kind: str
    loc: int
    scl: int
    level: int
    mean: np.ndarray
    eigenvalues: np.ndarray
    modes: np.ndarray
    explained: np.ndarray
    total_variance: float
    region_variance: float
    n_keep: int

    @property
    def key(self) -> tuple:
        return (self.kind, self.loc, self.scl)

    @property
    def n_modes(self) -> int:
        return int(self.eigenvalues.shape[0])


def model_key(key) -> tuple:
    if not (isinstance(key, (tuple, list)) and len(key) == 3 and key[0] in DEFS):
        raise ValueError(f"model key {key!r} must be (def, loc, scl) with def one of {DEFS}, e.g. ('S', 0, 29)")
    return (str(key[0]), int(key[1]), int(key[2]))


def pca(data, floor):
    """Mean, eigenvalues (desc, > max(1e-6 lmax, floor)), modes, explained, trace of eq. 20's covariance."""
    n = data.shape[0]
    mu = data.mean(axis=0)  # eq. 18
    c = data - mu
    cov = c.T @ c / (n - 1)  # eq. 20
    cov = 0.5 * (cov + cov.T)
    lam, vec = np.linalg.eigh(cov)  # eq. 19
    order = np.argsort(lam)[::-1]
    lam, vec = lam[order], vec[:, order]
    total = float(np.trace(cov))
    lmax = float(lam[0]) if lam.size else 0.0
    keep = (lam > REL_DROP * lmax) & (lam > floor) & (lam > 0)
    keep[min(n - 1, lam.size):] = False  # rank <= N - 1
    lam, vec = lam[keep], vec[:, keep]
    # a deterministic sign: the largest-magnitude entry of each mode is positive
    if vec.size:
        idx = np.argmax(np.abs(vec), axis=0)
        vec = vec * np.sign(vec[idx, np.arange(vec.shape[1])])[None, :]
    explained = lam / total if total > 0 else np.zeros_like(lam)
    return mu, lam, vec, explained, total


def kept_modes(explained, keep):
    if explained.size == 0:
        return 0
    frac = np.cumsum(explained) / max(float(np.sum(explained)), TINY)
    return int(min(np.searchsorted(frac, keep - 1e-12) + 1, explained.size))



def fit_regional_models(data, n_medial: int, *, keep: float, min_scale: int, n_levels: int | None) -> dict:
    """Every regional model of the hierarchy, level by level, each level on the previous one's residual.

    Parameters
    ----------
    data : (N, 4M-3) float
        Normalised modelled vectors of the N training samples (:func:`normalise_lengths`).
    n_medial : int
    keep, min_scale, n_levels
        As in :meth:`jaxmesh.ShapeModel.fit`.

    Returns
    -------
    dict
        ``{(def, loc, scl): RegionalModel}`` in level order (eq. 15-20).
    """
    sl = def_slices(n_medial)
    models: dict = {}
    for d in DEFS:
        block = data[:, sl[d]]
        resid = block - block.mean(axis=0)
        levels = hierarchy(block.shape[1], min_scale=min_scale, n_levels=n_levels)
        # numerical zero: a standard deviation below 1e-9 of the def's typical normalised length
        floor = (NOISE * float(np.sqrt(np.mean(block.mean(axis=0) ** 2)))) ** 2
        for level, regions in enumerate(levels):
            recon = np.zeros_like(resid)
            cover = np.zeros(block.shape[1])
            for loc, scl in regions:
                part = resid[:, loc:loc + scl]
                mu, lam, vec, expl, total = pca(part, floor)
                raw = block[:, loc:loc + scl]
                raw_c = raw - raw.mean(axis=0)
                nk = kept_modes(expl, keep)
                models[(d, loc, scl)] = RegionalModel(
                    kind=d, loc=loc, scl=scl, level=level, mean=raw.mean(axis=0), eigenvalues=lam, modes=vec,
                    explained=expl, total_variance=total,
                    region_variance=float(np.sum(raw_c * raw_c) / (data.shape[0] - 1)), n_keep=nk)
                w = (part - mu) @ vec[:, :nk]
                recon[:, loc:loc + scl] += mu + w @ vec[:, :nk].T
                cover[loc:loc + scl] += 1
            resid = resid - recon / cover[None, :]
    return models
