"""Do the measures hold still? Every scalar measure under head pose, the profile's correlation, the start spread.

    python experiments/measure_stability.py [--quick] [--poses N] [--mni-resolutions 1,2] [--out DIR]

1. **Pose.** The bundled real subject (ITK's T1, 2 x 3 x 2 mm voxels; test) and the MNI152 2009a template
   (nilearn, at each of ``--mni-resolutions`` mm; dev) are each resampled on their own grid under N random
   rigid poses (+-15 deg about each axis, +-20 mm; seeded; pose 0 is the head as stored) and run through
   the whole job, ``jm.segment_volume`` (plane, slice, automatic init, the dynamic fit) and
   ``subject_measures``. Per head: the coefficient of variation (SD / mean) over the poses of every scalar of
   measures.json, the SD of the bending angle, the thickness profiles' correlation between every two poses
   (min and median) and with pose 0, the anatomical frame's axis carried back through each pose to the head
   as stored (its SD in degrees: how stable the frame itself is), the Dice against the reference carried
   by the pose, the confidence and the QC flags.
2. **Starts.** On the dev MNI slices (x = 0, 3, 6 mm at 1 mm; x = 0, 3 mm at 2 mm; starts from the template
   of :mod:`splits`, never the reference) and on the real subject's slice on its reference plane (test; its
   start the automatic initialisation), the six reasonable starts of :func:`splits.spread_starts` are fitted
   by the dynamic and the gradient default: the area spread (max - min over the median) and each Dice.
3. **Confidence.** Its AUROC, from ``results/confidence/confidence.json`` (``experiments/confidence.py``).

The targets (the issue "Measures a study can publish"): pose CV <= 2 % for area, perimeter, both lengths and
the mean thickness; <= 4 % for the thickness min and max and each Witelson and Hofer-Frahm region; bending
angle SD <= 3 deg; profile r >= 0.95 between any two poses; start spread <= 4 % with Dice >= 0.90 each.
Writes DIR/stability.{md,json} and DIR/profiles.png (default results/measure_stability). ``--quick``: 2 poses of the
real subject only, one start case.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import splits  # noqa: E402
from volume_poses import heads as pose_heads  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh.metrics import dice  # noqa: E402
from jaxmesh.morphometry import SCALAR_COLUMNS  # noqa: E402
from jaxmesh.volume import resample_mask, segment_volume, subject_measures, synth  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: (measures, target, kind): kind "cv" (percent of the mean) or "sd" (the measure's own unit).
TARGETS = (
    (("area_mm2", "perimeter_mm", "length_mm", "straight_length_mm", "thickness_mean_mm"), 2.0, "cv"),
    (("thickness_min_mm", "thickness_max_mm") + tuple(f"{s}_{i}_mm2" for s in ("witelson", "hofer_frahm")
                                                      for i in range(1, 6)), 4.0, "cv"),
    (("bending_angle_deg",), 3.0, "sd"),
)
PROFILE_R, SPREAD, SPREAD_DICE = 0.95, 0.04, 0.90


def heads(resolutions, quick):
    """The pose study's heads (``volume_poses.heads``): the real subject, and MNI152 at each resolution."""
    out = {}
    for r in resolutions[:1] if quick else resolutions:
        for name, h in pose_heads(r).items():
            if "ITK" in name or not quick:
                out.setdefault(name, h)
    return out


def scalars(m: dict) -> dict:
    out = {k: float(m[k]) for k in SCALAR_COLUMNS if k in m}
    for s, areas in m["subdivisions"].items():
        out.update({f"{s}_{i}_mm2": float(a) for i, a in enumerate(areas, 1)})
    return out


def pose_rows(name, h, n, log=print):
    rng = np.random.default_rng(2024)
    rows = []
    for k in range(n):
        t, ang, sh = synth.random_pose(rng, center_mm=h["centre"]) if k else (np.eye(4), np.zeros(3), np.zeros(3))
        vol = synth.transform_volume(h["vol"], t) if k else h["vol"]
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = segment_volume(vol)
        except ValueError as e:
            rows.append(dict(pose=k, error=str(e).splitlines()[0]))
            log(name, k, "error", rows[-1]["error"])
            continue
        m = subject_measures(res)
        ref = resample_mask(h["ref"], h["aff"], res.slice, world_transform=t)
        inv = np.linalg.inv(t)
        a, p = (inv[:3, :3] @ np.asarray(m["frame"][f"{e}_end_mm"]) + inv[:3, 3] for e in ("anterior", "posterior"))
        rows.append(dict(pose=k, angles_deg=np.round(ang, 2).tolist(), shift_mm=np.round(sh, 2).tolist(),
                         dice=round(float(dice(res.mask, ref)), 4), confidence=float(res.confidence),
                         qc_flags=list(res.qc_flags), measures=scalars(m), thickness=list(m["thickness_mm"]),
                         axis_home=((a - p) / np.linalg.norm(a - p)).tolist(),
                         seconds=round(time.perf_counter() - t0, 2)))
        log(name, k, f"Dice {rows[-1]['dice']:.3f} conf {res.confidence:.2f} flags {list(res.qc_flags)} "
                     f"area {m['area_mm2']:.0f} tmin {m['thickness_min_mm']:.2f} bend {m['bending_angle_deg']:.1f}")
    return rows


def pose_summary(rows):
    ok = [r for r in rows if "error" not in r]
    cols = list(ok[0]["measures"]) if ok else []
    stats = {}
    for c in cols:
        v = np.array([r["measures"][c] for r in ok])
        sd = float(v.std(ddof=1)) if len(v) > 1 else float("nan")
        stats[c] = dict(mean=float(v.mean()), sd=sd, cv_pct=100 * sd / abs(float(v.mean())) if v.mean() else None)
    prof = np.array([r["thickness"] for r in ok])
    if len(prof) > 1:
        cc = np.corrcoef(prof)
        iu = np.triu_indices(len(prof), 1)
        r = dict(min=float(cc[iu].min()), median=float(np.median(cc[iu])), min_vs_pose0=float(cc[0, 1:].min()))
    else:
        r = dict(min=float("nan"), median=float("nan"), min_vs_pose0=float("nan"))
    axes = np.array([r_["axis_home"] for r_ in ok])
    ang = np.degrees(np.arccos(np.clip(axes @ axes.mean(axis=0) / np.linalg.norm(axes.mean(axis=0)), -1, 1)))
    return dict(n=len(rows), errors=len(rows) - len(ok), stats=stats, profile_r=r,
                frame_axis_sd_deg=float(np.sqrt(np.mean(ang**2))) if len(ok) > 1 else float("nan"),
                dice_min=min(r_["dice"] for r_ in ok) if ok else None,
                dice_mean=float(np.mean([r_["dice"] for r_ in ok])) if ok else None,
                confidence_min=min(r_["confidence"] for r_ in ok) if ok else None,
                flagged=sum(bool(r_["qc_flags"]) for r_ in ok),
                flags=sorted({f for r_ in ok for f in r_["qc_flags"]}))


def target_rows(summary):
    out = []
    for names, limit, kind in TARGETS:
        for c in names:
            s = summary["stats"].get(c)
            if s is None:
                continue
            v = s["cv_pct"] if kind == "cv" else s["sd"]
            out.append(dict(measure=c, value=v, limit=limit, kind=kind, ok=bool(v is not None and v <= limit)))
    r = summary["profile_r"]["min"]
    out.append(dict(measure="thickness profile r (any two poses)", value=r, limit=PROFILE_R, kind="r",
                    ok=bool(r >= PROFILE_R)))
    return out


def start_cases(quick):
    dev = [c for c in splits.dev_split(quick) if c.dataset == "MNI" and c.perturbation == "none"]
    return dev[:1] if quick else dev + [splits.itk_case()]


def start_rows(cases, methods, log=print):
    rows = []
    for c in cases:
        for meth in methods:
            fits = {}
            for name, start in splits.spread_starts(c).items():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    mask, _, _ = jm.segment(c.image, start, method=meth, pixel_mm=c.pixel_mm)
                fits[name] = dict(dice=round(float(dice(mask, c.reference)), 4),
                                  area_mm2=float(mask.sum()) * c.pixel_mm ** 2)
            a = np.array([f["area_mm2"] for f in fits.values()])
            row = dict(case=c.name, split=c.split, method=meth, fits=fits, spread=float(np.ptp(a) / np.median(a)),
                       dice_min=min(f["dice"] for f in fits.values()))
            row["ok"] = row["spread"] <= SPREAD and row["dice_min"] >= SPREAD_DICE
            rows.append(row)
            log(c.name, meth, f"spread {100 * row['spread']:.1f} %, min Dice {row['dice_min']:.3f}")
    return rows


def figure(path, poses):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(poses), figsize=(5.2 * len(poses), 3.2), squeeze=False)
    for ax, (name, rows) in zip(axs[0], poses.items()):
        pos = np.arange(100) + 0.5
        for r in rows:
            if "error" not in r:
                ax.plot(pos, r["thickness"], "-", lw=0.7, alpha=0.6)
        ax.set_title(f"{name}: {sum('error' not in r for r in rows)} poses", fontsize=8)
        ax.set_xlabel("% of the midline from the anterior end (A)", fontsize=8)
        ax.set_ylabel("thickness, mm", fontsize=8)
        ax.set_xlim(0, 100)
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def report(meta, poses, summaries, starts, conf) -> str:
    lines = [f"Command: `{meta['command']}`; {meta['machine']}.", ""]
    names = list(summaries)
    lines += ["**Pose** (CV over the poses, %; bending angle: SD, degrees). Targets: <= 2 % (area, perimeter, lengths, "
              "mean thickness), <= 4 % (thickness min and max, each Witelson and Hofer-Frahm region), bending "
              "SD <= 3 deg, profile r >= 0.95.", "",
              "| measure | target | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    tr = {n: {t["measure"]: t for t in target_rows(summaries[n])} for n in names}
    for t in target_rows(summaries[names[0]]):
        cells = []
        for n in names:
            x = tr[n].get(t["measure"])
            if x is None:
                cells.append("")
                continue
            cells.append(f"{x['value']:.3f}" + ("" if x["ok"] else " **FAIL**") if x["kind"] == "r" else
                         f"{x['value']:.2f}" + ("" if x["ok"] else " **FAIL**"))
        lim = f"<= {t['limit']:g}" if t["kind"] != "r" else f">= {t['limit']:g}"
        lines.append(f"| {t['measure']} | {lim} | " + " | ".join(cells) + " |")
    targeted = {t["measure"] for t in target_rows(summaries[names[0]])}
    other = [c for c in summaries[names[0]]["stats"] if c not in targeted]
    lines += ["", "Other scalars (CV %, no target): " + "; ".join(
        f"{c} " + " / ".join(f"{summaries[n]['stats'][c]['cv_pct']:.2f}" for n in names if c in summaries[n]["stats"])
        for c in other), ""]
    lines += ["| head | poses | errors | Dice mean / min | frame axis SD after undoing the pose (deg) | "
              "confidence min | poses with a QC flag |", "|---|---|---|---|---|---|---|"]
    for n in names:
        s = summaries[n]
        lines.append(f"| {n} | {s['n']} | {s['errors']} | {s['dice_mean']:.3f} / {s['dice_min']:.3f} | "
                     f"{s['frame_axis_sd_deg']:.2f} | {s['confidence_min']:.2f} | {s['flagged']}"
                     + (f" ({'; '.join(s['flags'])})" if s["flags"] else "") + " |")
    lines += ["", "![profiles](profiles.png)", ""]
    if starts:
        lines += ["**Starts** (six reasonable starts, `splits.spread_starts`; target: area spread <= 4 %, every Dice "
                  ">= 0.90).", "", "| case | fit | area spread (%) | min Dice | " +
                  " | ".join(splits.SPREAD_STARTS) + " |", "|---|---|---|---|" + "---|" * len(splits.SPREAD_STARTS)]
        for r in starts:
            lines.append(f"| {r['case']} ({r['split']}) | {r['method']} | {100 * r['spread']:.1f}"
                         + ("" if r["spread"] <= SPREAD else " **FAIL**") + f" | {r['dice_min']:.3f}"
                         + ("" if r["dice_min"] >= SPREAD_DICE else " **FAIL**") + " | "
                         + " | ".join(f"{r['fits'][s]['dice']:.3f}" for s in splits.SPREAD_STARTS) + " |")
        lines.append("")
    if conf:
        lines += [f"**Confidence** (`experiments/confidence.py`): AUROC for telling fits with Dice < 0.90 from the "
                  f"others, dev held out (cross-validated) {conf['dev']['auroc_cv']:.3f} on {conf['dev']['n']} fits, "
                  f"test {conf['test']['auroc']:.3f} on {conf['test']['n']} fits (results/confidence/confidence.md).",
                  ""]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--mni-resolutions", default="1,2")
    ap.add_argument("--out", default=str(ROOT / "results" / "measure_stability"))
    ap.add_argument("--skip-starts", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n = 2 if args.quick else args.poses
    res = [int(r) for r in args.mni_resolutions.split(",") if r]
    poses, summaries = {}, {}
    for name, h in heads(res, args.quick).items():
        poses[name] = pose_rows(name, h, n)
        summaries[name] = pose_summary(poses[name])
    starts = [] if args.skip_starts else start_rows(start_cases(args.quick), ("dynamic", "gradient"))
    cpath = ROOT / "results" / "confidence" / "confidence.json"
    conf = json.loads(cpath.read_text())["summary"] if cpath.is_file() else None
    opts = " --quick" if args.quick else f" --poses {n} --mni-resolutions {args.mni_resolutions}"
    meta = dict(command="python experiments/measure_stability.py" + opts,
                machine=f"{platform.machine()} CPU, Python {platform.python_version()}")
    (out / "stability.json").write_text(json.dumps(dict(meta=meta, summaries=summaries, poses=poses, starts=starts,
                                                        confidence=conf), indent=1, allow_nan=True))
    figure(out / "profiles.png", poses)
    (out / "stability.md").write_text(report(meta, poses, summaries, starts, conf))
    fails = [(n_, t["measure"]) for n_ in summaries for t in target_rows(summaries[n_]) if not t["ok"]]
    print(f"pose targets: {sum(len(target_rows(s)) for s in summaries.values()) - len(fails)} pass, {len(fails)} "
          f"fail{': ' + ', '.join(f'{a}: {b}' for a, b in fails) if fails else ''}; starts: "
          f"{sum(r['ok'] for r in starts)} of {len(starts)} pass")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
