"""The speed / accuracy trade of segmentation: Dice, HD95, wall time and equilibrium residual against the knobs.

Usage::

    python experiments/speed_accuracy.py [--split test|dev] [--quick] [--config NAME]... [--in-process]
                                         [--out results/speed_accuracy]

Cases: the unperturbed images of a split of ``experiments/splits.py`` (test by default: MNI x = 1, 2,
4, 5 at 1 mm, x = 2, 5 at 2 mm, phantoms 1000..1011), from its near and far starts (never built from
the reference), each with the shape model of its dev training set where a configuration uses one.
Every configuration runs every case; times are medians of :data:`REPEATS` fits per case after a
compiling fit per image shape and model, measured side by side in one run (each configuration in its
own fresh worker process, one at a time; ``--in-process``: all in this one); the row's time is the
median over the cases. ``residual``: for the gradient fits the largest final force residual of
the equilibrium (Newton, or eq. 4 for BPTT; :func:`jaxmesh.equilibrium.force_residual`, ks x px) over
the cases' gradient stages, for the dynamic fits the largest final node speed of their last stage
(px per time unit).

Axes (one row per configuration): fit method (dynamic; dynamic with the model's schedule; gradient
by implicit equilibrium; gradient by backpropagation through the eq. 4 scan), dt / steps /
integrator of the dynamics, mesh resolution (n_medial), float32 vs float64, and the number of
modes and regional models.

Writes ``speed_accuracy.md``, ``speed_accuracy.json`` and ``pareto.png``.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # float64 runs need it; float32 is passed explicitly

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import splits  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.metrics import summary  # noqa: E402
from jaxmesh.viz import save_figure  # noqa: E402


def _preset(cfg):
    """The options (flat names) in which a preset differs from the default GradientConfig."""
    default = jm.GradientConfig().flat()
    return {k: v for k, v in cfg.flat().items() if v != default[k]}


FAST = _preset(jm.GradientConfig.fast())
WITH_OPS = _preset(jm.GradientConfig.with_operators())

# name -> (method, n_medial, dtype, uses model, options)
CONFIGS = {
    "dynamic (default)": ("dynamic", 30, "float32", False, {}),
    "dynamic dt=0.05": ("dynamic", 30, "float32", False, dict(dt=0.05)),
    "dynamic steps=400": ("dynamic", 30, "float32", False, dict(steps=400)),
    "dynamic, no relaxation bound": ("dynamic", 30, "float32", False, dict(relax_bound=None)),
    "dynamic verlet dt=0.09": ("dynamic", 30, "float32", False, dict(integrator="verlet", dt=0.09)),
    "dynamic implicit_euler dt=0.5": ("dynamic", 30, "float32", False, dict(integrator="implicit_euler", dt=0.5,
                                                                           steps=100)),
    "dynamic, no stretch": ("dynamic", 30, "float32", False, dict(stretches=(1.0,))),
    "dynamic n_medial=15": ("dynamic", 15, "float32", False, {}),
    "dynamic n_medial=45": ("dynamic", 45, "float32", False, {}),
    "dynamic float64": ("dynamic", 30, "float64", False, {}),
    "dynamic + model schedule": ("dynamic", 30, "float32", True, {}),
    "gradient implicit + model (default)": ("gradient", 30, "float32", True, {}),
    "gradient bptt + model": ("gradient", 30, "float32", True, dict(equilibrium="bptt")),
    "gradient implicit, no model": ("gradient", 30, "float32", False, {}),
    "gradient implicit, no model, no stretch": ("gradient", 30, "float32", False, dict(stretches=(1.0,))),
    "gradient implicit + model, no relaxation": ("gradient", 30, "float32", True, dict(relax_ks=None)),
    "gradient implicit, 1 mode per model": ("gradient", 30, "float32", True, dict(model_modes=1)),
    "gradient implicit, all modes": ("gradient", 30, "float32", True, dict(model_modes="all")),
    "gradient implicit, levels 0+1": ("gradient", 30, "float32", True, dict(model_levels=(0, 1))),
    "gradient implicit n_medial=45": ("gradient", 45, "float32", True, {}),
    "gradient implicit float64": ("gradient", 30, "float64", True, {}),
    "gradient fast preset": ("gradient", 30, "float32", True, FAST),
    "gradient + operator stage": ("gradient", 30, "float32", True, WITH_OPS),
}
REPEATS = 3  # timed fits per case (the median is kept): single fits on a shared machine are noisy
QUICK = ("dynamic (default)", "gradient implicit + model (default)", "gradient bptt + model")


def cases(split, quick):
    out = [c for c in splits.cases(split, quick) if c.perturbation == "none"]
    return out[:2] if quick else out


def residual(info):
    """The largest equilibrium residual of a fit (see the module docstring) and what it measures."""
    res = [s.details["equilibrium_residual"] for s in info.stages if "equilibrium_residual" in s.details]
    if res:
        return float(max(res)), "force"
    speed = [s.details["max_speed"] for s in info.stages if "max_speed" in s.details]
    return (float(speed[-1]), "speed") if speed else (float("nan"), "")


def run_config(name, split, quick):
    """One configuration's row: every case of the split from both starts (see the module docstring)."""
    method, n_medial, dtype, use_model, opts = CONFIGS[name]
    results, warm, skipped = [], set(), []
    for case in cases(split, quick):
        model = splits.model_for(case, n_medial) if use_model else None
        try:  # a mesh of n_medial nodes needs a medial axis of n_medial - 1 px (a 2 mm slice is too short for 45)
            jm.mesh_from_mask(splits.start_mask(case, "near"), n_medial=n_medial)
        except ValueError:
            skipped.append(case.name)
            continue
        for start in splits.STARTS:
            init = splits.start_mask(case, start)
            kw = dict(method=method, model=model, dtype=dtype, pixel_mm=case.pixel_mm, **opts)
            if model is None:
                kw["n_medial"] = n_medial
            key = (case.image.shape, case.model_key if use_model else None)
            if key not in warm:  # compile: each image shape and model has its own compiled shapes
                jm.segment(case.image, init, **kw)
                warm.add(key)
            times = []
            for _ in range(REPEATS):
                t0 = time.perf_counter()
                mask, mesh, info = jm.segment(case.image, init, **kw)
                times.append(time.perf_counter() - t0)
            s = summary(mask, case.reference, pixel_mm=case.pixel_mm)
            res, kind = residual(info)
            results.append(dict(case=case.name, start=start, seconds=float(np.median(times)), residual=res,
                                residual_kind=kind, warnings=list(info.warnings), **s))
    d = np.array([r["dice"] for r in results])
    row = dict(config=name, method=method, n_medial=n_medial, dtype=dtype, model=use_model, options=opts,
               mean_dice=float(d.mean()), min_dice=float(d.min()),
               far_dice=float(np.mean([r["dice"] for r in results if r["start"] == "far"])),
               near_dice=float(np.mean([r["dice"] for r in results if r["start"] == "near"])),
               hd95_px=float(np.median([r["hd95_px"] for r in results])),
               seconds=float(np.median([r["seconds"] for r in results])),
               residual=float(np.nanmax([r["residual"] for r in results])),
               residual_kind=results[0]["residual_kind"],
               unconverged=int(sum(bool(r["warnings"]) for r in results)), skipped=skipped, cases=results)
    print(f"{name:42s} Dice mean {row['mean_dice']:.3f} (near {row['near_dice']:.3f}, far {row['far_dice']:.3f},"
          f" min {row['min_dice']:.3f}), HD95 {row['hd95_px']:.2f} px, {row['seconds']:.3f} s, residual "
          f"{row['residual']:.2g} ({row['residual_kind']})", flush=True)
    return row


def run(split, quick, out: Path, names=None, isolate=True):
    """Every configuration of ``names`` (default: all; ``quick``: :data:`QUICK`), one after the other.

    ``isolate``: each configuration in a fresh worker process, one at a time, so the timings stay side by
    side while no process holds every configuration's compiled programs (all 23 in one process ran out
    of LLVM memory on a 24 GiB machine). The compile cache on disk is shared, so a worker pays only its
    own configuration's compilation, which the timings exclude.
    """
    given = tuple(names or ())
    names = given or (QUICK if quick else tuple(CONFIGS))
    if isolate:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx, max_tasks_per_child=1) as pool:
            rows = list(pool.map(run_config, names, [split] * len(names), [quick] * len(names)))
    else:
        rows = [run_config(name, split, quick) for name in names]
    report(rows, out, split, quick, len(cases(split, quick)), given)
    return rows


def _pareto(rows):
    front = []
    for r in sorted(rows, key=lambda r: r["seconds"]):
        if not front or r["mean_dice"] > front[-1]["mean_dice"]:
            front.append(r)
    return front


def report(rows, out: Path, split, quick, n_cases, names=()):
    """Write the table, the picks and the Pareto plot. Only configurations that fit every image are picked or
    on the front: one that skips images (a mesh too fine for a 2 mm slice) is scored on the easier rest."""
    out.mkdir(parents=True, exist_ok=True)
    complete = [r for r in rows if not r["skipped"]]
    front = _pareto(complete)
    fig, ax = plt.subplots(figsize=(8, 5))
    for r in rows:  # named on the plot: the front and the defaults; the rest by the table
        c = "#d62728" if r["method"] == "gradient" else "#1f77b4"
        ax.plot(r["seconds"], r["mean_dice"], "o", ms=6 if r in front else 4, color=c,
                mfc="none" if r["skipped"] else c)
        if r in front or "(default)" in r["config"]:
            ax.annotate(r["config"], (r["seconds"], r["mean_dice"]), fontsize=6, xytext=(3, 2),
                        textcoords="offset points")
    ax.plot([], [], "o", color="0.4", mfc="none", label="skips images (not picked)")
    ax.plot([r["seconds"] for r in front], [r["mean_dice"] for r in front], "k--", lw=0.8, label="Pareto front")
    ax.plot([], [], "o", color="#1f77b4", label="dynamic")
    ax.plot([], [], "o", color="#d62728", label="gradient")
    ax.axvline(0.25, color="0.6", lw=0.8, ls=":", label="0.25 s target")
    ax.set_xscale("log")
    ax.set_xlabel("median wall time per slice, s (after compilation)")
    ax.set_ylabel(f"mean Dice ({split} split, unperturbed; near and far starts)")
    ax.legend(fontsize=8)
    ax.set_title(f"jaxmesh speed / accuracy ({split} split)", fontsize=10)
    save_figure(fig, out / "pareto.png")
    good = [r for r in complete if r["min_dice"] >= 0.80 and r["seconds"] <= 0.25]
    best = max(good or complete or rows, key=lambda r: (round(r["mean_dice"], 3), -r["seconds"]))
    fast = min((r for r in complete if r["min_dice"] >= 0.80), key=lambda r: r["seconds"], default=None)
    cmd = f"python experiments/speed_accuracy.py{' --split ' + split if split != 'test' else ''}" \
          f"{' --quick' if quick else ''}" + "".join(f" --config {n!r}" for n in (names or ()))
    lines = ["# Speed / accuracy", "",
             f"Command: `{cmd}` ({jax.default_backend()}, jax {jax.__version__}). The {n_cases} unperturbed "
             f"{split} images of experiments/splits.py, near and far starts; time = median over the cases of the "
             f"median of {REPEATS} fits each, after compilation. Residual: force (ks x px) for the gradient fits' "
             "equilibria, final node speed (px per time unit) for the dynamic fits.", "",
             "| configuration | method | n_medial | dtype | model | mean Dice | near | far | min | median HD95 px | "
             "median s | residual | unconverged fits | images skipped |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        used = "yes" if r["model"] else "no"
        lines.append(f"| {r['config']} | {r['method']} | {r['n_medial']} | {r['dtype']} | {used}"
                     f" | {r['mean_dice']:.3f} | {r['near_dice']:.3f} | {r['far_dice']:.3f} | {r['min_dice']:.3f} | "
                     f"{r['hd95_px']:.2f} | {r['seconds']:.3f} | {r['residual']:.2g} ({r['residual_kind']}) | "
                     f"{r['unconverged']} | {len(r['skipped']) or ''} |")
    lines += ["", "The picks and the front count only configurations that fit every image (none skipped).",
              "", f"Recommended (most accurate with every case >= 0.80 within 0.25 s, on {split}): "
                  f"**{best['config']}** (mean Dice {best['mean_dice']:.3f}, {best['seconds']:.3f} s).",
              (f"Fastest with every case >= 0.80: **{fast['config']}** (mean Dice {fast['mean_dice']:.3f}, "
               f"{fast['seconds']:.3f} s)." if fast else "No configuration kept every case >= 0.80."),
              "Pareto front: " + ", ".join(r["config"] for r in front) + ".", "", "![Pareto plot](pareto.png)"]
    with atomic_write(out / "speed_accuracy.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "speed_accuracy.json", "w") as f:
        json.dump(dict(split=split, rows=rows, recommended=best["config"], defaults=splits.fit_defaults()), f, indent=1,
                  default=str)
    print("\n".join(lines))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", default="test", choices=["test", "dev"])
    p.add_argument("--quick", action="store_true", help="three configurations on two images (for the tests)")
    p.add_argument("--config", action="append", choices=list(CONFIGS), default=None,
                   help="run only this configuration (repeatable; default: all of them)")
    p.add_argument("--in-process", action="store_true",
                   help="run every configuration in this process (default: a fresh process for each)")
    p.add_argument("--out", default="results/speed_accuracy")
    a = p.parse_args(argv)
    run(a.split, a.quick, Path(a.out), a.config, isolate=not a.in_process)


if __name__ == "__main__":
    main()
