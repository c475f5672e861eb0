"""The image fields and terms of one fit: :class:`FieldCache` computes each field once per (kind,
sigma) in numpy, outside jit, and builds the scene's image term (the edge term plus the region term,
:class:`TermSum`)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ..image import (
    EdgeForce,
    PolarityEdgeForce,
    PolygonEdgeForce,
    RegionForce,
    image_potential,
    intensity_from_smoothed,
    normalize_image,
    region_from_smoothed,
    smooth,
)

__all__ = ["FieldCache", "TermSum"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TermSum:
    """A sum of force terms that all have energies (the edge term plus the region term)."""

    terms: tuple

    def energy(self, x):
        return sum(t.energy(x) for t in self.terms)

    def __call__(self, x, v, t, mesh):
        return sum(term(x, v, t, mesh) for term in self.terms)


class FieldCache:
    """The image fields of one fit, computed once per (kind, sigma) in numpy, outside jit.

    Parameters
    ----------
    cfg : DynamicConfig or GradientConfig
    image : (H, W) float
    init_mask : (H, W) bool
        For the region term's local threshold.
    dtype : floating dtype of the fields
    """

    def __init__(self, cfg, image, init_mask, dtype):
        self.cfg, self.image, self.init_mask, self.dtype = cfg, image, init_mask, dtype
        self._cache = {}

    def get(self, kind, sigma, *, cell_bounds: bool = False):
        """The ``"intensity"``, ``"potential"`` or ``"region"`` field at ``sigma``.

        ``cell_bounds``: with its per-cell derivative maxima (:meth:`jaxmesh.image.ImageField.with_cell_bounds`),
        for the fields of guarded stages, whose stability bounds then cost a masked max each.
        """
        key = (kind, float(sigma))
        if cell_bounds:
            bkey = (*key, "cells")
            if bkey not in self._cache:
                self._cache[bkey] = self.get(kind, sigma).with_cell_bounds()
            return self._cache[bkey]
        if key not in self._cache:
            if kind == "intensity":  # the same as intensity_field(image, sigma)
                f = intensity_from_smoothed(self.smoothed(sigma), dtype=self.dtype)
            elif kind == "potential":
                f = image_potential(self.image, sigma, dtype=self.dtype)
            else:  # the same as region_field(image, sigma, init_mask)
                f = region_from_smoothed(self.smoothed(sigma), self.init_mask, polarity=1.0, dtype=self.dtype)
            self._cache[key] = f
        return self._cache[key]

    def smoothed(self, sigma):
        """The normalised image (:func:`jaxmesh.image.normalize_image`, once per fit) smoothed at ``sigma``
        (once per sigma: the intensity and region fields share it)."""
        key = ("smoothed", float(sigma))
        if key not in self._cache:
            if "normalized" not in self._cache:
                self._cache["normalized"] = normalize_image(self.image)
            self._cache[key] = smooth(self._cache["normalized"], sigma)
        return self._cache[key]

    def terms(self, sigma, mesh, *, polarity, per_edge, k_reg=None, cell_bounds: bool = False):
        """The scene's image term at ``sigma``: the edge term, plus the region term if ``k_reg > 0``.

        ``k_reg``: the region term's strength (None: ``cfg.energy.k_reg``). ``cell_bounds``: the edge term's
        field carries its per-cell derivative maxima (:meth:`get`), for terms of guarded stages.

        With a fixed ``per_edge`` a term depends on the mesh's topology only (its outline), so it is
        built once per (sigma, polarity, sampling, outline) and reused by every stage of the fit.
        """
        k_reg = float(self.cfg.energy.k_reg if k_reg is None else k_reg)
        key = None
        if per_edge is not None:
            key = ("term", float(sigma), float(polarity), int(per_edge), k_reg, bool(cell_bounds),
                   np.asarray(mesh.outline_index()).astype(np.int64).tobytes())
            if key in self._cache:
                return self._cache[key]
        term = self._build_terms(sigma, mesh, polarity=polarity, per_edge=per_edge, k_reg=k_reg,
                                 cell_bounds=cell_bounds)
        if key is not None:
            self._cache[key] = term
        return term

    def _build_terms(self, sigma, mesh, *, polarity, per_edge, k_reg, cell_bounds=False):
        en = self.cfg.energy
        kind = "intensity" if en.image_term == "polarity" else "potential"
        field = self.get(kind, sigma, cell_bounds=cell_bounds)
        if en.image_term == "polarity":
            edge = PolarityEdgeForce.create(field, mesh, polarity=polarity, k_ext=en.k_ext, spacing=en.spacing,
                                            per_edge=per_edge)
        elif en.image_term == "potential":
            edge = PolygonEdgeForce.create(field, mesh, k_ext=en.k_ext, spacing=en.spacing, per_edge=per_edge)
        else:
            edge = EdgeForce.create(field, mesh, k_ext=en.k_ext)
        if not k_reg:
            return edge
        region = RegionForce.create(self.get("region", sigma), mesh, k_reg=k_reg * polarity,
                                    spacing=en.spacing, per_edge=per_edge)
        return TermSum((edge, region))
