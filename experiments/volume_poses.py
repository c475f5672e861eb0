"""The volume pipeline under known perturbations: the pose study and the robustness cases.

    python experiments/volume_poses.py [--quick] [--poses N]

Heads: the MNI152 2009a template at 1 mm (nilearn; **dev**: the defaults of jaxmesh.volume may be tuned on
it) and the bundled ITK subject (**test**: reported only). Each is resampled, on its own voxel grid, under
N random rigid poses (rotations uniform in +-15 deg about each axis, shifts uniform in +-20 mm, about the
brain centre; seeded), and under single perturbations: pitch +-20 deg, scale 0.8 and 1.25, skull stripped
(ITK), cropped field of view, 2 and 3 mm (and 1 x 1 x 3 mm) voxels, a bias field, Rician noise.
For each case the whole job runs (jm.segment_volume: plane, slice at 1 mm, automatic init, dynamic fit)
and is scored against the known truth carried by the perturbation: the plane (MNI: x = 0; ITK: its
interhemispheric-fissure plane, jaxmesh/data/itk_subject.json) and the CC reference resampled on the
detected plane (MNI: the bundled x = -6..6 mm references; ITK: jaxmesh/data/itk_cc_reference.nii.gz).
Writes results/volume/poses.{md,json} and figures. --quick: 2 poses per head and no robustness cases.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

import jaxmesh.viz  # noqa: F401
from jaxmesh.metrics import dice
from jaxmesh.volume import (
    Plane,
    itk_brain_mask,
    itk_cc_reference,
    itk_reference_plane,
    itk_subject_info,
    itk_subject_path,
    load_volume,
    mni_cc_reference,
    plane_angle_deg,
    plane_offset_mm,
    qc_figure,
    resample_mask,
    segment_volume,
    subject_measures,
    synth,
    volume_from_array,
)

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results/volume"


def heads(mni_resolution=1):
    from nilearn import datasets

    t = datasets.load_mni152_template(resolution=mni_resolution)
    mni = volume_from_array(np.asarray(t.get_fdata(), np.float32), t.affine, source=f"MNI152 {mni_resolution} mm")
    mref, maff = mni_cc_reference()
    itk = load_volume(itk_subject_path())
    iref, iaff = itk_cc_reference()
    info = itk_subject_info()
    return {
        f"MNI152 {mni_resolution} mm (dev)": dict(vol=mni, ref=mref, aff=maff, plane=Plane([1, 0, 0], [0, 0, 0]),
                             centre=np.array([0.0, -18.0, 18.0]), split="dev"),
        "ITK subject (test)": dict(vol=itk, ref=iref, aff=iaff, plane=itk_reference_plane(),
                                   centre=np.array(info["brain_centre_mm"]), split="test"),
    }


def perturbations(h, name):
    """(label, volume, world transform old -> new) of the single-perturbation cases."""
    v, c = h["vol"], h["centre"]
    eye = np.eye(4)
    out = []
    for pitch in (-20.0, 20.0):
        t = synth.rigid_matrix((pitch, 0, 0), (0, 0, 0), c)
        out.append((f"pitch {pitch:+.0f} deg", synth.transform_volume(v, t), t))
    for s in (0.8, 1.25):
        t = synth.rigid_matrix((0, 0, 0), (0, 0, 0), c, scale=s)
        out.append((f"scale {s}", synth.transform_volume(v, t), t))
    if "ITK" in name:
        out.append(("skull stripped", synth.Volume(v.data * itk_brain_mask().data, v.affine, v.source), eye))
    out.append(("cropped: anterior 20% cut", synth.crop_volume(v, axis=1, keep=0.8, side="high"), eye))
    out.append(("cropped: inferior 30% cut", synth.crop_volume(v, axis=2, keep=0.7, side="low"), eye))
    for vox in ((2.0, 2.0, 2.0), (3.0, 3.0, 3.0), (1.0, 1.0, 3.0)):
        grid = synth.resample_grid(v, vox)
        out.append((f"voxels {vox[0]:g}x{vox[1]:g}x{vox[2]:g} mm", synth.transform_volume(v, eye, grid=grid), eye))
    out.append(("bias field 30%", synth.add_bias_field(v, amplitude=0.3, seed=3), eye))
    out.append(("Rician noise 4%", synth.add_noise(v, sigma=0.04, seed=4), eye))
    return out


def score(h, vol, t, label):
    t0 = time.perf_counter()
    try:
        res = segment_volume(vol)
    except ValueError as e:
        return dict(case=label, error=str(e).splitlines()[0], seconds=round(time.perf_counter() - t0, 2)), None
    sec = time.perf_counter() - t0
    truth = h["plane"].transformed(t)
    centre = t[:3, :3] @ h["centre"] + t[:3, 3]
    ref = resample_mask(h["ref"], h["aff"], res.slice, world_transform=t)
    m = subject_measures(res)
    scale = float(np.cbrt(abs(np.linalg.det(t[:3, :3]))))
    ra = float(ref.sum()) * res.slice.pixel_mm ** 2
    row = dict(case=label, normal_err_deg=round(plane_angle_deg(res.plane, truth), 3),
               offset_mm=round(plane_offset_mm(res.plane, truth, centre), 3), symmetry=round(res.plane.score, 3),
               init_score=round(res.autoinit.score, 3), init_dice=round(dice(res.init_mask, ref), 4),
               dice=round(dice(res.mask, ref), 4), area_mm2=m["area_mm2"], ref_area_mm2=ra,
               area_err_pct=round(100 * (m["area_mm2"] - ra) / ra, 2), length_mm=round(m["length_mm"] / scale, 2),
               thickness_mm=round(m["thickness_mean_mm"] / scale, 3), fit_status=res.fit_status,
               qc_flags=list(res.qc_flags), seconds=round(sec, 2))
    return row, res


def summarise(rows):
    ok = [r for r in rows if "error" not in r]
    if not ok:
        return dict(n=len(rows), errors=len(rows))
    a = {k: np.array([r[k] for r in ok], float) for k in ("normal_err_deg", "offset_mm", "dice", "area_err_pct",
                                                        "area_mm2", "length_mm", "thickness_mm", "seconds")}

    def cv(x):
        return round(float(100 * x.std(ddof=1) / x.mean()), 2) if len(x) > 1 else float("nan")

    return dict(n=len(rows), errors=len(rows) - len(ok),
                normal_med=round(float(np.median(a["normal_err_deg"])), 2),
                normal_max=round(float(a["normal_err_deg"].max()), 2),
                offset_med=round(float(np.median(a["offset_mm"])), 2), offset_max=round(float(a["offset_mm"].max()), 2),
                dice_mean=round(float(a["dice"].mean()), 3), dice_min=round(float(a["dice"].min()), 3),
                area_err_med=round(float(np.median(np.abs(a["area_err_pct"]))), 2),
                area_err_max=round(float(np.abs(a["area_err_pct"]).max()), 2),
                cv_area=cv(a["area_mm2"]), cv_length=cv(a["length_mm"]), cv_thickness=cv(a["thickness_mm"]),
                seconds_med=round(float(np.median(a["seconds"])), 2))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--mni-resolution", type=int, default=1, choices=[1, 2])
    ap.add_argument("--itk-first", action="store_true", help="run the test subject first")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_poses = 2 if args.quick else args.poses
    table, details = {}, {}
    hs = heads(args.mni_resolution)
    order = sorted(hs, key=lambda k: ("ITK" not in k) if args.itk_first else ("ITK" in k))
    for name in order:
        h = hs[name]
        rng = np.random.default_rng(2024)
        rows = []
        worst = None
        for k in range(n_poses):
            t, ang, sh = synth.random_pose(rng, center_mm=h["centre"])
            row, res = score(h, synth.transform_volume(h["vol"], t), t, f"pose {k}: rot {np.round(ang, 1).tolist()} "
                             f"deg, shift {np.round(sh, 1).tolist()} mm")
            rows.append(row)
            print(name, row, flush=True)
            if res is not None and (worst is None or row["dice"] < worst[0]):
                worst = (row["dice"], res, row["case"])
        if worst is not None:
            fig = qc_figure(worst[1], title=f"{name}, worst pose ({worst[2]}): Dice {worst[0]:.3f}")
            fig.savefig(out / f"worst_pose_{h['split']}.png", dpi=90, bbox_inches="tight")
        robust = []
        if not args.quick:
            for label, vol, t in perturbations(h, name):
                row, res = score(h, vol, t, label)
                robust.append(row)
                print(name, row, flush=True)
        table[name] = dict(split=h["split"], poses=summarise(rows), robust=summarise(robust) if robust else None)
        details[name] = dict(poses=rows, robust=robust)
        if "ITK" in name:
            row, res = score(h, h["vol"], np.eye(4), "as bundled")
            details[name]["as_bundled"] = row
            fig = qc_figure(res, title=f"jaxmesh cc on the bundled ITK subject: Dice {row['dice']:.3f}")
            fig.savefig(out / "qc_itk.png", dpi=100, bbox_inches="tight")
        write_tables(out, args, n_poses, table, details)


def write_tables(out, args, n_poses, table, details):
    meta = dict(command="python experiments/volume_poses.py" + (" --quick" if args.quick else "")
                + f" --poses {n_poses} --mni-resolution {args.mni_resolution}",
                machine=f"{platform.machine()} CPU, {platform.python_version()}, shared 2-core machine (times noisy)",
                poses_per_head=n_poses)
    (out / "poses.json").write_text(json.dumps(dict(meta=meta, table=table, details=details), indent=1))
    lines = [f"Command: `{meta['command']}`; {meta['machine']}.", "",
             "| head | split | cases | errors | normal err median / max (deg) | offset median / max (mm) | "
             "Dice mean / min | area err median / max (%) | CV area / length / thickness (%) | median s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, t in table.items():
        for kind in ("poses", "robust"):
            s = t[kind]
            if not s:
                continue
            label = f"{t['split']}, {'random rigid poses' if kind == 'poses' else 'single perturbations'}"
            if s.get("dice_mean") is None:
                lines.append(f"| {name} | {label} | {s['n']} | {s['errors']} | | | | | | |")
                continue
            cvs = f"{s['cv_area']} / {s['cv_length']} / {s['cv_thickness']}" if kind == "poses" else "-"
            lines.append(f"| {name} | {label} | {s['n']} | {s['errors']} | {s['normal_med']} / {s['normal_max']} | "
                         f"{s['offset_med']} / {s['offset_max']} | {s['dice_mean']} / {s['dice_min']} | "
                         f"{s['area_err_med']} / {s['area_err_max']} | {cvs} | {s['seconds_med']} |")
    lines += ["", "<details><summary>every case</summary>", "",
              "| head | case | normal err (deg) | offset (mm) | init Dice | Dice | area err (%) | QC | s |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, d in details.items():
        for r in d["poses"] + d["robust"] + ([d["as_bundled"]] if "as_bundled" in d else []):
            if "error" in r:
                lines.append(f"| {name} | {r['case']} | error: {r['error']} | | | | | | {r['seconds']} |")
            else:
                lines.append(f"| {name} | {r['case']} | {r['normal_err_deg']} | {r['offset_mm']} | {r['init_dice']} | "
                             f"{r['dice']} | {r['area_err_pct']} | {'; '.join(r['qc_flags'])} | {r['seconds']} |")
    lines += ["", "</details>"]
    (out / "poses.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:10]))


if __name__ == "__main__":
    main()
