"""Figures and numbers for mesh generation from masks (paper sec. 4, Fig. 16) and for the bundled data.

Writes to ``--out`` (default ``results/meshing``):

    fig16_mni.png         paper Fig. 16 a-f on the MNI152 mid-sagittal CC: mask, boundary, skeleton,
                          pruned skeleton / medial axis, spring connections, final mesh
    sampling_methods.png  the four medial sampling methods on the same CC (n_medial = 30)
    mni_references.png    the CC reference of every bundled slice x = 0..6 mm on its T1 and WM slice
    mni_2mm.png           the 2 mm/px CC meshed at n_medial = 30
    phantoms.png          synthetic CC phantoms: images and true meshes
    roundtrip.md / .json  round-trip Dice (mask -> mesh -> mask) and boundary-node distances

``--quick`` writes only fig16_mni.png and the round-trip table for x = 0 (used by the tests).

    python experiments/figures_meshing.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh import data as jd  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.meshing import SAMPLING_METHODS  # noqa: E402
from jaxmesh.metrics import dice  # noqa: E402
from jaxmesh.viz import KIND_COLORS, plot_mesh, save_figure  # noqa: E402

N_MEDIAL = 30


def _zoom(ax, mask, pad=4):
    rows, cols = np.nonzero(mask)
    ax.set_xlim(cols.min() - pad, cols.max() + pad)
    ax.set_ylim(rows.max() + pad, rows.min() - pad)
    ax.set_xticks([])
    ax.set_yticks([])


def _dist_to_polyline(p, poly):
    a, b = poly[:-1], poly[1:]
    e = b - a
    u = np.clip(np.einsum("kij,ij->ki", p[:, None, :] - a[None], e) / np.maximum((e * e).sum(1), 1e-12), 0, 1)
    q = a[None] + u[..., None] * e[None]
    return np.sqrt(((p[:, None, :] - q) ** 2).sum(-1)).min(1)


def fig16(out):
    image, mask, info = jd.load_mni_slice(0, crop=True)
    mesh, mi = jm.mesh_from_mask(mask, N_MEDIAL, return_info=True)
    g = mi.geometry
    fig, axs = plt.subplots(2, 3, figsize=(12, 5.2))
    axs = axs.ravel()
    titles = ["(a) segmented CC (MNI152, x = 0)", "(b) boundary (0.5 iso-contour)", "(c) skeleton",
              "(d) pruned skeleton / medial axis", "(e) spring connections", "(f) final CC mesh"]
    for ax, t in zip(axs, titles):
        ax.imshow(image, cmap="gray", vmin=0, vmax=1) if t.startswith(("(a)", "(f)")) else \
            ax.imshow(g.mask, cmap="gray", vmin=0, vmax=2.5)
        ax.set_title(t, fontsize=9)
        _zoom(ax, mask)
    axs[0].contour(mask, [0.5], colors="orange", linewidths=0.8)
    axs[1].plot(g.contour[:, 1], g.contour[:, 0], "-", color="c", lw=1)
    axs[1].plot(g.contour[:, 1], g.contour[:, 0], ".", color="k", ms=1.5)
    sk = np.argwhere(g.skeleton)
    axs[2].plot(sk[:, 1], sk[:, 0], "s", color="orange", ms=1.6)
    pr = np.argwhere(g.pruned)
    axs[3].plot(pr[:, 1], pr[:, 0], "s", color="orange", ms=1.6, label="pruned skeleton")
    axs[3].plot(g.medial_path[:, 1], g.medial_path[:, 0], "-", color="m", lw=1.2, label="medial axis (to the tips)")
    axs[3].plot(g.tips[:, 1], g.tips[:, 0], "*", color="r", ms=7, label="tips")
    axs[3].legend(fontsize=6, loc="lower left", framealpha=0.9)
    plot_mesh(axs[4], mesh, nodes=False, lw=0.8)
    handles = [plt.Line2D([], [], color=KIND_COLORS[k], lw=1.5, label=k.name.lower().replace("_", " "))
               for k in jm.SpringKind]
    axs[4].legend(handles=handles, fontsize=6, loc="lower left", ncol=2, framealpha=0.9)
    plot_mesh(axs[5], mesh, by_kind=False, color="y", lw=0.5)
    x = np.asarray(mesh.x)
    axs[5].plot(x[0, 1], x[0, 0], "*", color="orange", ms=9)
    axs[5].annotate("medial[0] (genu)", x[0, ::-1], xytext=(-60, 12), textcoords="offset points", color="orange",
                    fontsize=7)
    for ax in (axs[4], axs[5]):
        _zoom(ax, mask)
    d = dice(jm.rasterize(mesh, mask.shape), g.mask)
    fig.suptitle(f"Mesh generation from a mask (paper Fig. 16), n_medial = {N_MEDIAL}, uniform sampling: "
                 f"round-trip Dice {d:.3f}", fontsize=10)
    fig.tight_layout()
    save_figure(fig, out / "fig16_mni.png", dpi=100)
    return d


def sampling_figure(out):
    image, mask, _ = jd.load_mni_slice(0, crop=True)
    fig, axs = plt.subplots(2, 2, figsize=(10, 4.6))
    for ax, method in zip(axs.ravel(), SAMPLING_METHODS):
        mesh, mi = jm.mesh_from_mask(mask, N_MEDIAL, method, return_info=True)
        ax.imshow(image, cmap="gray", vmin=0, vmax=1)
        plot_mesh(ax, mesh, by_kind=False, color="y", lw=0.5)
        med = np.asarray(mesh.x)[np.asarray(mesh.medial)]
        ax.plot(med[:, 1], med[:, 0], "o", color="r", ms=3)
        path = mi.geometry.medial_path
        s = np.concatenate([[0.0], np.cumsum(np.sqrt((np.diff(path, axis=0) ** 2).sum(1)))])
        pins = np.stack([np.interp(mi.pinned, s, path[:, j]) for j in (0, 1)], 1)
        ax.plot(pins[:, 1], pins[:, 0], "s", mfc="none", mec="c", ms=7, mew=1.2)
        d = dice(jm.rasterize(mesh, mask.shape), mi.geometry.mask)
        ax.set_title(f"{method}: Dice {d:.3f}, spacing {np.diff(mi.arc).min():.1f}-{np.diff(mi.arc).max():.1f} px",
                     fontsize=9)
        _zoom(ax, mask)
    fig.suptitle("Medial sampling methods (paper sec. 4), n_medial = 30, MNI152 x = 0; cyan squares: pinned "
                 "samples (tips, critical points, Douglas-Peucker vertices)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out / "sampling_methods.png", dpi=100)


def references_figure(out):
    xs = jd.mni_slices()
    fig, axs = plt.subplots(2, len(xs), figsize=(2.1 * len(xs), 2.9))
    for j, x in enumerate(xs):
        image, mask, _ = jd.load_mni_slice(x, crop=True)
        wm = jd.load_mni_wm(x, crop=True)
        for i, bg in enumerate((image, wm)):
            ax = axs[i, j]
            ax.imshow(bg, cmap="gray", vmin=0, vmax=1)
            ax.contour(mask, [0.5], colors="r", linewidths=0.7)
            _zoom(ax, mask, pad=14)
        axs[0, j].set_title(f"x = {x} mm ({int(mask.sum())} px)", fontsize=8)
    axs[0, 0].set_ylabel("T1", fontsize=8)
    axs[1, 0].set_ylabel("WM probability", fontsize=8)
    fig.suptitle("CC references (red) from the MNI152 2009a WM map: seed component of WM >= 0.5 within 2 px of "
                 "the mid-sagittal CC", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out / "mni_references.png", dpi=80)


def mni_2mm_figure(out):
    image, mask, _ = jd.load_mni_slice(0, resolution=2, crop=True)
    mesh, mi = jm.mesh_from_mask(mask, N_MEDIAL, return_info=True)
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.imshow(image, cmap="gray", vmin=0, vmax=1)
    plot_mesh(ax, mesh, lw=0.6)
    d = dice(jm.rasterize(mesh, mask.shape), mi.geometry.mask)
    ax.set_title(f"2 mm/px CC ({int(mask.sum())} px, medial axis {mi.geometry.length:.1f} px): "
                 f"n_medial = 30, Dice {d:.3f}", fontsize=9)
    _zoom(ax, mask, pad=3)
    save_figure(fig, out / "mni_2mm.png", dpi=100)


def phantoms_figure(out, n=8):
    pop = jd.phantom_population(n, seed=0)
    fig, axs = plt.subplots(2, n // 2, figsize=(2.7 * (n // 2), 4.0))
    for ax, ph in zip(axs.ravel(), pop):
        ax.imshow(ph.image, cmap="gray", vmin=0, vmax=1)
        plot_mesh(ax, ph.mesh, by_kind=False, color="y", lw=0.3, nodes=False, outline=True)
        p = ph.params
        ax.set_title(f"L {p.length:.0f}, t {p.t_genu:.0f}/{p.t_body:.0f}/{p.t_splenium:.0f}, "
                     f"arch {np.rad2deg(p.arch):.0f} deg", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Synthetic CC phantoms (jaxmesh.data.phantom_population(8, seed=0)) with their true meshes; "
                 "t = genu/body/splenium thickness (px)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out / "phantoms.png", dpi=80)


def roundtrip_table(out, xs, phantoms=0):
    rows = []
    cases = [(f"MNI x={x} 1mm", lambda x=x: jd.load_mni_slice(x)[1]) for x in xs]
    cases += [(f"MNI x={x} 2mm", lambda x=x: jd.load_mni_slice(x, resolution=2)[1]) for x in xs]
    cases += [(f"phantom seed={s}", lambda s=s: jd.cc_phantom(s).mask) for s in range(phantoms)]
    for name, get in cases:
        mask = get()
        row = {"case": name, "pixels": int(mask.sum())}
        for method in SAMPLING_METHODS:
            mesh, mi = jm.mesh_from_mask(mask, N_MEDIAL, method, return_info=True)
            x = np.asarray(mesh.x, np.float64)
            bnd = np.concatenate([np.asarray(mesh.left), np.asarray(mesh.right)])
            row[method] = round(dice(jm.rasterize(mesh, mask.shape), mi.geometry.mask), 4)
            row[f"{method}_bdist"] = float(_dist_to_polyline(x[bnd], mi.geometry.contour).max())
        row["length_px"] = round(mi.geometry.length, 1)
        rows.append(row)
    lines = ["| case | pixels | medial length (px) | " + " | ".join(f"Dice {m}" for m in SAMPLING_METHODS) + " |",
             "|---|---:|---:|" + "---:|" * len(SAMPLING_METHODS)]
    for r in rows:
        lines.append(f"| {r['case']} | {r['pixels']} | {r['length_px']} | "
                     + " | ".join(f"{r[m]:.3f}" for m in SAMPLING_METHODS) + " |")
    worst = max(max(r[f"{m}_bdist"] for m in SAMPLING_METHODS) for r in rows)
    lines.append("")
    lines.append(f"n_medial = {N_MEDIAL}. Largest distance of a boundary node from the mask's 0.5 iso-contour: "
                 f"{worst:.2g} px. Minimum Dice: {min(min(r[m] for m in SAMPLING_METHODS) for r in rows):.3f}.")
    with atomic_write(out / "roundtrip.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "roundtrip.json", "w") as f:
        json.dump({"n_medial": N_MEDIAL, "rows": rows}, f, indent=1)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/meshing")
    ap.add_argument("--quick", action="store_true", help="only Fig. 16 and the x = 0 round-trip table")
    args = ap.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    d = fig16(out)
    print(f"fig16_mni.png: round-trip Dice {d:.4f}")
    if not args.quick:
        sampling_figure(out)
        references_figure(out)
        mni_2mm_figure(out)
        phantoms_figure(out)
    rows = roundtrip_table(out, (0,) if args.quick else jd.mni_slices(), phantoms=0 if args.quick else 8)
    for r in rows:
        print(f"{r['case']:>20}: " + ", ".join(f"{m} {r[m]:.3f}" for m in SAMPLING_METHODS))
    print(f"wrote {out}/ in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
