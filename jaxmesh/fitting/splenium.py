"""The splenium refit that ends the dynamic fit: the fit rerun with the start's posterior end enlarged, kept if better.

The splenium, the CC's posterior end (``medial[-1]`` in the fits' canonical frame,
:mod:`jaxmesh.fitting.orientation`), is a bulb, and how thick it is varies more between subjects
than the rest of the CC. A start whose splenium is much thinner than the subject's ends with the
fitted splenium inside the subject's: the boundary nodes there sit in the bulb's flat, bright
interior, where the edge force is zero, and the bounded relaxation cannot creep far enough.

:func:`refit_splenium` therefore fits a second shape from the same pose: the start with its
splenium enlarged by spring actuation, paper eq. 6 (:func:`jaxmesh.local_scale`, amplitude
``splenium_scale``, placed as :data:`SPLENIUM_OPERATOR` says: at 90 % of the medial axis, radius
20 % of its length), deformed coarse to fine and relaxed as the fit was. The refit is kept only when
its boundary energy is lower than the fit's and it folds no more mesh cells
(:func:`folded_cells`); where the subject's splenium is not larger, the coarse-to-fine edges pull
the enlarged end back onto the subject's, or its energy is higher and the fit stays as it was.
(Enlarging the *fitted* mesh instead, and only relaxing it, is cheaper, but on the dev MNI slices
it keeps outlines that leak into the white matter below the splenium: ``experiments/splits.py``,
``TUNED``.)

:func:`refit_genu` does the same at the anterior end (:data:`GENU_OPERATOR`, amplitude
``genu_scale``) after the splenium refit, for a genu much thicker than the start's. It is off by
default: on dev it lifts the phantoms' mean Dice by 0.006 and leaves the MNI slices as they were,
for fits 1.24x (dynamic) and 1.33x (gradient) slower (``TUNED``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..cache import program
from ..geometry import to_device
from ..stability import NonFiniteError
from .common import ENERGY_RTOL, Stage, boundary_energy, lower
from .energy import OperatorSpec, apply_operators

__all__ = ["GENU_OPERATOR", "SPLENIUM_OPERATOR", "enlarge_ends", "folded_cells", "refit_genu", "refit_splenium"]

#: The enlargement: eq. 6 centred at 90 % of the medial axis (0: genu tip, 1: splenium tip), radius 20 % of its length.
SPLENIUM_OPERATOR = OperatorSpec("local_scale", fraction=0.9, radius=0.2)
#: The genu's: the same at 10 % of the medial axis (:func:`refit_genu`).
GENU_OPERATOR = OperatorSpec("local_scale", fraction=0.1, radius=0.2)


def folded_cells(mesh) -> int:
    """How many of the mesh's quad cells are inverted (0 for an unfolded mesh).

    The cells are ``(medial_i, medial_i+1, left_i+1, left_i)`` and ``(medial_i, right_i, right_i+1,
    medial_i+1)``, ordered so that every cell of an unfolded mesh has the same orientation; a cell is
    inverted when its signed area has the sign opposite to most cells'.
    """
    x = np.asarray(mesh.x, np.float64)
    med, left, right = (np.asarray(a) for a in (mesh.medial, mesh.left, mesh.right))
    if not len(med) == len(left) == len(right):
        raise ValueError(f"folded_cells needs one left and one right node per medial node; this mesh has "
                         f"{len(med)} medial, {len(left)} left and {len(right)} right nodes")
    quads = np.concatenate([np.stack([x[med[:-1]], x[med[1:]], x[left[1:]], x[left[:-1]]], axis=1),
                            np.stack([x[med[:-1]], x[right[:-1]], x[right[1:]], x[med[1:]]], axis=1)])
    nxt = np.roll(quads, -1, axis=1)
    area = 0.5 * np.sum(quads[..., 0] * nxt[..., 1] - nxt[..., 0] * quads[..., 1], axis=1)  # shoelace
    return int(np.sum(np.sign(area) == -np.sign(np.median(area))))


@program(static_argnames=("specs",))
def _operated(mesh, logk, specs):
    """:func:`jaxmesh.fitting.energy.apply_operators` as one compiled call (eager, it is dozens of dispatches)."""
    return apply_operators(mesh, logk, specs)


def enlarge_splenium(mesh, amplitude: float):
    """``mesh`` with the rest lengths around its splenium scaled by eq. 6 (:data:`SPLENIUM_OPERATOR`)."""
    return enlarge_ends(mesh, ((SPLENIUM_OPERATOR, amplitude),))


def enlarge_ends(mesh, ops):
    """``mesh`` with eq. 6 applied for each ``(spec, amplitude)`` of ``ops``, in one compiled call."""
    logk = to_device(np.log(np.asarray([float(a) for _, a in ops])), mesh.x.dtype)
    return _operated(mesh, logk, tuple(spec for spec, _ in ops))


def refit_genu(mesh, energy, start, fit_from, cfg, ctx, *, splenium_stages=(), name: str = "genu"):
    """As :func:`refit_splenium`, at the anterior end: the start's genu enlarged by ``cfg.ends.genu_scale``.

    When the splenium refit was kept (its ``splenium_stages`` end with a KEPT decision), the refit's
    start has both ends enlarged, so that the genu refit does not undo it. Returns ``(mesh, energy,
    stages)`` as :func:`refit_splenium`; no stages when ``cfg.ends.genu_scale`` is None.
    """
    if cfg.ends.genu_scale is None:
        return mesh, energy, []
    splenium_kept = bool(splenium_stages) and splenium_stages[-1].status.startswith("KEPT")
    ops = ((GENU_OPERATOR, cfg.ends.genu_scale),)
    ops += ((SPLENIUM_OPERATOR, cfg.ends.splenium_scale),) if splenium_kept else ()
    return _refit(mesh, energy, enlarge_ends(start, ops), fit_from, cfg, ctx, name, cfg.ends.genu_scale)


def refit_splenium(mesh, energy, start, fit_from, cfg, ctx, *, name: str = "splenium"):
    """Refit from ``start`` with its splenium enlarged (see the module docstring); keep the better fit.

    ``mesh`` and ``energy`` are the fit (the fitted mesh and its boundary energy), ``start`` the
    unposed starting shape it was fitted from and ``fit_from(shape) -> (mesh, energy, stages)`` the
    fit's deformation and relaxation from a shape at the fit's pose. ``cfg`` is the fit's
    :class:`jaxmesh.DynamicConfig` (``splenium_scale``: eq. 6's amplitude, None: no refit), ``ctx``
    its :class:`jaxmesh.fitting.relax.DeformContext`. Both fits are scored with one term, the
    relaxation's (the finest sigma, the region term at ``relax_k_reg``).

    Returns
    -------
    mesh : Mesh
        The refit when kept, else ``mesh`` itself.
    energy : float
        The kept fit's boundary energy (``energy`` itself when the refit is not kept).
    stages : list of Stage
        The refit's stages (named ``"splenium <stage>"``), then a ``"splenium"`` stage whose status
        says whether the refit was kept and why (its ``details``: both energies and fold counts).
        Empty when ``splenium_scale`` is None.
    """
    if cfg.ends.splenium_scale is None:
        return mesh, energy, []
    return _refit(mesh, energy, enlarge_splenium(start, cfg.ends.splenium_scale), fit_from, cfg, ctx, name,
                  cfg.ends.splenium_scale)


def _refit(mesh, energy, enlarged, fit_from, cfg, ctx, name, amplitude):
    """Fit ``enlarged`` (a start with an end enlarged) by ``fit_from``; keep it if better than ``mesh``."""
    sigma = cfg.energy.sigmas[-1]
    score = ctx.term(sigma, mesh, k_reg=cfg.relax.k_reg)
    e_fit, f_fit = float(boundary_energy(score, mesh.x)), folded_cells(mesh)
    try:
        cand, _, more = fit_from(enlarged)
    except NonFiniteError as e:
        return mesh, energy, [Stage(name=name, sigma=float(sigma), steps=0, status=f"NOT KEPT: {e}", energy=e_fit)]
    more = [dataclasses.replace(s, name=f"{name} {s.name}") for s in more]
    e_cand, f_cand = float(boundary_energy(score, cand.x)), folded_cells(cand)
    finite = bool(np.all(np.isfinite(np.asarray(cand.x)))) and np.isfinite(e_cand)
    better = finite and lower(e_cand, e_fit)  # lower beyond the tie tolerance, ENERGY_RTOL
    keep = better and f_cand <= f_fit
    if keep:
        status = f"KEPT: energy {e_cand:.5g} < the fit's {e_fit:.5g}"
    elif not finite:
        status = "NOT KEPT: the refit is not finite"
    elif not better:
        status = f"NOT KEPT: energy {e_cand:.5g} not below the fit's {e_fit:.5g} (ties within {ENERGY_RTOL:g} kept)"
    else:
        status = f"NOT KEPT: {f_cand} folded cells > the fit's {f_fit}"
    summary = Stage(name=name, sigma=float(sigma), steps=0, status=status,
                    energy=e_cand if keep else e_fit,
                    details=dict(amplitude=float(amplitude), energy_fit=e_fit, energy_refit=e_cand,
                                 folded_fit=f_fit, folded_refit=f_cand))
    return (cand, e_cand, [*more, summary]) if keep else (mesh, energy, [*more, summary])
