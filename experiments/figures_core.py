"""Figures of the mesh structures (paper Figs. 1 and 9) and user 'mouse' forces (Fig. 3).

Usage::

    python experiments/figures_core.py [--out results/core] [--quick]

Writes ``fig1_structures.png``, ``fig9_spring_types.png`` and ``fig3_user_forces.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import jaxmesh as jm
from jaxmesh.viz import KIND_COLORS, plot_mesh, save_figure

K = jm.SpringKind


def fig1(out: Path):
    fig, axes = plt.subplots(1, 4, figsize=(13, 2.4))
    titles = {
        "thickness": "thickness springs\n(+ medial chain: a mechanism)",
        "boundary": "+ boundary springs",
        "shear": "+ cross (shear) springs",
        "full": "+ bend (hinge) springs",
    }
    for ax, name in zip(axes, ["thickness", "boundary", "shear", "full"]):
        mesh = jm.templates.arch(n_medial=9, length=160.0, width=40.0, bend=1.2, center=(100.0, 100.0), structure=name)
        plot_mesh(ax, mesh, lw=1.2)
        ax.set_title(titles[name], fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [plt.Line2D([], [], color=c, lw=2, label=k.name.lower().replace("_", " ")) for k, c in
               KIND_COLORS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=6, frameon=False, fontsize=8)
    fig.suptitle("Paper Fig. 1: spring-mass structures (jm.templates.STRUCTURES)", fontsize=10)
    return save_figure(fig, out / "fig1_structures.png")


def fig9(out: Path):
    mesh = jm.templates.arch(n_medial=13, length=200.0, width=36.0, bend=np.pi / 2, angle=np.pi, center=(100.0, 120.0))
    groups = [
        ("stretch springs", [K.STRETCH]),
        ("bend (hinge) springs", [K.BEND]),
        ("left thickness springs", [K.THICKNESS_LEFT]),
        ("right thickness springs", [K.THICKNESS_RIGHT]),
    ]
    fig, axes = plt.subplots(1, 4, figsize=(13, 2.2))
    for ax, (title, kinds) in zip(axes, groups):
        plot_mesh(ax, mesh, by_kind=False, color="0.85", nodes=False, lw=0.8)
        plot_mesh(ax, mesh, kinds=kinds, lw=2.0)
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Paper Fig. 9: spring types used for statistics-based deformations "
                 "(axis genu->splenium runs right to left; left = inferior)", fontsize=10)
    return save_figure(fig, out / "fig9_spring_types.png")


def fig3(out: Path, quick: bool):
    mesh = jm.ribbon(n_medial=15, length=180.0, width=36.0, center=(120.0, 120.0))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    cases = [
        ("drag a tip up and back (free body)", int(mesh.medial[-1]), np.array([[-70.0, 0.0], [-70.0, -40.0]]), None),
        ("pull the middle down, both tips fixed", int(mesh.medial[7]), np.array([[45.0, 0.0], [45.0, 0.0]]),
         np.array([0, 14, 15, 29, 30, 44])),
    ]
    steps = 600 if quick else 1200
    for ax, (title, node, path, fixed) in zip(axes, cases):
        start = np.asarray(mesh.x[node])
        pts = np.vstack([start, start + path])
        drag = jm.forces.user_force(node, pts, times=[0.0, 15.0, 25.0], stiffness=3.0)
        final, info = jm.simulate(mesh, dt=0.05, steps=steps, kv=0.6, forces=(drag,), fixed=fixed,
                                  record_every=steps // 6, return_info=True)
        traj = np.asarray(info.trajectory)
        idx = np.concatenate([np.asarray(mesh.medial[:1]), np.asarray(mesh.left), np.asarray(mesh.medial[-1:]),
                              np.asarray(mesh.right)[::-1], np.asarray(mesh.medial[:1])])
        for k, frame in enumerate(traj[:-1]):
            ax.plot(frame[idx, 1], frame[idx, 0], "-", color=str(0.45 + 0.08 * k), lw=0.8)
        plot_mesh(ax, final, lw=0.9)
        ax.plot(traj[:, node, 1], traj[:, node, 0], "k:", lw=1.2)
        ax.plot(pts[:, 1], pts[:, 0], "x--", color="orange", lw=1.5, ms=8, label="mouse path")
        if fixed is not None:
            fx = np.asarray(mesh.x)[fixed]
            ax.plot(fx[:, 1], fx[:, 0], "s", color="k", ms=5, label="fixed nodes")
        ax.set_title(title, fontsize=9)
        handles = [h for h in ax.get_legend_handles_labels()[0] if h.get_label() in ("mouse path", "fixed nodes")]
        ax.legend(handles=handles, fontsize=7, loc="lower left")
    fig.suptitle("Paper Fig. 3: deformation by user ('mouse') forces (grey: snapshots, dotted: dragged node)",
                 fontsize=10)
    return save_figure(fig, out / "fig3_user_forces.png")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/core")
    p.add_argument("--quick", action="store_true", help="fewer steps (for the tests)")
    a = p.parse_args(argv)
    out = Path(a.out)
    for path in (fig1(out), fig9(out), fig3(out, a.quick)):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
