"""Is the boundary energy informative? E along lines in theta on a real slice, and the equilibrium paths.

Usage::

    python experiments/figures_gradfit.py [--quick] [--out results/gradfit]

1. ``energy_lines.png``: the gradient fit's energy ``E(theta)`` on the MNI
   mid-sagittal slice (model trained on x = 1..6 mm, its mean placed on the
   reference) as the pose moves along a line: a horizontal shift, a vertical
   shift, a rotation and a scaling, at each sigma of the schedule. A clear basin
   at 0 means the gradient points the right way from several px off.
2. ``equilibrium.md`` / ``.json``: the fast equilibrium path (Newton + implicit
   gradient) against the reference (paper eq. 4 to convergence, gradient by
   backpropagation through the scan): agreement of the equilibria and of the
   gradients, and the time of each (medians, side by side in one process);
   and the batched fits: slices per second of ``jm.fit_batch`` for batches of
   1, 16 and 64 against fitting the slices one by one.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh import data  # noqa: E402
from jaxmesh.equilibrium import equilibrium, force_residual  # noqa: E402
from jaxmesh.fitting.gradient import GradientConfig, initial_theta, make_energy, make_problem, prepare  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.metrics import dice  # noqa: E402
from jaxmesh.viz import save_figure  # noqa: E402


def _median(fn, reps):
    jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def energy_lines(out: Path, quick: bool):
    model = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=30) for x in range(1, 7)])
    img, ref, _ = data.load_mni_slice(0)
    cfg = GradientConfig()
    # the energy landscape around the answer (an analysis, not a fit: no start is built from it)
    prep = prepare(img, ref, cfg, model=model, dtype="float64")
    energy = make_energy(cfg, tuple(cfg.optim.operators))
    theta = initial_theta(prep, tuple(cfg.optim.operators))
    theta = {**theta, "pose": jnp.zeros(4)}  # the model's mean placed on the reference: the answer is pose 0
    x0 = prep.base.x
    n = 17 if quick else 41
    lines = {
        "horizontal shift (px)": (np.linspace(-16, 16, n), 1),
        "vertical shift (px)": (np.linspace(-16, 16, n), 0),
        "rotation (degrees)": (np.linspace(-20, 20, n), 2),
        "scale": (np.linspace(0.75, 1.3, n), 3),
    }
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.4))
    minima = {}
    for sigma in cfg.energy.sigmas:
        prob = make_problem(prep, sigma)
        f = jax.jit(lambda th: energy(th, prob, x0)[0])
        for ax, (label, (vals, k)) in zip(axes, lines.items()):
            es = []
            for v in vals:
                q = np.zeros(4)
                q[k] = np.deg2rad(v) if k == 2 else (np.log(v) if k == 3 else v)
                es.append(float(f({**theta, "pose": jnp.asarray(q)})))
            es = np.array(es)
            ax.plot(vals, es - es.min(), label=f"sigma = {sigma:g} px")
            minima[(label, sigma)] = float(vals[int(np.argmin(es))])
            ax.set_xlabel(label)
    for ax in axes:
        ax.axvline(1.0 if "scale" in ax.get_xlabel() else 0.0, color="k", lw=0.6, ls=":")
        ax.set_ylabel("E - min E")
    axes[0].legend(fontsize=7)
    fig.suptitle("Gradient-fit energy along lines in theta, MNI x = 0 (answer: dotted line)", fontsize=10)
    save_figure(fig, out / "energy_lines.png")
    return minima


def equilibrium_paths(quick: bool):
    rows = []
    for dtype in ("float64", "float32"):
        mesh = jm.mesh_from_mask(data.load_mni_slice(0)[1], n_medial=30, dtype=dtype)
        c = jm.operators.medial_point(mesh, 0.5)
        rest = jm.bend(jm.local_scale(mesh, center=c, radius=15.0, amplitude=1.3), center=c, radius=20.0,
                       amplitude=1.2).rest
        w = jnp.asarray(np.random.default_rng(0).normal(size=mesh.x.shape), dtype)
        steps = 400 if quick else 3000

        def loss(r, method):
            if method == "newton":
                return jnp.sum(equilibrium(mesh, rest=r, method="newton", iters=8) * w)
            return jnp.sum(equilibrium(mesh, rest=r, method="dynamics", steps=steps, dt=0.1, kv=1.0,
                                       checkpoint=True) * w)

        f_n = jax.jit(lambda r: equilibrium(mesh, rest=r, method="newton", iters=8))
        f_d = jax.jit(lambda r: equilibrium(mesh, rest=r, method="dynamics", steps=steps, dt=0.1, kv=1.0))
        g_n = jax.jit(jax.grad(lambda r: loss(r, "newton")))
        g_d = jax.jit(jax.grad(lambda r: loss(r, "dynamics")))
        reps = 3 if quick else 15
        xn, xd = f_n(rest), f_d(rest)
        gn, gd = g_n(rest), g_d(rest)
        row = dict(dtype=dtype, nodes=mesh.n_nodes, springs=mesh.n_springs, eq4_steps=steps,
                   max_x_diff_px=float(jnp.max(jnp.abs(xn - xd))),
                   newton_residual=float(force_residual(xn, mesh, rest=rest)),
                   eq4_residual=float(force_residual(xd, mesh, rest=rest)),
                   grad_rel_diff=float(jnp.linalg.norm(gn - gd) / jnp.linalg.norm(gd)),
                   newton_forward_ms=1e3 * _median(lambda: f_n(rest), reps),
                   newton_grad_ms=1e3 * _median(lambda: g_n(rest), reps),
                   eq4_forward_ms=1e3 * _median(lambda: f_d(rest), reps),
                   eq4_grad_ms=1e3 * _median(lambda: g_d(rest), reps))
        row["implicit_ratio"] = row["newton_grad_ms"] / row["newton_forward_ms"]
        row["bptt_ratio"] = row["eq4_grad_ms"] / row["eq4_forward_ms"]
        row["speedup_forward"] = row["eq4_forward_ms"] / row["newton_forward_ms"]
        row["speedup_grad"] = row["eq4_grad_ms"] / row["newton_grad_ms"]
        rows.append(row)
    return rows


def batch_throughput(quick: bool):
    """Slices per second of ``jm.fit_batch`` for batches of 1, 16 and 64 (after a compiling run of each size).

    The slices are the bundled MNI slices x = 0..6 (cycled), each from an init made of another slice's
    reference moved by a random near-to-far similarity; one model of x = 1..6 for all. The single-image
    loop (``jm.segment(..., method="gradient")`` one after another) is measured beside it.
    """
    rng = np.random.default_rng(1)
    model = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=30) for x in range(1, 7)])
    slices = [data.load_mni_slice(x) for x in data.mni_slices()]
    n_max = 16 if quick else 64
    images, inits, refs = [], [], []
    for k in range(n_max):
        img, ref, _ = slices[k % len(slices)]
        src = slices[(k + 3) % len(slices)][1]
        init = jm.transform_mask(src, translation=tuple(rng.uniform(-6, 6, 2)), angle=float(rng.uniform(-0.1, 0.1)),
                                 scale=float(rng.uniform(0.9, 1.0)))
        images.append(img), inits.append(init), refs.append(ref)
    rows = []
    for b in ((1, 16) if quick else (1, 16, 64)):
        jm.fit_batch(images[:b], inits[:b], model=model, dtype="float32")  # compile this batch size
        t0 = time.perf_counter()
        out = jm.fit_batch(images[:b], inits[:b], model=model, dtype="float32")
        batch_s = time.perf_counter() - t0
        d = [dice(m, r) for (m, _), r in zip(out, refs[:b])]
        for _ in range(2):  # the first pass compiles (once per quantised boundary sampling), the second is timed
            t0 = time.perf_counter()
            for img, init in zip(images[:b], inits[:b]):
                jm.segment(img, init, method="gradient", model=model, dtype="float32")
            loop_s = time.perf_counter() - t0
        rows.append(dict(batch=b, batch_s=batch_s, slices_per_s=b / batch_s, loop_s=loop_s,
                         loop_slices_per_s=b / loop_s, mean_dice=float(np.mean(d)), min_dice=float(np.min(d))))
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="results/gradfit")
    a = p.parse_args(argv)
    out = Path(a.out)
    minima = energy_lines(out, a.quick)
    rows = equilibrium_paths(a.quick)
    lines = ["# Equilibrium paths: Newton + implicit gradient vs paper eq. 4 + backprop through the scan", "",
             f"Command: `python experiments/figures_gradfit.py{' --quick' if a.quick else ''}`. The CC mesh of MNI "
             "x = 0 (n_medial = 30), rest lengths from a local scale and a bend; loss = a random linear function of "
             "the equilibrium. The equilibrium holds the springs and a weak tether (eps = 0.05), no image force. "
             "Residual: the largest net force on a node at the end (jaxmesh.equilibrium.force_residual, ks x px).", "",
             "| dtype | nodes | springs | eq. 4 steps | Newton residual | eq. 4 residual | max x diff px | "
             "grad rel. diff | Newton fwd ms | implicit grad ms | grad/fwd | eq. 4 fwd ms | BPTT grad ms | grad/fwd | "
             "speed-up fwd | speed-up grad |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['dtype']} | {r['nodes']} | {r['springs']} | {r['eq4_steps']} | "
                     f"{r['newton_residual']:.1e} | {r['eq4_residual']:.1e} | {r['max_x_diff_px']:.2e} | "
                     f"{r['grad_rel_diff']:.2e} | {r['newton_forward_ms']:.2f} | {r['newton_grad_ms']:.2f} | "
                     f"{r['implicit_ratio']:.2f} | {r['eq4_forward_ms']:.1f} | {r['eq4_grad_ms']:.1f} | "
                     f"{r['bptt_ratio']:.2f} | {r['speedup_forward']:.1f} | {r['speedup_grad']:.1f} |")
    batches = batch_throughput(a.quick)
    lines += ["", "Batched gradient fits (`jm.fit_batch`: one compiled program, called once per stage for the "
              "whole batch) against fitting the same slices one by one (`jm.segment(..., method=\"gradient\")`); "
              "MNI slices x = 0..6 cycled, random starts within 6 px / 6 degrees / 10% small, one model of "
              "x = 1..6:", "",
              "| batch | batch s | slices/s (batch) | one-by-one s | slices/s (one by one) | mean Dice | min Dice |",
              "|---|---|---|---|---|---|---|"]
    for r in batches:
        lines.append(f"| {r['batch']} | {r['batch_s']:.2f} | {r['slices_per_s']:.2f} | {r['loop_s']:.2f} | "
                     f"{r['loop_slices_per_s']:.2f} | {r['mean_dice']:.3f} | {r['min_dice']:.3f} |")
    lines += ["", "Energy minima along the lines of `energy_lines.png` (the answer is 0, or 1 for the scale):", ""]
    for (label, sigma), v in minima.items():
        lines.append(f"- {label}, sigma {sigma:g}: minimum at {v:.3g}")
    lines += ["", "![energy lines](energy_lines.png)"]
    with atomic_write(out / "equilibrium.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "equilibrium.json", "w") as f:
        json.dump(dict(paths=rows, batches=batches,
                       minima={f"{k[0]} @ sigma {k[1]}": v for k, v in minima.items()}), f, indent=1)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
