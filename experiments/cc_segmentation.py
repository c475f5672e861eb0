"""Corpus callosum segmentation: jaxmesh against scikit-image baselines, run side by side.

Usage::

    python experiments/cc_segmentation.py [--quick] [--out results/segmentation]

Data: the bundled MNI152 slices (x = 0..6 mm) and seeded synthetic CC phantoms,
each under several perturbations (none, noise, bias field, blur, rotation by
10 degrees, scaling by 0.8, contrast inversion). Starts: *near* and *far*
initialisations. An init is never the reference itself: it is another shape
(for MNI, the reference of another slice; for a phantom, the population's mean
shape) moved by a similarity transform (near: ~3 px, 3 degrees, 5% small; far:
~9 px, 6 degrees, 10% small).

Methods (all given the same image and init mask):

* ``jaxmesh``: ``jm.segment(image, init)`` with its defaults (``method="dynamic"``);
* ``jaxmesh gradient+model``: ``jm.segment(image, init, method="gradient", model=...)``
  with a shape model trained on other shapes' masks (see :func:`model_for`);
* ``chan_vese``: ``skimage.segmentation.morphological_chan_vese``;
* ``geodesic``: ``morphological_geodesic_active_contour`` on ``inverse_gaussian_gradient``;
* ``snake``: ``active_contour`` from the init's boundary.

The baselines work in a window of the init's bounding box plus 20 px (which
helps them), keep the connected component that overlaps the init most, and use
parameters tuned by the sweep in ``BASELINE_GRID`` on the MNI near starts
(the best mean Dice wins; the chosen values are printed and saved).

Writes ``cc_segmentation.md`` and ``cc_segmentation.json`` (every case) and overlays
of the typical (median) and worst jaxmesh cases to ``--out``.
"""

from __future__ import annotations

import argparse
import itertools
import json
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
from skimage.transform import rescale, rotate

import jaxmesh as jm
from jaxmesh import data
from jaxmesh.io import atomic_write
from jaxmesh.metrics import summary
from jaxmesh.viz import overlay_figure, save_figure

PERTURBATIONS = ("none", "noise", "bias", "blur", "rotate", "scale", "invert")
STARTS = {
    "near": dict(translation=(2.0, 2.0), angle=3.0, scale=0.95),
    "far": dict(translation=(-4.0, -8.0), angle=6.0, scale=0.9),
}
METHODS = ("jaxmesh", "jaxmesh gradient+model", "chan_vese", "geodesic", "snake")
BASELINE_GRID = {
    "chan_vese": dict(num_iter=[60, 150], smoothing=[1, 2, 3], lambda2=[1.0, 2.0]),
    "geodesic": dict(num_iter=[100, 250], smoothing=[1, 2], balloon=[-1, 0, 1], sigma=[1.0, 2.0]),
    "snake": dict(alpha=[0.01, 0.05], beta=[0.1, 1.0], w_edge=[1.0], w_line=[0.0, 0.5], sigma=[1.0, 2.0]),
}


# ------------------------------------------------------------------------------------------
# cases
# ------------------------------------------------------------------------------------------
def perturb(image, ref, src, kind, rng):
    """Apply an image perturbation to image, reference and init source alike; returns (img, ref, src, pixel_mm)."""
    img = np.asarray(image, float)
    lo, hi = np.percentile(img, [1, 99])
    rngv = hi - lo
    if kind == "noise":
        img = img + rng.normal(scale=0.08 * rngv, size=img.shape)
    elif kind == "bias":
        rr, cc = np.mgrid[: img.shape[0], : img.shape[1]] / max(img.shape)
        img = img * (1.0 + 0.35 * (rr - 0.5) - 0.25 * (cc - 0.5) + 0.15 * np.sin(3 * rr + 2 * cc))
    elif kind == "blur":
        img = gaussian(img, sigma=1.5, preserve_range=True)
    elif kind == "rotate":
        img = rotate(img, 10.0, order=1, mode="edge", preserve_range=True)
        ref = rotate(ref.astype(float), 10.0, order=0, preserve_range=True) > 0.5
        src = rotate(src.astype(float), 10.0, order=0, preserve_range=True) > 0.5
    elif kind == "scale":
        img = rescale(img, 0.8, order=1, preserve_range=True, anti_aliasing=True)
        ref = rescale(ref.astype(float), 0.8, order=1, preserve_range=True) > 0.5
        src = rescale(src.astype(float), 0.8, order=1, preserve_range=True) > 0.5
        return img, ref, src, 1.25
    elif kind == "invert":
        img = hi - img
    return img, ref, src, 1.0


def make_cases(quick: bool):
    rng = np.random.default_rng(0)
    cases = []
    xs = (0, 3) if quick else tuple(data.mni_slices())
    perts = ("none", "invert") if quick else PERTURBATIONS
    for x in xs:
        img, ref, _ = data.load_mni_slice(x)
        other = 6 - x if x != 3 else 0
        src = data.load_mni_slice(other)[1]
        for kind in perts:
            i2, r2, s2, mm = perturb(img, ref, src, kind, rng)
            cases.append(dict(dataset="MNI", name=f"x={x} {kind}", image=i2, ref=r2, src=s2, pixel_mm=mm,
                              perturbation=kind, train=("MNI", x)))
    seeds = range(2) if quick else range(8)
    mean_shape = data.cc_phantom(0, vary=False)
    for seed in seeds:
        ph = data.cc_phantom(100 + seed)
        src = _align_centroid(mean_shape.mask, ph.mask)
        for kind in (("none",) if quick else ("none", "invert", "rotate")):
            i2, r2, s2, mm = perturb(ph.image, ph.mask, src, kind, rng)
            cases.append(dict(dataset="phantom", name=f"seed={100 + seed} {kind}", image=i2, ref=r2, src=s2,
                              pixel_mm=mm, perturbation=kind, train=("phantom",)))
    return cases


def _align_centroid(src, ref):
    r0 = np.argwhere(src).mean(0)
    r1 = np.argwhere(ref).mean(0)
    return jm.transform_mask(src, translation=tuple(r1 - r0))


def init_mask(case, start):
    p = STARTS[start]
    return jm.transform_mask(case["src"], angle=np.deg2rad(p["angle"]), scale=p["scale"],
                             translation=p["translation"])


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


def tune_baselines(cases, quick):
    chosen = {}
    tune = [c for c in cases if c["dataset"] == "MNI" and c["perturbation"] == "none"]
    for method, grid in BASELINE_GRID.items():
        keys = list(grid)
        combos = [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]
        if quick:
            combos = combos[:2]
        best = None
        for params in combos:
            d = np.mean([summary(run_baseline(method, c["image"], init_mask(c, "near"), params), c["ref"])["dice"]
                         for c in tune])
            if best is None or d > best[0]:
                best = (d, params)
        chosen[method] = best[1]
        print(f"tuned {method}: {best[1]} (mean Dice {best[0]:.3f} on {len(tune)} MNI near starts)", flush=True)
    return chosen


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------
_MODELS: dict = {}


def model_for(case):
    """The shape model of a case, trained on masks of *other* shapes (never the case's reference).

    MNI: the references of the other six slices (leave one out); phantoms: six
    phantoms of seeds not used as test cases.
    """
    key = case["train"]
    if key not in _MODELS:
        if key[0] == "MNI":
            masks = [data.load_mni_slice(k)[1] for k in data.mni_slices() if k != key[1]]
        else:
            masks = [data.cc_phantom(300 + k).mask for k in range(6)]
        _MODELS[key] = jm.ShapeModel.fit([jm.mesh_from_mask(m, n_medial=30) for m in masks])
    return _MODELS[key]


def run(quick: bool, out: Path):
    cases = make_cases(quick)
    params = tune_baselines(cases, quick)
    methods = METHODS
    rows = []
    warm = set()
    for case in cases:
        for start in STARTS:
            init = init_mask(case, start)
            base = summary(init, case["ref"], pixel_mm=case["pixel_mm"])
            # compile first (per model and image shape) so the timing below is the fit itself
            key = (case["train"], case["image"].shape)
            if key not in warm:
                jm.segment(case["image"], init)
                jm.segment(case["image"], init, method="gradient", model=model_for(case))
                warm.add(key)
            for method in methods:
                t0 = time.perf_counter()
                if method == "jaxmesh":
                    mask, mesh, info = jm.segment(case["image"], init)
                elif method == "jaxmesh gradient+model":
                    mask, mesh, info = jm.segment(case["image"], init, method="gradient", model=model_for(case))
                else:
                    mask, mesh = run_baseline(method, case["image"], init, params[method]), None
                seconds = time.perf_counter() - t0
                s = summary(mask, case["ref"], pixel_mm=case["pixel_mm"])
                rows.append(dict(dataset=case["dataset"], case=case["name"], perturbation=case["perturbation"],
                                 start=start, method=method, init_dice=base["dice"], seconds=seconds, **s))
                if method == "jaxmesh":
                    case.setdefault("fits", {})[start] = (mask, mesh, init, s["dice"])
        print(f"{case['dataset']:8s} {case['name']:18s} " + " ".join(
            f"{r['start']}/{r['method']}={r['dice']:.3f}" for r in rows[-2 * len(methods):]), flush=True)
    write_report(rows, params, cases, out, quick)
    return rows


def _agg(rows, **sel):
    sub = [r for r in rows if all(r[k] == v for k, v in sel.items())]
    if not sub:
        return None
    f = lambda k: np.array([r[k] for r in sub], float)  # noqa: E731
    return dict(n=len(sub), init=f("init_dice").mean(), dice=f("dice").mean(), dice_min=f("dice").min(),
                hd95_px=np.median(f("hd95_px")), hd95_mm=np.median(f("hd95_mm")), mcd_px=np.median(f("mcd_px")),
                seconds=np.median(f("seconds")), below80=int(np.sum(f("dice") < 0.8)))


def write_report(rows, params, cases, out: Path, quick: bool):
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Corpus callosum segmentation: jaxmesh vs scikit-image", "",
             f"Command: `python experiments/cc_segmentation.py{' --quick' if quick else ''}`. "
             f"{len(cases)} images x 2 starts; baselines tuned on the MNI near starts: `{json.dumps(params)}`.", "",
             "| data | start | method | n | init Dice | mean Dice | min Dice | cases < 0.80 | median HD95 px | "
             "median HD95 mm | median MCD px | median s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for ds in ("MNI", "phantom"):
        for start in STARTS:
            for method in METHODS:
                a = _agg(rows, dataset=ds, start=start, method=method)
                if a:
                    lines.append(f"| {ds} | {start} | {method} | {a['n']} | {a['init']:.2f} | {a['dice']:.3f} | "
                                 f"{a['dice_min']:.3f} | {a['below80']} | {a['hd95_px']:.2f} | {a['hd95_mm']:.2f} | "
                                 f"{a['mcd_px']:.2f} | {a['seconds']:.3f} |")
    lines += ["", "jaxmesh by perturbation (mean Dice, near / far; dynamic, then gradient + model):", "",
              "| data | perturbation | dynamic near | dynamic far | gradient near | gradient far |",
              "|---|---|---|---|---|---|"]
    for ds in ("MNI", "phantom"):
        for p in PERTURBATIONS:
            a = [_agg(rows, dataset=ds, perturbation=p, start=st, method=m)
                 for m in METHODS[:2] for st in STARTS]
            if all(a):
                lines.append(f"| {ds} | {p} | " + " | ".join(f"{x['dice']:.3f}" for x in a) + " |")
    # overlays: typical (median) and worst jaxmesh cases
    jx = [(r["dice"], i) for i, r in enumerate(rows) if r["method"] == "jaxmesh"]
    jx.sort()
    picks = {"worst": jx[0][1], "typical": jx[len(jx) // 2][1]}
    lines += [""]
    for label, idx in picks.items():
        r = rows[idx]
        case = next(c for c in cases if c["name"] == r["case"] and c["dataset"] == r["dataset"])
        mask, mesh, init, d = case["fits"][r["start"]]
        name = f"overlay_{label}.png"
        save_figure(overlay_figure(case["image"], mesh, init=init, reference=case["ref"],
                                   title=f"{label}: {r['dataset']} {r['case']}, {r['start']} start: "
                                         f"Dice {r['init_dice']:.2f} -> {d:.3f}"), out / name)
        lines.append(f"![{label} case]({name})")
    with atomic_write(out / "cc_segmentation.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "cc_segmentation.json", "w") as f:
        json.dump(dict(params=params, rows=rows), f, indent=1, default=float)
    print("\n".join(lines))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="two MNI slices and two phantoms (for the tests)")
    p.add_argument("--out", default="results/segmentation")
    a = p.parse_args(argv)
    run(a.quick, Path(a.out))


if __name__ == "__main__":
    main()
