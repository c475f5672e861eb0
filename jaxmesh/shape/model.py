"""The :class:`ShapeModel`: a hierarchical regional PCA of spring rest lengths (paper sec. 3.4).

Fitted in numpy (:meth:`ShapeModel.fit`, with :mod:`jaxmesh.shape.pca`); :meth:`ShapeModel.basis`
hands the active regional models to JAX (:class:`jaxmesh.shape.modes.ModeBasis`);
:meth:`ShapeModel.place` puts the mean shape on an image (:mod:`jaxmesh.shape.placement`).
Files: :meth:`ShapeModel.save` writes the versioned ``.npz`` model file; :func:`jaxmesh.load_model`
(:mod:`jaxmesh.shape.modelfile`) reads it.
"""

from __future__ import annotations

import io as _io
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..geometry import default_float, similarity_fit
from ..io import atomic_write
from ..mesh import Mesh, ladder_table
from .modes import ModeBasis, implied_positions, reference_angles
from .pca import (
    DEFAULT_BOUND,
    DEFS,
    FULL_KINDS,
    RegionalModel,
    def_sizes,
    def_slices,
    fit_regional_models,
    model_key,
    normalise_lengths,
    unit_lengths,
)
from .placement import Placement, ladder_mesh, place_mean_shape, procrustes_mean

__all__ = ["MODEL_FORMAT", "MODEL_FORMAT_VERSION", "ShapeModel", "check_training_mesh"]

MODEL_FORMAT = "jaxmesh.shape_model"
MODEL_FORMAT_VERSION = 1


class ShapeModel:
    """Hierarchical regional PCA of spring rest lengths (paper sec. 3.4). See the module docstring.

    Build with :meth:`fit`, save with :meth:`save`, read with :func:`load_model`.

    Attributes
    ----------
    n_medial : int
    mean_lengths : (4M-3,) float
        Training mean of the normalised modelled lengths ``rbar``.
    mean_shape : (3M, 2) float
        Mean node positions, unit medial length, centred at the origin, (row, col).
    models : dict
        ``{(def, loc, scl): RegionalModel}`` in level order.
    template : dict
        The meshes' topology and constants (``n_medial``, ``kinds``,
        ``n_springs``, ``ks``, ``kd``, ``mass``) and how they were made (``meshing``).
    training : dict
        ``n`` samples, their ``medial_lengths_px``, ``names`` and ``skipped`` (file, reason).
    keep, min_scale
        Hierarchy options used by :meth:`fit`.
    """

    def __init__(self, *, n_medial, mean_lengths, mean_shape, models, template, training, keep, min_scale):
        self.n_medial = int(n_medial)
        self.mean_lengths = np.asarray(mean_lengths, np.float64)
        self.mean_shape = np.asarray(mean_shape, np.float64)
        self.models = dict(models)
        self.template = dict(template)
        self.training = dict(training)
        self.keep = float(keep)
        self.min_scale = int(min_scale)
        self._ref = reference_angles(self.mean_shape, self.n_medial)
        self._rest_shape = None

    # -- fitting -------------------------------------------------------------------------------
    @classmethod
    def fit(cls, meshes, *, keep: float = 0.9, min_scale: int = 4, n_levels: int | None = None,
            names=None, meshing: dict | None = None) -> ShapeModel:
        """Fit the hierarchical regional PCA to corresponding training meshes (numpy, float64).

        Parameters
        ----------
        meshes : sequence of Mesh
            At least 2 ladder meshes with the full spring structure and the same
            n_medial (4 or more recommended). They are not modified.
        keep : float
            Fraction of each model's variance its level explains (with its
            first ``n_keep`` modes) before the residual goes to the next level.
        min_scale : int
            Smallest region, in springs.
        n_levels : int or None
            At most this many levels (None: down to ``min_scale``).
        names : sequence of str or None
            Names of the samples (e.g. mask file names), kept in the model file.
        meshing : dict or None
            How the meshes were made (kept in the template description).

        Returns
        -------
        ShapeModel
        """
        meshes = list(meshes)
        if len(meshes) < 2:
            raise ValueError(f"ShapeModel.fit needs at least 2 training meshes (4 or more recommended), "
                             f"got {len(meshes)}")
        if not 0 < float(keep) <= 1:
            raise ValueError(f"keep={keep!r} must be in (0, 1]")
        m = None
        for i, mesh in enumerate(meshes):
            m = check_training_mesh(mesh, i, m)
        if names is not None and len(names) != len(meshes):
            raise ValueError(f"names has {len(names)} entries for {len(meshes)} meshes")
        sl = def_slices(m)
        n_mod = 4 * m - 3
        rest = np.stack([np.asarray(mh.rest, np.float64)[:n_mod] for mh in meshes])
        lengths = rest[:, sl["S"]].sum(axis=1)
        if np.any(lengths <= 0) or np.any(rest[:, sl["S"]] <= 0):
            raise ValueError(f"training mesh {int(np.argmin(rest[:, sl['S']].min(axis=1)))} has a zero stretch "
                             "length; remesh it")
        data, _ = normalise_lengths(rest, m)  # scale alignment (eq. 11-13 vectors, module docstring)
        rbar = data.mean(axis=0)
        models = fit_regional_models(data, m, keep=keep, min_scale=min_scale, n_levels=n_levels)
        mean = procrustes_mean([np.asarray(mh.x, np.float64) for mh in meshes], m)
        first = meshes[0]
        template = {
            "type": "ladder",
            "n_medial": m,
            "kinds": list(FULL_KINDS),
            "n_springs": int(first.n_springs),
            "ks": np.asarray(first.ks, np.float64).tolist(),
            "kd": np.asarray(first.kd, np.float64).tolist(),
            "mass": np.asarray(first.mass, np.float64).tolist(),
            "node_order": "medial 0..M-1, left M..2M-1, right 2M..3M-1, each along the medial axis",
            "meshing": dict(meshing or {}),
        }
        training = {
            "n": len(meshes),
            "medial_lengths_px": lengths.tolist(),
            "names": [str(n) for n in names] if names is not None else [],
            "skipped": [],
        }
        return cls(n_medial=m, mean_lengths=rbar, mean_shape=mean, models=models, template=template,
                   training=training, keep=keep, min_scale=min_scale)

    # -- access ---------------------------------------------------------------------------------
    def __getitem__(self, key) -> RegionalModel:
        key = model_key(key)
        if key not in self.models:
            raise KeyError(f"no regional model {key}; available for {key[0]}: "
                           f"{[k for k in self.models if k[0] == key[0]]}")
        return self.models[key]

    @property
    def n_levels(self) -> int:
        return 1 + max(mdl.level for mdl in self.models.values())

    def keys(self, kind=None, level=None) -> list:
        """Model keys ``(def, loc, scl)``, optionally of one def and/or one level."""
        return [k for k, mdl in self.models.items()
                if (kind is None or k[0] == kind) and (level is None or mdl.level == level)]

    def whole(self, kind) -> tuple:
        """The level-0 key of ``kind`` (the whole medial axis)."""
        return self.keys(kind, 0)[0]

    def find(self, kind, level, fraction) -> tuple:
        """The key of ``kind`` at ``level`` whose region centre is nearest to ``fraction`` of the axis (0..1)."""
        keys = self.keys(kind, level)
        if not keys:
            raise ValueError(f"the model has no level {level} for {kind}; it has {self.n_levels} levels")
        n = def_sizes(self.n_medial)[kind]
        return min(keys, key=lambda k: abs((k[1] + 0.5 * k[2]) / n - float(fraction)))

    @property
    def rest_shape(self):
        """The implied geometry of the mean lengths rbar, rigidly aligned to the mean shape, (3M, 2).

        At rest with rest lengths ``rbar`` (boundary and shear re-derived), unit
        medial length: the equilibrium of statistical actuation at w = 0. See
        the notes of :meth:`place` for how it differs from the mean node positions.
        """
        if self._rest_shape is None:
            sign, phl, phr = self._ref
            r = unit_lengths(jnp.asarray(self.mean_lengths), self.n_medial)
            x = np.asarray(implied_positions(r, jnp.asarray(sign), jnp.asarray(phl), jnp.asarray(phr)),
                           np.float64)  # JAX's default float
            _, rot, t, _ = similarity_fit(x, self.mean_shape, scale=False)
            self._rest_shape = x @ rot.T + t
        return self._rest_shape

    @property
    def reference_angles(self):
        """Turn signs and thickness angles of the mean shape (see :func:`implied_positions`)."""
        return self._ref

    # -- numpy encode / decode -------------------------------------------------------------------
    def normalise(self, lengths):
        """(4M-3,) normalised modelled lengths and the medial length (px) of a (S,) length vector."""
        r = np.asarray(lengths, np.float64)
        n_mod = 4 * self.n_medial - 3
        if r.ndim != 1 or r.shape[0] < n_mod:
            raise ValueError(f"lengths have shape {r.shape}; expected (S,) springs of a ladder with "
                             f"n_medial={self.n_medial}")
        out, log_s = normalise_lengths(r, self.n_medial)
        return out, float(np.exp(log_s))

    def encode(self, lengths, *, modes: str = "kept") -> dict:
        """Hierarchical weights of a length vector: level by level, each level on the previous residual.

        ``modes="kept"`` uses each model's ``n_keep`` modes at every level but
        the finest, where all are used; ``"all"`` uses all modes everywhere (on
        level 0 alone this reproduces any training sample). Returns ``{key: w}``
        (numpy), combined with :meth:`decode`.
        """
        r, _ = self.normalise(lengths)
        resid = r - self.mean_lengths
        sl = def_slices(self.n_medial)
        out = {}
        for level in range(self.n_levels):
            finest = level == self.n_levels - 1
            recon = np.zeros_like(resid)
            cover = np.zeros_like(resid)
            for key in self.keys(level=level):
                mdl = self.models[key]
                off = sl[key[0]].start + key[1]
                k = mdl.n_modes if (modes == "all" or finest) else mdl.n_keep
                seg = slice(off, off + key[2])
                w = mdl.modes[:, :k].T @ resid[seg]
                out[key] = w
                recon[seg] += mdl.modes[:, :k] @ w
                cover[seg] += 1
            resid = resid - recon / np.maximum(cover, 1)
            if modes == "all":
                break
        return out

    def decode(self, weights: dict):
        """Normalised modelled lengths ``rbar + sum`` of the models' deviations (combination rule), (4M-3,)."""
        r = self.mean_lengths.copy()
        sl = def_slices(self.n_medial)
        groups: dict = {}
        for key, w in weights.items():
            key = model_key(key)
            mdl = self[key]
            groups.setdefault((mdl.level, key[0]), []).append((key, np.asarray(w, np.float64)))
        for (_, d), items in groups.items():
            dev = np.zeros(def_sizes(self.n_medial)[d])
            cover = np.zeros_like(dev)
            for key, w in items:
                mdl = self.models[key]
                if w.shape[0] > mdl.n_modes:
                    raise ValueError(f"model {key} has {mdl.n_modes} modes but {w.shape[0]} weights were given")
                dev[key[1]:key[1] + key[2]] += mdl.modes[:, :w.shape[0]] @ w
                cover[key[1]:key[1] + key[2]] += 1
            r[sl[d]] += dev / np.maximum(cover, 1)
        return r

    # -- JAX basis --------------------------------------------------------------------------------
    def basis(self, active=(), *, modes="kept", offset=None, dtype=None) -> ModeBasis:
        """The active regional models as a :class:`ModeBasis` (JAX constants).

        Parameters
        ----------
        active : sequence of keys, or int
            ``(def, loc, scl)`` keys, or a level number (every model of that level).
        modes : "kept", "all" or int
            Modes per model: its ``n_keep``, all stored modes, or at most this many.
        offset : (4M-3,) array-like or None
            Normalised lengths at ``w = 0`` (default ``rbar``; pass
            ``decode(coarser weights)`` to freeze a coarser level).
        dtype : floating dtype or None
        """
        if isinstance(active, (int, np.integer)) and not isinstance(active, bool):
            keys = self.keys(level=int(active))
            if not keys:
                raise ValueError(f"level={active} does not exist; the model has levels 0..{self.n_levels - 1}")
        else:
            keys = [model_key(k) for k in active]
        if len(set(keys)) != len(keys):
            raise ValueError(f"active models {keys} contain duplicates")
        for k in keys:
            self[k]
        dtype = jnp.dtype(dtype) if dtype is not None else default_float()
        m = self.n_medial
        n_mod = 4 * m - 3
        sl = def_slices(m)
        cover = {}
        for k in keys:
            c = cover.setdefault((self.models[k].level, k[0]), np.zeros(n_mod))
            c[sl[k[0]].start + k[1]: sl[k[0]].start + k[1] + k[2]] += 1
        cols, rows, lams, sizes = [], [], [], []
        for k in keys:
            mdl = self.models[k]
            if modes == "kept":
                n = mdl.n_keep
            elif modes == "all":
                n = mdl.n_modes
            elif isinstance(modes, (int, np.integer)) and not isinstance(modes, bool) and modes >= 0:
                n = min(int(modes), mdl.n_modes)
            else:
                raise ValueError(f"modes={modes!r} must be 'kept', 'all' or an int >= 0")
            off = sl[k[0]].start + k[1]
            c = cover[(mdl.level, k[0])]
            for j in range(n):
                row = np.zeros(n_mod)
                row[off:off + k[2]] = mdl.modes[:, j]
                rows.append(row)
                col = row.copy()
                col[off:off + k[2]] /= c[off:off + k[2]]
                cols.append(col)
                lams.append(mdl.eigenvalues[j])
            sizes.append(n)
        base = self.mean_lengths if offset is None else np.asarray(offset, np.float64)
        if base.shape != (n_mod,):
            raise ValueError(f"offset has shape {base.shape}; expected ({n_mod},) normalised modelled lengths")
        sign, phl, phr = self._ref
        springs = ladder_table(m, FULL_KINDS)[0]
        kk = len(lams)
        return ModeBasis(
            offset=jnp.asarray(base, dtype),
            modes=jnp.asarray(np.stack(cols, axis=1) if kk else np.zeros((n_mod, 0)), dtype),
            proj=jnp.asarray(np.stack(rows) if kk else np.zeros((0, n_mod)), dtype),
            lam=jnp.asarray(np.asarray(lams, np.float64), dtype),
            turn_sign=jnp.asarray(sign, dtype),
            phi_left=jnp.asarray(phl, dtype),
            phi_right=jnp.asarray(phr, dtype),
            springs=jnp.asarray(springs),
            keys=tuple(keys),
            sizes=tuple(sizes),
        )

    # -- placing ------------------------------------------------------------------------------------
    def check_mesh(self, mesh: Mesh):
        """ValueError unless ``mesh`` has this model's ladder template."""
        lay = getattr(mesh, "layout", None)
        if not isinstance(mesh, Mesh) or lay is None or lay.n_medial != self.n_medial or \
                tuple(lay.kinds) != FULL_KINDS:
            got = "not a jm.Mesh" if not isinstance(mesh, Mesh) else (
                "no ladder layout" if lay is None else f"n_medial={lay.n_medial}, kinds={list(lay.kinds)}")
            raise ValueError(f"the mesh does not match the shape model: the model was trained on full ladder "
                             f"meshes with n_medial={self.n_medial}, the mesh has {got}; mesh the image with "
                             f"n_medial={self.n_medial} or retrain the model")

    def place(self, target, *, at_rest: bool = False, dtype=None) -> Placement:
        """Place the mean shape on a target by a least-squares similarity (Umeyama, no reflection).

        Parameters
        ----------
        target : Mesh or (H, W) mask
            A mesh with this model's template, or a mask (meshed with
            ``jm.mesh_from_mask(mask, n_medial=model.n_medial)``).
        at_rest : bool
            Place :attr:`rest_shape` (the geometry of the mean lengths, at rest)
            instead of the mean node positions.
        dtype : floating dtype or None
            Of the placed mesh (default: the target mesh's, or JAX's default float).

        Returns
        -------
        Placement
            ``(s, R, t)`` is the least-squares similarity from the stored mean
            node positions ``xbar`` onto the target's nodes; ``mesh.x = s R xbar
            + t`` (or ``s R x_rest + t``) and ``mesh.rest = s * implied(rbar)`` px
            (:func:`rest_lengths` at w = 0), so rest lengths scale with the
            target's pixel size.

        Notes
        -----
        The mean of the lengths (eq. 18) is not the lengths of the mean shape:
        near a straight hinge a bend length carries the turn only to second
        order (``B = S_k + S_{k+1} - O(tau^2)``) and training shapes differ in the
        turn's sign there, so the geometry of ``rbar`` (:attr:`rest_shape`) is
        more arched than the Procrustes mean (by about 3 % of the medial length,
        RMS, on the bundled MNI slices). The fit starts from the mean node
        positions, the closest to the data; with ``at_rest=True`` the placed
        mesh is in equilibrium.
        """
        return place_mean_shape(self, target, at_rest=at_rest, dtype=dtype)

    def mesh_options(self) -> dict:
        """The :func:`jaxmesh.mesh_from_mask` options that mesh a mask as this model's training shapes were:
        ``n_medial``, ``sampling`` and ``start`` (from the template's ``"meshing"``)."""
        meshing = self.template.get("meshing", {})
        return dict(n_medial=self.n_medial, sampling=meshing.get("sampling", "uniform"),
                    start=meshing.get("start", "max_col"))

    def template_mesh(self, x, rest, *, dtype=None) -> Mesh:
        """A mesh with this model's topology and constants at positions ``x`` (3M, 2) with ``rest`` (S,)."""
        return ladder_mesh(self.template, self.n_medial, x, rest, dtype=dtype)

    # -- files ----------------------------------------------------------------------------------------
    def _header(self) -> dict:
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_FORMAT_VERSION,
            "n_medial": self.n_medial,
            "defs": list(DEFS),
            "scale_alignment": "S, TL, TR divided by the total medial (stretch) rest length, bend by the two "
                               "stretch lengths its hinge spans (b_k = B_k / (S_k + S_k+1)); rest px: "
                               "exp(log_scale) * [S, b_k (S_k + S_k+1), TL, TR]",
            "combination": "mean over active models of the same level and def covering a spring; levels add",
            "default_bound": DEFAULT_BOUND,
            "keep": self.keep,
            "min_scale": self.min_scale,
            "template": self.template,
            "training": self.training,
            "models": [
                {"kind": k[0], "loc": k[1], "scl": k[2], "level": mdl.level, "n_keep": mdl.n_keep,
                 "total_variance": mdl.total_variance, "region_variance": mdl.region_variance}
                for k, mdl in self.models.items()
            ],
        }

    def to_arrays(self) -> dict:
        """Every array of the model file (name -> numpy array), the JSON header under ``"header"``."""
        arrays = {"header": np.array(json.dumps(self._header())), "mean_lengths": self.mean_lengths,
                  "mean_shape": self.mean_shape}
        for (d, loc, scl), mdl in self.models.items():
            p = f"{d}.{loc}.{scl}."
            arrays[p + "mean"] = mdl.mean
            arrays[p + "eigenvalues"] = mdl.eigenvalues
            arrays[p + "modes"] = mdl.modes
            arrays[p + "explained"] = mdl.explained
        return arrays

    def save(self, path) -> Path:
        """Write the model to exactly ``path`` (one ``.npz`` file, whatever its suffix), atomically.

        The file is a numpy ``.npz`` archive: a JSON ``header`` (format
        ``"jaxmesh.shape_model"``, version, template description, training
        provenance, per-model level, n_keep and variances) and float64 arrays
        ``mean_lengths``, ``mean_shape`` and ``{def}.{loc}.{scl}.{mean,
        eigenvalues, modes, explained}``. Nothing is written if any value is
        NaN or inf.
        """
        arrays = self.to_arrays()
        for name, a in arrays.items():
            if name != "header" and not np.all(np.isfinite(a)):
                raise ValueError(f"refusing to write a shape model whose {name!r} contains NaN or inf")
        buf = _io.BytesIO()
        np.savez(buf, **arrays)
        with atomic_write(path, "wb") as fh:
            fh.write(buf.getvalue())
        return Path(path)

    def summary(self) -> str:
        """A short text description (levels, models per level, modes, variance explained at level 0)."""
        lines = [f"ShapeModel: {self.training.get('n')} training meshes, n_medial={self.n_medial}, "
                 f"{len(self.models)} regional models in {self.n_levels} levels"]
        for d in DEFS:
            w = self.models[self.whole(d)]
            ex = ", ".join(f"{100 * e:.0f}%" for e in w.explained[:3])
            lines.append(f"  {d:>2}: {len(self.keys(d))} models; whole axis {w.n_modes} modes "
                         f"(first: {ex}), keeps {w.n_keep}")
        return "\n".join(lines)


def check_training_mesh(mesh, i, m_ref):
    if not isinstance(mesh, Mesh):
        raise ValueError(f"training item {i} is a {type(mesh).__name__}, not a jm.Mesh; pass meshes "
                         "(jm.mesh_from_mask makes them from masks)")
    lay = mesh.layout
    if mesh.x.ndim != 2 or lay is None or tuple(lay.kinds) != FULL_KINDS:
        raise ValueError(f"training mesh {i} is not a single ladder mesh with the full spring structure; "
                         "build it with jm.mesh_from_mask or jm.templates.from_medial(structure='full')")
    if m_ref is not None and lay.n_medial != m_ref:
        raise ValueError(f"training mesh {i} has n_medial={lay.n_medial} but mesh 0 has {m_ref}; corresponding "
                         "meshes need the same n_medial")
    rest = np.asarray(mesh.rest, np.float64)
    x = np.asarray(mesh.x, np.float64)
    if not (np.all(np.isfinite(rest)) and np.all(np.isfinite(x))):
        raise ValueError(f"training mesh {i} has NaN/inf positions or rest lengths")
    if lay.n_medial < 4:
        raise ValueError(f"training mesh {i} has n_medial={lay.n_medial}; a shape model needs n_medial >= 4")
    return lay.n_medial

