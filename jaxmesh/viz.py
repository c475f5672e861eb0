"""Matplotlib figures of meshes (springs coloured by kind, as in paper Figs. 1 and 9).

Images are drawn with ``imshow`` (row down, col right); points given in
``(row, col)`` are plotted at ``x = col, y = row``.
"""

from __future__ import annotations

import io as _io
import sys

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402  (not pyplot: a command's import stays short)

from .io import atomic_write  # noqa: E402
from .mesh import SpringKind  # noqa: E402

__all__ = ["KIND_COLORS", "overlay_figure", "plot_mesh", "save_figure"]

#: Colour of each spring kind.
KIND_COLORS = {
    SpringKind.STRETCH: "#d62728",
    SpringKind.BEND: "#9467bd",
    SpringKind.THICKNESS_LEFT: "#1f77b4",
    SpringKind.THICKNESS_RIGHT: "#17becf",
    SpringKind.BOUNDARY: "#2ca02c",
    SpringKind.SHEAR: "#bbbbbb",
}


def plot_mesh(ax, mesh, *, kinds=None, by_kind=True, color="k", lw=1.0, nodes=True, legend=False, alpha=1.0,
              outline=False):
    """Draw ``mesh`` on ``ax``.

    Parameters
    ----------
    ax : matplotlib Axes
    mesh : Mesh
    kinds : iterable of SpringKind or None
        Only draw these kinds (all by default).
    by_kind : bool
        Colour springs by kind (:data:`KIND_COLORS`), else all in ``color``.
    nodes : bool
        Mark medial (black) and boundary (white) nodes.
    outline : bool
        Also draw the boundary polygon in ``color``.
    """
    x = np.asarray(mesh.x)
    sp = np.asarray(mesh.springs)
    kind = np.asarray(mesh.kind)
    show = set(int(k) for k in (kinds if kinds is not None else SpringKind))
    order = [SpringKind.SHEAR, SpringKind.BOUNDARY, SpringKind.BEND, SpringKind.THICKNESS_LEFT,
             SpringKind.THICKNESS_RIGHT, SpringKind.STRETCH]
    for k in order:
        if int(k) not in show:
            continue
        sel = kind == int(k)
        if not sel.any():
            continue
        segs = np.stack([x[sp[sel, 0]][:, ::-1], x[sp[sel, 1]][:, ::-1]], axis=1)
        ax.add_collection(
            LineCollection(segs, colors=KIND_COLORS[k] if by_kind else color, linewidths=lw, alpha=alpha,
                           label=k.name.lower().replace("_", " ") if by_kind else "_nolegend_")
        )
    if outline:
        poly = np.asarray(mesh.boundary_polygon())
        poly = np.concatenate([poly, poly[:1]])
        ax.plot(poly[:, 1], poly[:, 0], "-", color=color, lw=lw * 1.5, alpha=alpha)
    if nodes:
        med = np.asarray(mesh.medial)
        bnd = np.concatenate([np.asarray(mesh.left), np.asarray(mesh.right)]).astype(int)
        ax.plot(x[bnd, 1], x[bnd, 0], "o", ms=2.5, mfc="w", mec="k", mew=0.5, alpha=alpha)
        ax.plot(x[med, 1], x[med, 0], "o", ms=2.5, color="k", alpha=alpha)
    ax.set_aspect("equal")
    if not ax.yaxis_inverted():
        ax.invert_yaxis()
    ax.autoscale_view()
    if legend:
        ax.legend(loc="best", fontsize=6, frameon=False)
    return ax


def save_figure(fig, path, dpi=120):
    """Save ``fig`` as PNG to ``path`` atomically, then close it."""
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    if "matplotlib.pyplot" in sys.modules:  # a figure made by pyplot is released there
        sys.modules["matplotlib.pyplot"].close(fig)
    with atomic_write(path, "wb") as f:
        f.write(buf.getvalue())
    return path


def overlay_figure(image, mesh=None, *, init=None, reference=None, title=None, zoom=True, pad=12):
    """Figure of ``image`` with the fitted ``mesh`` (red outline, springs faint), the ``init``
    mask's outline (yellow, dashed) and the ``reference`` mask's outline (green).

    With ``zoom`` the view is cropped to the union of the outlines plus ``pad`` px.
    Returns the matplotlib Figure.
    """
    img = np.asarray(image, float)
    fig = Figure(figsize=(7, 5))
    ax = fig.subplots()
    ax.imshow(img, cmap="gray", interpolation="nearest")
    boxes = []
    for m, color, style, label in ((reference, "#2ca02c", "-", "reference"), (init, "#ffcc00", "--", "init")):
        if m is not None and np.asarray(m).any():
            ax.contour(np.asarray(m, float), [0.5], colors=color, linestyles=style, linewidths=1.2)
            ax.plot([], [], style, color=color, label=label)
            rr, cc = np.nonzero(m)
            boxes.append((rr.min(), rr.max(), cc.min(), cc.max()))
    if mesh is not None:
        plot_mesh(ax, mesh, by_kind=False, color="#ff7f0e", lw=0.4, nodes=False, alpha=0.6)
        poly = np.asarray(mesh.boundary_polygon())
        poly = np.concatenate([poly, poly[:1]])
        ax.plot(poly[:, 1], poly[:, 0], "-", color="#d62728", lw=1.4, label="jaxmesh")
        boxes.append((poly[:, 0].min(), poly[:, 0].max(), poly[:, 1].min(), poly[:, 1].max()))
    if zoom and boxes:
        b = np.array(boxes)
        ax.set_xlim(max(b[:, 2].min() - pad, -0.5), min(b[:, 3].max() + pad, img.shape[1] - 0.5))
        ax.set_ylim(min(b[:, 1].max() + pad, img.shape[0] - 0.5), max(b[:, 0].min() - pad, -0.5))
    ax.legend(loc="lower left", fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    return fig
