"""The speed / accuracy trade of segmentation: Dice, HD95 and wall time against the knobs users turn.

Usage::

    python experiments/speed_accuracy.py [--quick] [--out results/speed_accuracy]

Cases: MNI slices x = 0, 3, 6 mm, each with a shape model trained on the other
slices (leave one out; x = 0 uses x = 1..6 as in the shape-model issue), from a
near start (the model's mean shape placed on the reference, shifted (2, 2) px,
rotated 3 degrees, 5% small) and a far start (shifted (-3, -9.5) px, rotated 6
degrees). Every configuration runs every case; times are medians of the fits
after a compiling run per slice (each slice's leave-one-out model has its own
number of modes, so its own compiled shapes), each case the median of 3 fits, measured
side by side in this process.

Axes (one row per configuration): fit method (dynamic; dynamic with the model's
schedule; gradient by implicit equilibrium; gradient by backpropagation through
the eq. 4 scan), dt / steps / integrator of the dynamics, mesh resolution
(n_medial), float32 vs float64, and the number of modes and regional models.

Writes ``speed_accuracy.md``, ``speed_accuracy.json`` and ``pareto.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # float64 runs need it; float32 is passed explicitly

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh import data  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.metrics import summary  # noqa: E402
from jaxmesh.viz import save_figure  # noqa: E402

STARTS = {"near": dict(translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95),
          "far": dict(translation=(-3.0, -9.5), angle=np.deg2rad(6.0), scale=1.0)}


def _preset(cfg):
    """The fields in which a preset differs from the default GradientConfig."""
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)
            if getattr(cfg, f.name) != getattr(jm.GradientConfig(), f.name)}


FAST = _preset(jm.GradientConfig.fast())
WITH_OPS = _preset(jm.GradientConfig.with_operators())

# name -> (method, n_medial, dtype, uses model, options)
CONFIGS = {
    "dynamic (default)": ("dynamic", 30, "float32", False, {}),
    "dynamic dt=0.05": ("dynamic", 30, "float32", False, dict(dt=0.05)),
    "dynamic dt=0.14": ("dynamic", 30, "float32", False, dict(dt=0.14)),
    "dynamic steps=150": ("dynamic", 30, "float32", False, dict(steps=150)),
    "dynamic steps=1000": ("dynamic", 30, "float32", False, dict(steps=1000)),
    "dynamic verlet dt=0.09": ("dynamic", 30, "float32", False, dict(integrator="verlet", dt=0.09)),
    "dynamic implicit_euler dt=0.5": ("dynamic", 30, "float32", False, dict(integrator="implicit_euler", dt=0.5,
                                                                           steps=100)),
    "dynamic n_medial=15": ("dynamic", 15, "float32", False, {}),
    "dynamic n_medial=45": ("dynamic", 45, "float32", False, {}),
    "dynamic float64": ("dynamic", 30, "float64", False, {}),
    "dynamic + model schedule": ("dynamic", 30, "float32", True, {}),
    "gradient implicit + model (default)": ("gradient", 30, "float32", True, {}),
    "gradient bptt + model": ("gradient", 30, "float32", True, dict(equilibrium="bptt")),
    "gradient implicit, no model": ("gradient", 30, "float32", False, {}),
    "gradient implicit, 1 mode per model": ("gradient", 30, "float32", True, dict(model_modes=1)),
    "gradient implicit, all modes": ("gradient", 30, "float32", True, dict(model_modes="all")),
    "gradient implicit, levels 0+1": ("gradient", 30, "float32", True, dict(model_levels=(0, 1))),
    "gradient implicit n_medial=45": ("gradient", 45, "float32", True, {}),
    "gradient implicit float64": ("gradient", 30, "float64", True, {}),
    "gradient fast preset": ("gradient", 30, "float32", True, FAST),
    "gradient + operator stage": ("gradient", 30, "float32", True, WITH_OPS),
}
REPEATS = 3  # timed fits per case (the median is kept): single fits on a shared machine are noisy
QUICK = ("dynamic (default)", "gradient implicit + model (default)", "gradient fast preset")


def cases(quick):
    xs = (0,) if quick else (0, 3, 6)
    out = []
    for x in xs:
        img, ref, _ = data.load_mni_slice(x)
        train = [k for k in data.mni_slices() if k != x]
        out.append(dict(x=x, image=img, ref=ref, train=[data.load_mni_slice(k)[1] for k in train]))
    return out


_MODELS = {}


def model_for(case, n_medial):
    key = (case["x"], n_medial)
    if key not in _MODELS:
        _MODELS[key] = jm.ShapeModel.fit([jm.mesh_from_mask(m, n_medial=n_medial) for m in case["train"]])
    return _MODELS[key]


def init_mask(case, start):
    mean = jm.rasterize(model_for(case, 30).place(case["ref"]).mesh, case["ref"].shape)
    return jm.transform_mask(mean, **STARTS[start])


def run(quick, out: Path):
    names = QUICK if quick else tuple(CONFIGS)
    cs = cases(quick)
    rows = []
    for name in names:
        method, n_medial, dtype, use_model, opts = CONFIGS[name]
        results, warm = [], set()
        for case in cs:
            model = model_for(case, n_medial) if use_model else None
            for start in STARTS:
                init = init_mask(case, start)
                kw = dict(method=method, model=model, dtype=dtype, **opts)
                if model is None:
                    kw["n_medial"] = n_medial
                if case["x"] not in warm:  # compile: each slice has its own model, so its own shapes
                    jm.segment(case["image"], init, **kw)
                    warm.add(case["x"])
                times = []
                for _ in range(REPEATS):
                    t0 = time.perf_counter()
                    mask, mesh, info = jm.segment(case["image"], init, **kw)
                    times.append(time.perf_counter() - t0)
                seconds = float(np.median(times))
                s = summary(mask, case["ref"])
                results.append(dict(x=case["x"], start=start, seconds=seconds, **s))
        d = np.array([r["dice"] for r in results])
        row = dict(config=name, method=method, n_medial=n_medial, dtype=dtype, model=use_model, options=opts,
                   mean_dice=float(d.mean()), min_dice=float(d.min()),
                   far_dice=float(np.mean([r["dice"] for r in results if r["start"] == "far"])),
                   near_dice=float(np.mean([r["dice"] for r in results if r["start"] == "near"])),
                   hd95_px=float(np.median([r["hd95_px"] for r in results])),
                   seconds=float(np.median([r["seconds"] for r in results])), cases=results)
        rows.append(row)
        print(f"{name:38s} Dice mean {row['mean_dice']:.3f} (near {row['near_dice']:.3f}, far {row['far_dice']:.3f},"
              f" min {row['min_dice']:.3f}), HD95 {row['hd95_px']:.2f} px, {row['seconds']:.3f} s", flush=True)
    report(rows, out, quick)
    return rows


def _pareto(rows):
    front = []
    for r in sorted(rows, key=lambda r: r["seconds"]):
        if not front or r["mean_dice"] > front[-1]["mean_dice"]:
            front.append(r)
    return front


def report(rows, out: Path, quick):
    out.mkdir(parents=True, exist_ok=True)
    front = _pareto(rows)
    fig, ax = plt.subplots(figsize=(8, 5))
    for r in rows:
        c = "#d62728" if r["method"] == "gradient" else "#1f77b4"
        ax.plot(r["seconds"], r["mean_dice"], "o", color=c, ms=6 if r in front else 4)
        ax.annotate(r["config"], (r["seconds"], r["mean_dice"]), fontsize=6, xytext=(3, 2),
                    textcoords="offset points")
    ax.plot([r["seconds"] for r in front], [r["mean_dice"] for r in front], "k--", lw=0.8, label="Pareto front")
    ax.plot([], [], "o", color="#1f77b4", label="dynamic")
    ax.plot([], [], "o", color="#d62728", label="gradient")
    ax.set_xscale("log")
    ax.set_xlabel("median wall time per slice, s (after compilation)")
    ax.set_ylabel("mean Dice (MNI x = 0, 3, 6; near and far starts)")
    ax.legend(fontsize=8)
    ax.set_title("jaxmesh speed / accuracy", fontsize=10)
    save_figure(fig, out / "pareto.png")
    good = [r for r in rows if r["min_dice"] >= 0.90]
    fast = min(good, key=lambda r: r["seconds"]) if good else None
    best = max(rows, key=lambda r: (round(r["mean_dice"], 3), -r["seconds"]))
    lines = ["# Speed / accuracy", "",
             f"Command: `python experiments/speed_accuracy.py{' --quick' if quick else ''}` "
             f"({jax.default_backend()}, jax {jax.__version__}). Mean over MNI x = 0, 3, 6 (leave-one-out models), "
             "near and far starts; time = median over the slices of the median of 3 fits each, after compilation.", "",
             "| configuration | method | n_medial | dtype | model | mean Dice | near | far | min | median HD95 px | "
             "median s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        used = "yes" if r["model"] else "no"
        lines.append(f"| {r['config']} | {r['method']} | {r['n_medial']} | {r['dtype']} | {used}"
                     f" | {r['mean_dice']:.3f} | {r['near_dice']:.3f} | {r['far_dice']:.3f} | {r['min_dice']:.3f} | "
                     f"{r['hd95_px']:.2f} | {r['seconds']:.3f} |")
    lines += ["", f"Most accurate: **{best['config']}** (mean Dice {best['mean_dice']:.3f}, {best['seconds']:.3f} s).",
              (f"Fastest with every case >= 0.90: **{fast['config']}** (mean Dice {fast['mean_dice']:.3f}, "
               f"{fast['seconds']:.3f} s)." if fast else "No configuration kept every case >= 0.90."),
              "Pareto front: " + ", ".join(r["config"] for r in front) + ".", "", "![Pareto plot](pareto.png)"]
    with atomic_write(out / "speed_accuracy.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "speed_accuracy.json", "w") as f:
        json.dump(rows, f, indent=1, default=str)
    print("\n".join(lines))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="three configurations on x = 0 (for the tests)")
    p.add_argument("--out", default="results/speed_accuracy")
    a = p.parse_args(argv)
    run(a.quick, Path(a.out))


if __name__ == "__main__":
    main()
