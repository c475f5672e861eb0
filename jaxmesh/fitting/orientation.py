"""Which end of a 2-D corpus callosum slice is anterior: given, or inferred from the init mask's shape.

Every fit runs in the canonical frame of the bundled data and of the shape models (superior up,
anterior toward +col, ``medial[0]`` at the genu's rostrum tip). A slice with its anterior end on
the left is mirrored into that frame, fitted, and the result mirrored back
(:func:`jaxmesh.segment`), so a mirrored slice fits exactly as well as the original.

Without ``anterior``, :func:`infer_anterior` reads it from the init mask:

* with a shape model, the model's mean shape is placed on the init's mesh as it is and as
  mirrored (:meth:`jaxmesh.ShapeModel.place`, a similarity, no reflection); the orientation with
  the smaller placement residual (RMS node distance over the placed scale) wins when it is smaller
  by more than :data:`ANTERIOR_MARGIN`;
* otherwise, or on a tie, the thickness of the two ends of the init's medial axis (mean
  ``|left - right|`` over the last :data:`END_FRACTION` of the medial nodes at each end): the
  splenium, the posterior end, is a bulb and the anterior end tapers to the rostrum tip, so the
  thinner end is anterior when it is thinner by more than :data:`ANTERIOR_MARGIN`;
* a tie of both (e.g. an ellipse as init) keeps the default, anterior toward +col.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ..mesh import Mesh
from ..meshing import mesh_from_mask

__all__ = ["ANTERIOR_MARGIN", "END_FRACTION", "SIDES", "Orientation", "end_thickness", "infer_anterior",
           "mirror_mesh"]

SIDES = ("right", "left")

#: Relative margin of both rules. Tuned on dev (the references and near/far starts of MNI x = 0, 3, 6
#: at 1 and 2 mm and phantoms 100..107, as given and mirrored): the thickness ratio of the two ends
#: is 1.21-2.1 on every 1 mm start and 0.98-1.02 on the 2 mm far starts (a 5 px thick CC scaled by
#: 0.9: no signal), so 0.1 separates a decision from a tie.
ANTERIOR_MARGIN = 0.1

#: Fraction of the medial nodes at each end over which :func:`end_thickness` averages.
END_FRACTION = 0.2


@dataclasses.dataclass(frozen=True)
class Orientation:
    """Which side of the image the anterior end is on, and how that was decided.

    Attributes
    ----------
    anterior : str
        ``"right"`` (toward +col, the canonical frame) or ``"left"``.
    rule : str
        ``"given"``, ``"model placement"``, ``"end thickness"`` or ``"tie (default right)"``.
    score : float
        The rule's ratio (> 1: the decision's margin; NaN when given).
    """

    anterior: str
    rule: str
    score: float = float("nan")

    @property
    def mirrored(self) -> bool:
        return self.anterior == "left"


def check_side(anterior) -> str | None:
    """``anterior`` checked: None, ``"right"`` or ``"left"``."""
    if anterior is not None and anterior not in SIDES:
        raise ValueError(f"anterior={anterior!r} is unknown; use 'right' (toward +col), 'left' or None (infer it)")
    return anterior


def end_thickness(mesh: Mesh, fraction: float = END_FRACTION) -> tuple[float, float]:
    """Mean thickness ``|left_k - right_k|`` (px) over the first and the last ``fraction`` of the medial nodes."""
    x = np.asarray(mesh.x, np.float64)
    t = np.linalg.norm(x[np.asarray(mesh.left)] - x[np.asarray(mesh.right)], axis=1)
    k = max(1, int(round(fraction * len(t))))
    return float(t[:k].mean()), float(t[-k:].mean())


def _placement_residual(model, mesh) -> float:
    p = model.place(mesh)
    return p.rms / max(p.scale, 1e-12)


def infer_anterior(mask, *, model=None, n_medial: int = 30, mesh: Mesh | None = None,
                   mirrored_mesh: Mesh | None = None) -> Orientation:
    """The anterior side of the CC outlined by ``mask`` (see the module docstring).

    Parameters
    ----------
    mask : (H, W) bool
        The init mask (a rough outline).
    model : ShapeModel or None
        With a model, its mean shape decides first.
    n_medial : int
        Medial nodes of the mesh built from the mask (the model's with a model).
    mesh : Mesh or None
        The mask's mesh with ``start="max_col"``, if already built.
    mirrored_mesh : Mesh or None
        With a model: the mirrored mask's mesh (``model.mesh_options()``, ``start="max_col"``), if already built.
    """
    m = np.asarray(mask, bool)
    if model is not None:
        kw = {**model.mesh_options(), "start": "max_col"}
        ok = lambda g: g is not None and g.n_nodes == 3 * model.n_medial  # noqa: E731
        right = _placement_residual(model, mesh if ok(mesh) else mesh_from_mask(m, **kw))
        left = _placement_residual(model, mirrored_mesh if ok(mirrored_mesh) else mesh_from_mask(m[:, ::-1], **kw))
        ratio = max(right, left) / max(min(right, left), 1e-12)
        if ratio > 1 + ANTERIOR_MARGIN:
            return Orientation("right" if right < left else "left", "model placement", ratio)
    mesh = mesh if mesh is not None else mesh_from_mask(m, n_medial=n_medial, start="max_col")
    first, last = end_thickness(mesh)
    x = np.asarray(mesh.x)
    medial = np.asarray(mesh.medial)
    first_is_right = x[medial[0], 1] >= x[medial[-1], 1]
    ratio = max(first, last) / max(min(first, last), 1e-12)
    if ratio <= 1 + ANTERIOR_MARGIN:
        return Orientation("right", "tie (default right)", ratio)
    thinner_first = first < last
    return Orientation("right" if thinner_first == first_is_right else "left", "end thickness", ratio)


def mirror_mesh(mesh: Mesh, width: int) -> Mesh:
    """The mesh mirrored left-right in an image of ``width`` columns: ``col -> width - 1 - col``.

    Node roles are kept (``medial[0]`` stays at the same anatomical tip, ``left`` on the same
    anatomical side), so the boundary polygon runs the other way round.
    """
    x = jnp.asarray(mesh.x)
    v = jnp.asarray(mesh.v)
    flip = jnp.asarray([[1.0, -1.0]], x.dtype)
    return dataclasses.replace(mesh, x=x * flip + jnp.asarray([[0.0, width - 1.0]], x.dtype), v=v * flip)
