"""The anchor force of a drag: the rest of the mesh held where it was while one node is pulled.

A mesh under a single mouse force (paper sec. 3.1, eq. 1) accelerates as a
whole: the net force moves its centre of mass, so a free mesh follows the mouse
bodily instead of deforming. A correction needs the opposite, the part near the
grabbed node follows the mouse and the rest stays. So while dragging, every node
i is held to its position ``a_i`` at the grab by a zero-rest-length spring,

    f_i = k_i (a_i - x_i),    k_i = k_anchor (1 - exp(-d_i^2 / (2 R^2))),

where ``d_i`` is the node's distance from the grabbed node at the grab and R the
reach: nodes within about R follow the mouse spring, nodes beyond it are held
(paper eq. 1 with one more external term, like the image forces that hold a mesh
to the edges during a fit). The anchor goes at the release. ``k_i`` is an array
leaf, so a new reach or a new grabbed node does not recompile.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Anchor", "anchor"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Anchor:
    """Zero-rest-length springs from each node to a fixed point (a force term of :func:`jaxmesh.simulate`).

    Attributes
    ----------
    points : (2, N) float
        Anchor points, (row, col) pixels, structure-of-arrays layout (as the force terms see positions).
    stiffness : (N,) float
        Spring constant of each node's anchor (force per px), >= 0.
    """

    points: Any
    stiffness: Any

    def __call__(self, x, v, t, mesh):
        return (self.stiffness[None, :] * (self.points - x)).astype(x.dtype)

    def max_stiffness(self, mesh):
        """The largest anchor stiffness (force per px), for the stability bound."""
        return jnp.max(jnp.abs(self.stiffness))


def anchor(x, node: int, *, reach: float, k: float, dtype=None) -> Anchor:
    """The anchor of a drag of ``node`` from positions ``x`` (N, 2) (module docstring).

    Parameters
    ----------
    x : (N, 2) float, (row, col) pixels
        Positions at the grab.
    node : int
        The grabbed node.
    reach : float, px, > 0
        R: nodes within about R of the grabbed node follow it.
    k : float
        ``k_anchor``, the stiffness far from the grabbed node; 0 gives no anchor.
    """
    xs = np.asarray(x, np.float64)
    if not (np.isfinite(reach) and reach > 0):
        raise ValueError(f"reach={reach!r} must be a positive number of px")
    d2 = np.sum((xs - xs[int(node)]) ** 2, axis=1)
    ks = float(k) * (1.0 - np.exp(-d2 / (2.0 * float(reach) ** 2)))
    dtype = dtype or jnp.asarray(x).dtype
    return Anchor(points=jnp.asarray(xs.T, dtype), stiffness=jnp.asarray(ks, dtype))
