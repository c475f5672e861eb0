"""Shape-model sliders for the studio: regional modes (paper sec. 3.4, eq. 15), feasibility and a thickness band.

A slider moves one mode of one regional model ``(def, loc, scl)`` of the
hierarchical regional PCA. The sliders start at the current shape's own
weights: the hierarchical weights of its rest lengths (``model.encode``: each
level on the residual of the coarser ones; each level's kept modes, all modes
at the finest level), so a slider at its start changes nothing. Moving mode j
of a region to ``w_j`` (clamped at ``+-3 sqrt(lambda_j)``) sets the rest lengths
to

    r = r_current + R(w) - R(w_current)

where ``R`` is the model's statistical actuation (``rest_lengths``: eq. 15 on that
region's springs, the bend springs at their hinge ratios, boundary and shear
springs from the implied geometry) at the current medial length and turn signs:
the mode's deviation is added to the subject's own shape, whose details outside
the model's span are kept. The studio then actuates the springs to those rest
lengths (sec. 3.2).

Feasibility: the Mahalanobis distance ``D = sqrt(sum w_k^2 / lambda_k)`` of the
shape's weights at each level (``mahalanobis`` of that level's basis), against the
bound ``D_max = sqrt(chi2_K^-1(0.9973))`` for the level's K modes (the 3-sigma
coverage: ``D_max = 3`` for one mode). The readout and the page's warning are
level 0's, the whole-CC modes of S, B, TL and TR (paper Fig. 12-13, and the
level the model-driven fit uses by default); the finer levels are listed with
their own D and bound. They model residuals with the last few percent of the
variance of a small training set, so a new subject is often far outside them
(the MNI fit of x = 0 is at D = 143 at level 1 of a model of x = 1..6, 6.1 at
level 0), and a warning on them would always be on.

Thickness band: at medial node k the population's thickness ``L (tl_k + tr_k)``
+- 2 L (sd(tl_k) + sd(tr_k)), with ``tl, tr`` the model's mean normalised
thickness lengths and their standard deviations from the level-0 TL and TR
models (all modes), L the current medial length (the model is aligned by
medial length). ``sd(tl) + sd(tr)`` bounds the sd of the sum (the model keeps
TL and TR apart, so their correlation is unknown).
"""

from __future__ import annotations

import math

import jax
import numpy as np

__all__ = ["FEASIBLE_COVERAGE", "ModeEditor"]

#: Coverage of the feasibility bound (3 sigma of a normal).
FEASIBLE_COVERAGE = 0.9973
#: Slider bound, standard deviations.
BOUND = 3.0
@jax.jit
def _slider_rest(basis, rest, x, w, w0):
    """``rest + R(w) - R(w0)`` (module docstring) at the medial length and turn signs of (rest, x); jitted."""
    import jax.numpy as jnp

    import jaxmesh as jm

    sm = jm.shape
    log_s = sm.medial_log_scale(basis, rest)
    sign = sm.turn_signs(x, basis.n_medial)
    target = rest + sm.rest_lengths(basis, w, log_s, sign) - sm.rest_lengths(basis, w0, log_s, sign)
    return jnp.maximum(target, 1e-3 * jnp.mean(rest))


_NAMES = {"S": "stretch", "B": "bend", "TL": "thickness left", "TR": "thickness right"}


class ModeEditor:
    """The sliders of one shape model for meshes of its topology.

    Parameters
    ----------
    model : jm.ShapeModel

    Examples
    --------
    >>> editor = ModeEditor(model)                        # doctest: +SKIP
    >>> rest = editor.target_rest(mesh, ("S", 0, 29), {0: 2.0})   # +2 sigma on the first stretch mode
    """

    def __init__(self, model):
        self.model = model
        self.n_medial = int(model.n_medial)
        last = model.n_levels - 1
        self._n = {k: (mdl.n_modes if mdl.level == last else mdl.n_keep) for k, mdl in model.models.items()}
        self._level_basis = {}
        self._region_basis = {}

    def n_modes(self, key) -> int:
        """Slider modes of a regional model (the modes ``encode`` uses)."""
        return self._n[tuple(key)]

    def catalogue(self) -> list:
        """Levels, regions and modes for the page: ``[{level, regions: [{key, def, name, span, modes}]}]``."""
        import jaxmesh as jm

        sizes = jm.shape.def_sizes(self.n_medial)
        out = []
        for level in range(self.model.n_levels):
            regions = []
            for key in self.model.keys(level=level):
                n = self._n[key]
                if n == 0:
                    continue
                mdl = self.model[key]
                d, loc, scl = key
                span = [loc / sizes[d], (loc + scl) / sizes[d]]
                modes = [dict(sigma=float(math.sqrt(mdl.eigenvalues[j])), explained=float(mdl.explained[j]))
                         for j in range(n)]
                regions.append(dict(key=[d, loc, scl], kind=d, name=f"{_NAMES[d]} {loc}-{loc + scl - 1} "
                                    f"({100 * span[0]:.0f}-{100 * span[1]:.0f}% of the axis)", span=span,
                                    modes=modes))
            if regions:
                out.append(dict(level=level, regions=regions))
        return out

    def check_key(self, key) -> tuple:
        """The key as a tuple; ValueError when the model has no such region or it has no modes."""
        try:
            key = (str(key[0]), int(key[1]), int(key[2]))
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"mode region {key!r} must be [def, loc, scl]") from None
        if key not in self._n or self._n[key] == 0:
            raise ValueError(f"the shape model has no region {list(key)} with modes; pick one of the listed regions")
        return key

    def weights(self, mesh) -> dict:
        """Hierarchical weights ``{key: (n,) array}`` of the mesh's rest lengths (normalised units)."""
        return self.model.encode(np.asarray(mesh.rest, np.float64))

    def _basis(self, key):
        """Region ``key``'s basis padded with zero modes to the most modes of any region (one compiled shape)."""
        import dataclasses

        import jax.numpy as jnp

        if key not in self._region_basis:
            b = self.model.basis([key], modes=self._n[key])
            pad = max(self._n.values()) - b.n_weights
            self._region_basis[key] = dataclasses.replace(
                b, modes=jnp.pad(b.modes, ((0, 0), (0, pad))), proj=jnp.pad(b.proj, ((0, pad), (0, 0))),
                lam=jnp.pad(b.lam, (0, pad), constant_values=1.0), keys=(), sizes=(b.n_weights + pad,))
        return self._region_basis[key]

    def target_rest(self, mesh, key, settings: dict):
        """Rest lengths (S,) with the modes of ``settings`` ``{mode index: value in sigma}`` of region ``key``.

        Values are clamped to +-3 sigma; other modes keep the mesh's own weights.
        """
        import jax.numpy as jnp

        key = self.check_key(key)
        basis = self._basis(key)
        dtype = basis.offset.dtype
        w0 = np.asarray(self.weights(mesh)[key], np.float64)
        sigma = np.sqrt(np.asarray(self.model[key].eigenvalues[: w0.shape[0]], np.float64))
        w = w0.copy()
        for j, value in settings.items():
            j = int(j)
            if not 0 <= j < w.shape[0]:
                raise ValueError(f"region {list(key)} has {w.shape[0]} modes; mode {j} does not exist")
            v = float(value)
            if not math.isfinite(v):
                raise ValueError(f"mode {j} value {value!r} must be a finite number of standard deviations")
            w[j] = float(np.clip(v, -BOUND, BOUND)) * sigma[j]
        pad = basis.n_weights - w.shape[0]
        w, w0 = (jnp.asarray(np.pad(a, (0, pad)), dtype) for a in (w, w0))
        target = _slider_rest(basis, jnp.asarray(mesh.rest, dtype), jnp.asarray(mesh.x, dtype), w, w0)
        return target.astype(mesh.rest.dtype)

    def sliders(self, mesh, key) -> list:
        """The current values (in sigma) of region ``key``'s modes, unclamped."""
        key = self.check_key(key)
        w = np.asarray(self.weights(mesh)[key], np.float64)
        sigma = np.sqrt(np.asarray(self.model[key].eigenvalues[: w.shape[0]], np.float64))
        return [float(v) for v in w / sigma]

    def feasibility(self, mesh) -> dict:
        """Level 0's ``{"d", "k", "bound", "warn"}`` and ``"levels"``: the same for every level with modes."""
        from scipy.stats import chi2

        import jaxmesh as jm

        enc = self.weights(mesh)
        levels = []
        for level in range(self.model.n_levels):
            keys = [key for key in self.model.keys(level=level) if self._n[key] > 0]
            if not keys:
                continue
            if level not in self._level_basis:
                self._level_basis[level] = self.model.basis(keys, modes="all" if level == self.model.n_levels - 1
                                                            else "kept")
            basis = self._level_basis[level]
            d = math.sqrt(float(jm.shape.mahalanobis(basis, basis.flatten({key: enc[key] for key in keys}))))
            bound = math.sqrt(float(chi2.ppf(FEASIBLE_COVERAGE, basis.n_weights)))
            levels.append(dict(level=level, d=d, k=basis.n_weights, bound=bound, warn=bool(d > bound)))
        head = levels[0] if levels else dict(level=0, d=0.0, k=0, bound=0.0, warn=False)
        return dict(d=head["d"], k=head["k"], bound=head["bound"], warn=head["warn"], levels=levels)

    def thickness_band(self, mesh) -> dict:
        """``{"mean", "low", "high"}``: the population thickness (px) at each medial node (module docstring)."""
        import jaxmesh as jm

        sl = jm.shape.def_slices(self.n_medial)
        x = np.asarray(mesh.x, np.float64)
        med = np.asarray(mesh.medial)
        length = float(np.sum(np.linalg.norm(np.diff(x[med], axis=0), axis=1)))
        mean = self.model.mean_lengths[sl["TL"]] + self.model.mean_lengths[sl["TR"]]
        sd = np.zeros_like(mean)
        for d in ("TL", "TR"):
            mdl = self.model[self.model.whole(d)]
            sd += np.sqrt(np.sum(mdl.modes ** 2 * mdl.eigenvalues[None, :], axis=1))
        return dict(mean=[float(v) for v in length * mean], low=[float(v) for v in length * (mean - 2 * sd)],
                    high=[float(v) for v in length * (mean + 2 * sd)])
