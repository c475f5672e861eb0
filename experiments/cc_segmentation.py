"""Corpus callosum segmentation on the declared dev and test splits: jaxmesh's four fits against scikit-image.

Usage::

    python experiments/cc_segmentation.py [--split test|dev|both] [--quick] [--out results/segmentation]

Cases, starts and shape models come from ``experiments/splits.py`` (the one declaration of dev and
test; a start never reads the case's reference, a model is trained on dev references only). Every
method gets the same image, init mask and pixel size:

* ``dynamic``: ``jm.segment(image, init, pixel_mm=...)``, the default (no model);
* ``dynamic + model``: the same with ``model=`` (the paper's model-driven schedule);
* ``gradient``: ``method="gradient"`` without a model;
* ``gradient + model``: ``method="gradient"`` with the model (``--method gradient --training-masks DIR``);
* ``chan_vese``, ``geodesic``, ``snake``: scikit-image, in a window of the init's bounding box
  plus 20 px, the connected component overlapping the init, with parameters tuned by the sweep
  in :data:`BASELINE_GRID` on the dev MNI near starts (x = 0, 3, 6, unperturbed).

Times come after a compiling fit per image shape and model. On test every fit runs ``--repeats``
times (default 3) and its time is the fastest run (the runs are kept in the JSON, and the targets
also give the median of the first runs): this machine is shared, and the same fit's time moves by up
to 1.6x within minutes with its neighbours' load, which only ever adds time. Dev fits run once. (The
speed/accuracy experiment takes medians of repeated fits.) Writes ``cc_segmentation.md`` and ``.json`` (every fit),
``targets.md`` (the issue's targets on test, pass or fail) and overlays of the typical and worst
test cases.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np
from skimage import measure
from skimage.draw import polygon2mask
from skimage.filters import gaussian
from skimage.segmentation import (
    active_contour,
    inverse_gaussian_gradient,
    morphological_chan_vese,
    morphological_geodesic_active_contour,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))

import splits  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.metrics import summary  # noqa: E402
from jaxmesh.viz import overlay_figure, save_figure  # noqa: E402

JAXMESH = {"dynamic": ("dynamic", False), "dynamic + model": ("dynamic", True), "gradient": ("gradient", False),
           "gradient + model": ("gradient", True)}
#: The issue's time target per slice, s (after compilation; this machine's median, so it moves with the machine).
TIME_TARGET_S = 0.25
BASELINES = ("chan_vese", "geodesic", "snake")
BASELINE_GRID = {
    "chan_vese": dict(num_iter=[60, 150], smoothing=[1, 2, 3], lambda2=[1.0, 2.0]),
    "geodesic": dict(num_iter=[100, 250], smoothing=[1, 2], balloon=[-1, 0, 1], sigma=[1.0, 2.0]),
    "snake": dict(alpha=[0.01, 0.05], beta=[0.1, 1.0], w_edge=[1.0], w_line=[0.0, 0.5], sigma=[1.0, 2.0]),
}
#: The issue's targets on test (every case >= 0.80 in each): name -> (method, what, threshold).
TARGETS = (
    ("dynamic default, near starts: mean Dice >= 0.93", "dynamic", "near", 0.93),
    ("dynamic default, far starts: mean Dice >= 0.90", "dynamic", "far", 0.90),
    ("gradient + model, near and far: mean Dice >= 0.93", "gradient + model", "all", 0.93),
    ("gradient without a model, near and far: mean Dice >= 0.90", "gradient", "all", 0.90),
)


# ------------------------------------------------------------------------------------------
# baselines
# ------------------------------------------------------------------------------------------
def _window(init, shape, margin=20):
    rr, cc = np.nonzero(init)
    r0, r1 = max(rr.min() - margin, 0), min(rr.max() + margin + 1, shape[0])
    c0, c1 = max(cc.min() - margin, 0), min(cc.max() + margin + 1, shape[1])
    return slice(r0, r1), slice(c0, c1)


def _keep_overlapping(seg, init):
    lab = measure.label(seg, connectivity=1)
    if lab.max() == 0:
        return seg.astype(bool)
    overlap = np.bincount(lab[init], minlength=lab.max() + 1)
    overlap[0] = 0
    k = int(np.argmax(overlap)) if overlap.max() > 0 else int(np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    return lab == k


def run_baseline(method, image, init, params):
    win = _window(init, image.shape)
    sub = image[win]
    lo, hi = np.percentile(sub, [0.5, 99.5])
    sub = np.clip((sub - lo) / max(hi - lo, 1e-9), 0, 1)
    ini = init[win]
    if method == "chan_vese":
        seg = morphological_chan_vese(sub, params["num_iter"], init_level_set=ini.astype(np.int8),
                                      smoothing=params["smoothing"], lambda2=params["lambda2"]).astype(bool)
    elif method == "geodesic":
        g = inverse_gaussian_gradient(sub, sigma=params["sigma"])
        seg = morphological_geodesic_active_contour(g, params["num_iter"], init_level_set=ini.astype(np.int8),
                                                    smoothing=params["smoothing"], balloon=params["balloon"]
                                                    ).astype(bool)
    else:
        contours = measure.find_contours(np.pad(ini.astype(float), 1), 0.5)
        snake0 = max(contours, key=len) - 1.0
        snake0 = snake0[:: max(1, len(snake0) // 200)]
        snake = active_contour(gaussian(sub, params["sigma"], preserve_range=True), snake0, alpha=params["alpha"],
                               beta=params["beta"], w_edge=params["w_edge"], w_line=params["w_line"],
                               max_num_iter=500)
        seg = polygon2mask(sub.shape, snake)
    seg = _keep_overlapping(seg, ini)
    out = np.zeros(image.shape, bool)
    out[win] = seg
    return out


def tune_baselines(quick):
    """The baselines' parameters: the best mean Dice on the dev MNI near starts (x = 0, 3, 6, unperturbed)."""
    tune = [c for c in splits.cases("dev", quick) if c.dataset == "MNI" and c.perturbation == "none"
            and c.pixel_mm == 1.0]
    chosen = {}
    for method, grid in BASELINE_GRID.items():
        keys = list(grid)
        combos = [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]
        combos = combos[:2] if quick else combos
        best = None
        for params in combos:
            d = np.mean([summary(run_baseline(method, c.image, splits.start_mask(c, "near"), params),
                                 c.reference)["dice"] for c in tune])
            if best is None or d > best[0]:
                best = (d, params)
        chosen[method] = best[1]
        print(f"tuned {method}: {best[1]} (mean Dice {best[0]:.3f} on {len(tune)} dev MNI near starts)", flush=True)
    return chosen


# ------------------------------------------------------------------------------------------
# the fits
# ------------------------------------------------------------------------------------------
def fit(method, case, init, params):
    """``(mask, mesh, info, seconds)`` of one method on one case from one start."""
    t0 = time.perf_counter()
    if method in JAXMESH:
        how, use_model = JAXMESH[method]
        model = splits.model_for(case) if use_model else None
        mask, mesh, info = jm.segment(case.image, init, method=how, model=model, pixel_mm=case.pixel_mm)
    else:
        mask, mesh, info = run_baseline(method, case.image, init, params[method]), None, None
    return mask, mesh, info, time.perf_counter() - t0


def run_split(split, quick, params, methods, repeats=1):
    """Every method on every case and start of ``split``; each fit ``repeats`` times, timed by its fastest run."""
    rows, fits, warm = [], {}, set()
    for case in splits.cases(split, quick):
        for start in splits.STARTS:
            init = splits.start_mask(case, start)
            base = summary(init, case.reference, pixel_mm=case.pixel_mm)
            for method in methods:
                key = (method, case.image.shape, case.model_key if JAXMESH.get(method, (0, False))[1] else None)
                if method in JAXMESH and key not in warm:  # compile first, so the time is the fit itself
                    fit(method, case, init, params)
                    warm.add(key)
                mask, mesh, info, seconds = fit(method, case, init, params)
                runs = [seconds]
                for _ in range(repeats - 1):  # the same fit again, for its time only
                    again, *_, t = fit(method, case, init, params)
                    if not np.array_equal(again, mask):
                        raise RuntimeError(f"{method} on {case.name} ({start}) is not deterministic")
                    runs.append(t)
                s = summary(mask, case.reference, pixel_mm=case.pixel_mm)
                row = dict(split=split, dataset=case.dataset, case=case.name, perturbation=case.perturbation,
                           start=start, method=method, init_dice=base["dice"], seconds=min(runs), runs=runs, **s)
                if info is not None:
                    row.update(anterior=info.orientation.anterior, anterior_rule=info.orientation.rule,
                               polarity=info.polarity, warnings=list(info.warnings))
                rows.append(row)
                if mesh is not None:
                    fits[(case.name, start, method)] = (case, init, mesh, s["dice"])
        last = rows[-2 * len(methods):]
        print(f"{split:4s} {case.name:28s} " + " ".join(f"{r['start'][0]}/{r['method']}={r['dice']:.3f}"
                                                         for r in last if r["method"] in JAXMESH), flush=True)
    return rows, fits


# ------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------
def _sel(rows, **kw):
    return [r for r in rows if all(r[k] == v for k, v in kw.items())]


def _agg(sub):
    if not sub:
        return None
    f = lambda k: np.array([r[k] for r in sub], float)  # noqa: E731
    return dict(n=len(sub), init=f("init_dice").mean(), dice=f("dice").mean(), dice_min=f("dice").min(),
                hd95_px=np.median(f("hd95_px")), hd95_mm=np.median(f("hd95_mm")), mcd_px=np.median(f("mcd_px")),
                seconds=np.median(f("seconds")), below80=int(np.sum(f("dice") < 0.8)))


def split_tables(rows, split, methods):
    out = ["| data | start | method | n | init Dice | mean Dice | min Dice | cases < 0.80 | median HD95 px | "
           "median HD95 mm | median MCD px | median s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    datasets = list(dict.fromkeys(r["dataset"] for r in rows if r["split"] == split))
    for ds in datasets:
        for start in splits.STARTS:
            for method in methods:
                a = _agg(_sel(rows, split=split, dataset=ds, start=start, method=method))
                if a:
                    out.append(f"| {ds} | {start} | {method} | {a['n']} | {a['init']:.2f} | {a['dice']:.3f} | "
                               f"{a['dice_min']:.3f} | {a['below80']} | {a['hd95_px']:.2f} | {a['hd95_mm']:.2f} | "
                               f"{a['mcd_px']:.2f} | {a['seconds']:.3f} |")
    out += ["", "| all | start | method | n | init Dice | mean Dice | min Dice | cases < 0.80 | median HD95 px | "
                "median HD95 mm | median MCD px | median s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for start in (*splits.STARTS, "all"):
        for method in methods:
            sub = _sel(rows, split=split, method=method) if start == "all" else _sel(rows, split=split,
                                                                                      method=method, start=start)
            a = _agg(sub)
            if a:
                out.append(f"| {split} | {start} | {method} | {a['n']} | {a['init']:.2f} | {a['dice']:.3f} | "
                           f"{a['dice_min']:.3f} | {a['below80']} | {a['hd95_px']:.2f} | {a['hd95_mm']:.2f} | "
                           f"{a['mcd_px']:.2f} | {a['seconds']:.3f} |")
    jx = [m for m in methods if m in JAXMESH]
    out += ["", "| data | perturbation | " + " | ".join(f"{m} {s}" for m in jx for s in splits.STARTS) + " |",
            "|---|---|" + "---|" * (2 * len(jx))]
    for ds in datasets:
        for p in splits.PERTURBATIONS:
            cells = [_agg(_sel(rows, split=split, dataset=ds, perturbation=p, start=s, method=m))
                     for m in jx for s in splits.STARTS]
            if all(cells):
                out.append(f"| {ds} | {p} | " + " | ".join(f"{c['dice']:.3f}" for c in cells) + " |")
    return "\n".join(out)


def targets(rows):
    """The issue's targets on test: one line each, with the measured numbers and pass or fail."""
    test = _sel(rows, split="test")
    if not test:
        return "", []
    lines = ["| target | measured | every case >= 0.80 | pass |", "|---|---|---|---|"]
    results = []

    def mean_of(method, start):
        sub = _sel(test, method=method) if start == "all" else _sel(test, method=method, start=start)
        d = np.array([r["dice"] for r in sub])
        return float(d.mean()), float(d.min()), len(d)

    for name, method, start, thr in TARGETS:
        m, lo, n = mean_of(method, start)
        ok = m >= thr and lo >= 0.80
        results.append(dict(target=name, mean=m, min=lo, n=n, ok=ok))
        lines.append(f"| {name} | {m:.3f} (n = {n}) | {'yes' if lo >= 0.80 else 'no'} (min {lo:.3f}) | "
                     f"{'PASS' if ok else 'FAIL'} |")
    dyn = mean_of("dynamic", "all")
    for name, method in (("gradient + model >= the dynamic default (near and far)", "gradient + model"),
                         ("dynamic + model no worse than without (near and far)", "dynamic + model")):
        m, lo, n = mean_of(method, "all")
        ok = m >= dyn[0] and lo >= 0.80
        results.append(dict(target=name, mean=m, min=lo, n=n, ok=ok, versus=dyn[0]))
        lines.append(f"| {name} | {m:.3f} vs {dyn[0]:.3f} | {'yes' if lo >= 0.80 else 'no'} (min {lo:.3f}) | "
                     f"{'PASS' if ok else 'FAIL'} |")
    for method in JAXMESH:
        sub = _sel(test, method=method)
        if not sub:
            continue
        sec = float(np.median([r["seconds"] for r in sub]))
        first = float(np.median([r.get("runs", [r["seconds"]])[0] for r in sub]))
        k = len(sub[0].get("runs", [0]))
        name = f"{method}: median s per slice <= {TIME_TARGET_S} after compilation (near and far)"
        results.append(dict(target=name, median_s=sec, median_first_s=first, repeats=k, n=len(sub),
                            ok=sec <= TIME_TARGET_S))
        lines.append(f"| {name} | {sec:.3f} s, each fit's fastest of {k} (first runs {first:.3f} s; n = {len(sub)}) "
                     f"| - | {'PASS' if sec <= TIME_TARGET_S else 'FAIL'} |")
    return "\n".join(lines), results


def write_report(rows, fits, params, out: Path, quick: bool, methods):
    out.mkdir(parents=True, exist_ok=True)
    cmd = f"python experiments/cc_segmentation.py{' --quick' if quick else ''}"
    n = {s: len({r['case'] for r in rows if r['split'] == s}) for s in ("test", "dev")}
    reps = max((len(r.get("runs", [0])) for r in rows if r["split"] == "test"), default=1)
    lines = ["# Corpus callosum segmentation on the dev and test splits", "",
             f"Command: `{cmd}`. Test {n['test']} images, dev {n['dev']} images (experiments/splits.py), near "
             f"and far starts each; baselines tuned on the dev MNI near starts: `{json.dumps(params)}`. "
             f"Times: test fits run {reps} times each and take the fastest run; dev fits run once.", ""]
    for split in ("test", "dev"):
        if any(r["split"] == split for r in rows):
            lines += [f"## {split.capitalize()}", "", split_tables(rows, split, methods), ""]
    tab, res = targets(rows)
    if tab:
        lines += ["## Targets on test", "", tab, ""]
        with atomic_write(out / "targets.md", "w") as f:
            f.write(tab + "\n")
    test_fits = [(d, k) for k, (c, i, m, d) in fits.items() if k[2] == "dynamic" and c.split == "test"]
    test_fits.sort()
    picks = {}
    if test_fits:
        picks = {"worst": test_fits[0][1], "typical": test_fits[len(test_fits) // 2][1]}
        gm = sorted((d, k) for k, (c, i, m, d) in fits.items() if k[2] == "gradient + model" and c.split == "test")
        if gm:
            picks["worst_gradient_model"] = gm[0][1]
    for label, key in picks.items():
        case, init, mesh, d = fits[key]
        save_figure(overlay_figure(case.image, mesh, init=init, reference=case.reference,
                                   title=f"{label.replace('_', ' ')}: {case.name}, {key[1]} start, {key[2]}: Dice "
                                         f"{summary(init, case.reference)['dice']:.2f} -> {d:.3f}"),
                    out / f"overlay_{label}.png")
        lines.append(f"![{label}](overlay_{label}.png)")
    with atomic_write(out / "cc_segmentation.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "cc_segmentation.json", "w") as f:
        json.dump(dict(params=params, rows=rows, targets=res), f, indent=1, default=float)
    print("\n".join(lines))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", default="both", choices=["test", "dev", "both"])
    p.add_argument("--quick", action="store_true", help="a few images of each split (for the tests)")
    p.add_argument("--no-baselines", action="store_true", help="jaxmesh's fits only")
    p.add_argument("--repeats", type=int, default=3, help="runs of each test fit; its time is the fastest (>= 1)")
    p.add_argument("--out", default="results/segmentation")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"--repeats {a.repeats} must be >= 1")
    methods = tuple(JAXMESH) + (() if a.no_baselines else BASELINES)
    params = {} if a.no_baselines else tune_baselines(a.quick)
    rows, fits = [], {}
    for split in (("test", "dev") if a.split == "both" else (a.split,)):
        r, f = run_split(split, a.quick, params, methods, repeats=a.repeats if split == "test" else 1)
        rows += r
        fits.update(f)
    write_report(rows, fits, params, Path(a.out), a.quick, methods)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
