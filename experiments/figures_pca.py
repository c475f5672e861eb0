"""Hierarchical regional PCA figures (paper Figs. 12-15) and the model-driven segmentation of the MNI slice.

Usage::

    python experiments/figures_pca.py [--out results/pca] [--quick]

Two models:

* **Figure model** (Figs. 12-15): synthetic phantoms, ``data.phantom_population(40, seed=1)`` meshed from
  their masks (``jm.mesh_from_mask``, n_medial = 30, uniform sampling), each then given two random
  regional variations with the paper's own operators, actuated to equilibrium: a splenium stretch
  (``jm.stretch`` at 88 % of the medial axis, R = 16 % of its length, along the local tangent,
  K ~ U(0.75, 1.33)) and a genu bend (``jm.bend`` at 12 %, R = 14 %, K ~ U(0.8, 1.25)). Why the
  operators: uniform arc-length meshing makes every stretch spring L / (M - 1), so after the scale
  alignment meshes from masks carry no stretch variance at all, and the phantoms' genu and arch
  vary only through their turning angles; the added variations are the inter-subject differences
  that paper Figs. 14 and 15 are about.
* **Segmentation model**: the MNI parasagittal slices x = 1..6 mm (``jaxmesh train`` on their
  reference masks), used on the mid-sagittal slice x = 0 (``jm.segment(..., model=...)``). Its
  modes are also drawn (``mni_pcs.png``): MNI is one symmetric brain, so they are small.

Writes ``fig12_pc1.png``, ``fig13_pc2.png`` (first / second PC of S, B, TL, TR over the whole CC at
-2, 0, +2 sqrt(lambda)), ``fig14_splenium_stretch.png``, ``fig15_genu_bend.png``, ``mni_pcs.png``,
``variance.md`` / ``variance.json``, and ``segment.md`` / ``segment.json`` / ``segment_mni.png``
(Dice from a far init: the model's mean shape shifted 10 px and rotated 6 degrees, from near inits,
and from a ring of far inits, with and without the model). ``--quick`` uses 12 phantoms and fewer
inits (for the tests).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jaxmesh as jm
from jaxmesh import data
from jaxmesh import shape as sm
from jaxmesh.io import atomic_write
from jaxmesh.metrics import summary
from jaxmesh.operators import medial_frame
from jaxmesh.viz import KIND_COLORS, save_figure

M = 30
NAMES = {"S": "stretch (S)", "B": "bend (B)", "TL": "thickness left (TL)", "TR": "thickness right (TR)"}
FAR = dict(translation=(-3.0, -9.5), angle=np.deg2rad(6.0))  # |t| = 10 px, 6 degrees
NEAR = dict(translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95)  # the segmentation issue's near start


def figure_population(n, seed=1):
    """Phantom meshes with a random splenium stretch and genu bend each (see the module docstring)."""
    rng = np.random.default_rng(seed)
    out, amps = [], []
    for ph in data.phantom_population(n, seed=seed):
        mesh = jm.mesh_from_mask(ph.mask, n_medial=M)
        x = np.asarray(mesh.x)
        length = float(np.sum(np.linalg.norm(np.diff(x[:M], axis=0), axis=1)))
        c = jm.operators.medial_point(mesh, 0.88)
        tangent = medial_frame(mesh, c[None])["tangent"][0]
        k_s, k_b = float(rng.uniform(0.75, 1.33)), float(rng.uniform(0.8, 1.25))
        target = jm.stretch(mesh, center=c, radius=0.16 * length, amplitude=k_s, direction=tangent)
        target = jm.bend(dataclasses.replace(target, x=mesh.x), center=jm.operators.medial_point(mesh, 0.12),
                         radius=0.14 * length, amplitude=k_b)
        out.append(jm.actuate(mesh, target, dt=0.1, steps=3000, kv=1.0, tol=None).at_rest())
        amps.append((k_s, k_b))
    return out, np.array(amps)


def base_mesh(model, length=92.0):
    """The model's rest shape (the geometry of the mean lengths) at a medial length of ``length`` px."""
    x = length * model.rest_shape + np.array([60.0, 80.0])
    sp = np.asarray(jm.templates.from_medial(x[:M], x[M:2 * M], x[2 * M:]).springs)
    return model.template_mesh(x, np.linalg.norm(x[sp[:, 0]] - x[sp[:, 1]], axis=1)), length


STEPS = 3000  # actuation steps (1500 with --quick)


def actuated(model, base, length, key, mode, sigmas):
    """Equilibria of statistical actuation of one mode of one model at ``sigmas`` standard deviations."""
    b = model.basis([key], modes="all")
    lam = float(model[key].eigenvalues[mode])
    out = []
    for k in sigmas:
        w = np.zeros(b.n_weights)
        w[mode] = k * np.sqrt(lam)
        rest = sm.rest_lengths(b, jnp.asarray(w, b.offset.dtype), np.log(length))
        out.append(jm.actuate(base, rest, dt=0.1, steps=STEPS, kv=1.0, tol=None))
    return out


def aligned(mesh, base, along=None):
    """``mesh`` moved rigidly onto ``base`` (least squares over the nodes at medial positions ``along``, or all)."""
    idx = np.arange(3 * M) if along is None else np.concatenate([np.asarray(along) + k * M for k in range(3)])
    x = np.asarray(mesh.x)
    _, rot, t, _ = sm.similarity_fit(x[idx], np.asarray(base.x)[idx], scale=False)
    return dataclasses.replace(mesh, x=jnp.asarray(x @ rot.T + t, mesh.x.dtype))


def _outline(ax, mesh, **kw):
    p = np.asarray(mesh.boundary_polygon())
    p = np.vstack([p, p[:1]])
    ax.plot(p[:, 1], p[:, 0], **kw)


def draw(ax, base, mesh, kind, title, region=None):
    """Mean outline in grey, the deformed outline in black, its medial axis, and the springs of ``kind``."""
    _outline(ax, base, color="0.7", lw=1.0)
    x = np.asarray(mesh.x)
    sp, kd = np.asarray(mesh.springs), np.asarray(mesh.kind)
    k = sm.DEF_KINDS[kind]
    sel = np.flatnonzero(kd == int(k))
    if region is not None:
        sel = sel[region[0]: region[0] + region[1]]
    for i, j in sp[sel]:
        ax.plot([x[i, 1], x[j, 1]], [x[i, 0], x[j, 0]], "-", color=KIND_COLORS[k], lw=1.3)
    _outline(ax, mesh, color="k", lw=1.0)
    ax.plot(x[:M, 1], x[:M, 0], ".-", color="0.35", lw=0.5, ms=2)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])


def _limits(axes, meshes, pad=6.0):
    pts = np.concatenate([np.asarray(m.x) for m in meshes])
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    for ax in axes:
        ax.set_xlim(lo[1], hi[1])
        ax.set_ylim(hi[0], lo[0])


def fig_pcs(model, base, length, mode, path, title):
    fig, axes = plt.subplots(4, 3, figsize=(8.4, 6.6))
    meshes = []
    for row, d in enumerate(sm.DEFS):
        key = model.whole(d)
        mdl = model[key]
        if mdl.n_modes <= mode:
            for ax in axes[row]:
                ax.axis("off")
            axes[row, 1].set_title(f"{NAMES[d]}: no mode {mode + 1}", fontsize=7)
            continue
        outs = [aligned(o, base) for o in actuated(model, base, length, key, mode, (-2.0, 0.0, 2.0))]
        meshes += outs
        for col, (k, out) in enumerate(zip((-2, 0, 2), outs)):
            lab = "mean" if k == 0 else rf"${k:+d}\sqrt{{\lambda}}$"
            draw(axes[row, col], base, out, d, f"{NAMES[d]} PC{mode + 1} ({100 * mdl.explained[mode]:.0f} %): {lab}")
    _limits(axes.ravel(), meshes)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def fig_strip(model, base, length, key, mode, sigmas, path, title, region_note, along):
    outs = [aligned(o, base, along) for o in actuated(model, base, length, key, mode, sigmas)]
    fig, axes = plt.subplots(1, len(sigmas), figsize=(2.3 * len(sigmas), 2.3))
    for ax, k, out in zip(axes, sigmas, outs):
        draw(ax, base, out, key[0], rf"${k:+.1f}\sqrt{{\lambda}}$" if k else "mean", region=(key[1], key[2]))
    _limits(axes, outs)
    fig.suptitle(f"{title}: model {key} (def, loc, scl), PC{mode + 1} ({100 * model[key].explained[mode]:.0f} % "
                 f"of its variance), its springs in colour; grey: the mean; {region_note}", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    return outs


def variance_table(model, name):
    rows = []
    for d in sm.DEFS:
        w = model[model.whole(d)]
        per_level = []
        for lvl in range(model.n_levels):
            keys = model.keys(d, lvl)
            per_level.append(dict(level=lvl, scale=keys[0][2], models=len(keys),
                                  with_modes=sum(model[k].n_modes > 0 for k in keys),
                                  total_variance=float(sum(model[k].total_variance for k in keys))))
        rows.append(dict(model=name, kind=d, modes=w.n_modes, n_keep=w.n_keep,
                         explained=[round(float(e), 4) for e in w.explained[:3]],
                         total_variance=float(w.total_variance), levels=per_level))
    return rows


def mni_model(tmp):
    """Train as ``jaxmesh train`` does, from the reference masks of x = 1..6 mm written as PNGs."""
    from jaxmesh.io import write_mask

    files = []
    for x in range(1, 7):
        p = tmp / f"mni_cc_x{x}.png"
        write_mask(p, data.load_mni_slice(x)[1])
        files.append(p)
    return jm.shape.train_from_masks(files, n_medial=M)


def segmentation(model, quick):
    img, ref, _ = data.load_mni_slice(0)
    other = data.load_mni_slice(6)[1]
    # the model's mean shape placed on another slice's outline (the bundled slices share a frame): a start
    # blind to x = 0's reference
    mean_mask = jm.rasterize(model.place(other).mesh, ref.shape)
    inits = {"far: mean shape, (-3, -9.5) px, +6 deg": jm.transform_mask(mean_mask, **FAR),
             "near: x = 6 mm outline, (2, 2) px, +3 deg, x0.95": jm.transform_mask(other, **NEAR),
             "near: mean shape, (2, 2) px, +3 deg, x0.95": jm.transform_mask(mean_mask, **NEAR),
             "far (segmentation issue): x = 6 mm outline, (-4, -8) px, +6 deg, x0.9":
                 jm.transform_mask(other, translation=(-4.0, -8.0), angle=np.deg2rad(6.0), scale=0.9)}
    if quick:
        inits = dict(list(inits.items())[:2])
    ring = {}
    for k in range(1 if quick else 8):
        a = 2 * np.pi * k / 8 + 0.3
        for sgn in (1, -1):
            ring[f"ring {k} {'+' if sgn > 0 else '-'}6"] = jm.transform_mask(
                mean_mask, translation=(10 * np.sin(a), 10 * np.cos(a)), angle=np.deg2rad(6.0 * sgn))
    rows, results = [], {}
    methods = [("model (default)", dict(model=model)), ("no model", {})]
    if not quick:
        methods.append(("model, levels 0 then 1",
                        dict(model=model, schedule=jm.fitting.ModelSchedule(), model_levels=(0, 1))))
        methods.append(("model, creep relaxation", dict(model=model, schedule=jm.fitting.ModelSchedule(relax="creep"))))
    for name, init in {**inits, **ring}.items():
        for method, kw in methods:
            if name.startswith("ring") and method == "model, creep relaxation":
                continue
            t0 = time.perf_counter()
            if "schedule" in kw:
                opts = {k: v for k, v in kw.items() if k not in ("model", "schedule")}
                mask, mesh, info = jm.fitting.segment_with_model(img, init, kw["model"], schedule=kw["schedule"],
                                                                 **opts)
            else:
                mask, mesh, info = jm.segment(img, init, **kw)
            s = summary(mask, ref)
            rows.append(dict(init=name, method=method, init_dice=round(float(summary(init, ref)["dice"]), 4),
                             dice=round(float(s["dice"]), 4), hd95_px=round(float(s["hd95_px"]), 2),
                             seconds=round(time.perf_counter() - t0, 2)))
            results[(name, method)] = (init, mesh)
    return img, ref, rows, results


def fig_segment(img, ref, results, path):
    keys = [k for k in results if not k[0].startswith("ring") and k[1] in ("model (default)", "no model")][:4]
    fig, axes = plt.subplots(2, 2, figsize=(9.0, 4.6))
    for ax, (name, method) in zip(axes.ravel(), keys):
        init, mesh = results[(name, method)]
        d = summary(jm.rasterize(mesh, ref.shape), ref)["dice"]
        ax.imshow(img, cmap="gray")
        ax.contour(init, [0.5], colors="tab:orange", linewidths=0.8, linestyles="--")
        ax.contour(ref, [0.5], colors="lime", linewidths=0.8)
        _outline(ax, mesh, color="red", lw=0.9)
        ax.set_xlim(80, 180)
        ax.set_ylim(135, 70)
        ax.set_title(f"{name}\n{method}: Dice {summary(init, ref)['dice']:.2f} -> {d:.3f}", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("MNI x = 0 with the model of x = 1..6 mm (orange: init, green: reference, red: fit)", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def _write(path, text):
    with atomic_write(path, "w") as fh:
        fh.write(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "pca"))
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    global STEPS
    STEPS = 1500 if args.quick else 3000
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    pop, amps = figure_population(12 if args.quick else 40)
    model = jm.ShapeModel.fit(pop, meshing=dict(sampling="uniform", start="max_col",
                                                population="phantoms + splenium stretch + genu bend"))
    print(model.summary())
    base, length = base_mesh(model)
    fig_pcs(model, base, length, 0, out / "fig12_pc1.png",
            "Paper Fig. 12: 1st PC of each deformation type over the whole CC (models (def, 0, N_def), phantom "
            "population; grey: the mean)")
    fig_pcs(model, base, length, 1, out / "fig13_pc2.png",
            "Paper Fig. 13: 2nd PC of each deformation type over the whole CC (models (def, 0, N_def), phantom "
            "population; grey: the mean)")
    sig = (-3.0, -1.5, 0.0, 1.5, 3.0)
    fig_strip(model, base, length, model.whole("S"), 0, sig, out / "fig14_splenium_stretch.png",
              "Paper Fig. 14, stretching the splenium", "aligned on the genu and body",
              along=np.arange(0, int(0.6 * M)))
    fig_strip(model, base, length, model.whole("B"), 0, sig, out / "fig15_genu_bend.png",
              "Paper Fig. 15, bending the genu", "aligned on the body and splenium",
              along=np.arange(int(0.4 * M), M))
    # where does the stretch mode live? (its squared loadings along the axis)
    s_mode = model[model.whole("S")].modes[:, 0]
    b_mode = model[model.whole("B")].modes[:, 0]
    support = {"S_pc1_mass_in_last_third": float(np.sum(s_mode[-(M - 1) // 3:] ** 2)),
               "B_pc1_mass_in_first_third": float(np.sum(b_mode[: (M - 2) // 3] ** 2))}

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        mmodel = mni_model(Path(tmp))
    print(mmodel.summary())
    mbase, mlength = base_mesh(mmodel, length=95.0)
    fig_pcs(mmodel, mbase, mlength, 0, out / "mni_pcs.png",
            "1st principal components of the MNI model (x = 1..6 mm, one symmetric brain: small variation)")
    var = variance_table(model, "phantoms") + variance_table(mmodel, "MNI x=1..6")
    _write(out / "variance.json", json.dumps(dict(rows=var, support=support, population_amplitudes=dict(
        stretch_K=[float(amps[:, 0].min()), float(amps[:, 0].max())],
        bend_K=[float(amps[:, 1].min()), float(amps[:, 1].max())])), indent=1))
    lines = ["| model | def | modes | kept | explained (PC1, PC2, PC3) | total variance | models with modes per "
             "level (scale) |", "|---|---|---|---|---|---|---|"]
    for r in var:
        lev = ", ".join(f"{lv['with_modes']}/{lv['models']} ({lv['scale']})" for lv in r["levels"])
        ex = ", ".join(f"{100 * e:.0f} %" for e in r["explained"])
        lines.append(f"| {r['model']} | {r['kind']} | {r['modes']} | {r['n_keep']} | {ex} | "
                     f"{r['total_variance']:.2e} | {lev} |")
    lines.append("")
    lines.append(f"Phantom model: {100 * support['S_pc1_mass_in_last_third']:.0f} % of the S PC1 loadings lie in "
                 f"the splenium third of the axis, {100 * support['B_pc1_mass_in_first_third']:.0f} % of the B PC1 "
                 "loadings in the genu third.")
    _write(out / "variance.md", "\n".join(lines) + "\n")

    img, ref, rows, results = segmentation(mmodel, args.quick)
    fig_segment(img, ref, results, out / "segment_mni.png")
    ring = {m: [r["dice"] for r in rows if r["init"].startswith("ring") and r["method"] == m]
            for m in ("model (default)", "no model", "model, levels 0 then 1")}
    ring = {m: v for m, v in ring.items() if v}
    stats = {m: dict(min=min(v), mean=round(float(np.mean(v)), 4), n=len(v)) for m, v in ring.items()}
    ring_init = [r["init_dice"] for r in rows if r["init"].startswith("ring") and r["method"] == "no model"]
    _write(out / "segment.json", json.dumps(dict(rows=rows, ring=stats, ring_init_dice=[min(ring_init),
                                                                                        max(ring_init)]), indent=1))
    tab = ["| init | method | init Dice | Dice | HD95 px | s |", "|---|---|---|---|---|---|"]
    tab += [f"| {r['init']} | {r['method']} | {r['init_dice']:.3f} | {r['dice']:.4f} | {r['hd95_px']:.2f} | "
            f"{r['seconds']:.1f} |" for r in rows if not r["init"].startswith("ring")]
    tab.append("")
    tab.append(f"Ring of {stats['no model']['n']} far inits (the mean shape shifted 10 px in "
               f"{stats['no model']['n'] // 2} directions, rotated +-6 degrees; init Dice "
               f"{min(ring_init):.2f}-{max(ring_init):.2f}): "
               + "; ".join(f"{m}: Dice min {v['min']:.4f}, mean {v['mean']:.4f}" for m, v in stats.items())
               + ". Seconds include compilation on the first fit of each method.")
    _write(out / "segment.md", "\n".join(tab) + "\n")
    print("\n".join(tab))
    print(f"figures_pca: wrote {out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
