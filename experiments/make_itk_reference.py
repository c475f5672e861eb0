"""Make the bundled ITK subject's reference plane and corpus callosum reference (test data).

    python experiments/make_itk_reference.py [--segmentation PATH]

Needs the subject's k-means tissue classes, KmeansTest_T1KmeansPrelimSegmentation.nii.gz from Debian's
insighttoolkit5-examples (default path below; only this script reads it). Writes
jaxmesh/data/itk_cc_reference.nii.gz, jaxmesh/data/itk_subject.json and results/volume/itk_reference.png.

Reference plane (the interhemispheric fissure): for every (y, z) line of voxels of the subject's
skull-stripped brain mask (KmeansTest_T1RawSkullStrip, at least 30 voxels long), the darkest voxel of the
T1 (smoothed 0.5 voxel along x) within +-7 voxels (14 mm) of the line's midpoint, refined to a sub-voxel
position by a parabola, kept if it is at least 15 grey levels darker than the window's median and the
window lies inside the brain; a least-squares plane through those points, with points further than
3 MAD from it trimmed, five times. It does not use jaxmesh's plane detector.

CC reference: on a 1 mm grid within 6 mm of the reference plane, the points where the trilinearly
interpolated T1 is at least the midpoint of the white-matter and grey-matter class means of the k-means
classes (labels 6 and 5), inside the brain mask, forming the 6-connected component that holds the seed
(a point of the CC body picked by eye on the reference-plane slice, world mm below), after removing the
fornix: at the subject's 2 x 3 mm voxels the fornix touches the underside of the CC body, so the points
whose projection onto the reference-plane slice falls in the polygon FORNIX_CUT (drawn by eye below the CC
body, the way an expert edits a threshold segmentation; it leaves the genu and rostrum whole) are excluded;
holes filled in each sagittal layer. The result is checked by eye in results/volume/itk_reference.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

import jaxmesh.viz  # noqa: F401  (Agg backend)
from jaxmesh.volume import Plane, extract_slice, itk_subject_path, load_volume, resample_mask, save_nifti
from jaxmesh.volume.subject import itk_brain_mask

DEBIAN = "/usr/share/doc/insighttoolkit5-examples/examples/Data/KmeansTest_T1KmeansPrelimSegmentation.nii.gz"
#: A point inside the CC body (world mm), picked by eye on the reference-plane slice (pixel row 122, col 110).
SEED_PIXEL = (122, 110)
SLAB_MM = 6.0
#: Fornix exclusion polygon, (col, row) pixels of the 1 mm reference-plane slice: below the inferior border of
#: the CC body between the splenium and the rostrum, down past the fornix columns.
FORNIX_CUT = [(96.0, 130.0), (103.0, 127.5), (112.0, 127.0), (119.0, 128.0), (124.0, 131.0), (126.0, 137.0),
              (126.0, 180.0), (90.0, 180.0), (90.0, 134.0)]
ROOT = Path(__file__).resolve().parents[1]


def fissure_plane(t1, brain):
    d = ndi.gaussian_filter(t1.data, (0.5, 0.0, 0.0))
    pts = []
    I, J, K = t1.shape
    for k in range(K):
        for j in range(J):
            row = brain[:, j, k]
            if row.sum() < 30:
                continue
            ii = np.flatnonzero(row)
            mid = (ii.min() + ii.max()) / 2
            lo, hi = int(mid - 7), int(mid + 7)
            if not brain[lo:hi + 1, j, k].all():
                continue
            seg = d[lo:hi + 1, j, k]
            m = int(np.argmin(seg))
            if m in (0, len(seg) - 1) or np.median(seg) - seg[m] < 15:
                continue
            a, b, c = seg[m - 1], seg[m], seg[m + 1]
            den = a - 2 * b + c
            off = 0.5 * (a - c) / den if den > 0 else 0.0
            pts.append(t1.to_world([lo + m + off, j, k]))
    pts = np.array(pts)
    keep = np.ones(len(pts), bool)
    for _ in range(5):
        c = pts[keep].mean(0)
        n = np.linalg.svd(pts[keep] - c)[2][2]
        r = (pts - c) @ n
        mad = np.median(np.abs(r[keep] - np.median(r[keep])))
        keep = np.abs(r) < 3 * 1.4826 * mad + 1e-9
    return Plane(n, pts[keep].mean(0)), pts[keep], float(mad)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segmentation", default=DEBIAN)
    args = ap.parse_args(argv)
    t1 = load_volume(itk_subject_path())
    bm = itk_brain_mask()
    brain = bm.data > 0.5
    seg = load_volume(args.segmentation)
    wm, gm = float(t1.data[seg.data == 6].mean()), float(t1.data[seg.data == 5].mean())
    thr = 0.5 * (wm + gm)
    plane, fpts, mad = fissure_plane(t1, brain)
    slc = extract_slice(t1, plane, 1.0)
    seed = slc.to_world(np.array(SEED_PIXEL, float))
    # 1 mm grid, world axes, covering the slab around the CC region of the plane
    lo = seed + np.array([-SLAB_MM - 6, -70.0, -50.0])
    hi = seed + np.array([SLAB_MM + 6, 70.0, 50.0])
    shape = np.ceil(hi - lo).astype(int) + 1
    aff = np.eye(4)
    aff[:3, 3] = lo
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    xyz = ijk + lo
    val = t1.sample(xyz)
    inb = ndi.map_coordinates(brain.astype(np.float32), t1.to_voxel(xyz).T, order=1) >= 0.5
    slab = np.abs(plane.distance(xyz)) <= SLAB_MM
    from matplotlib.path import Path as PolyPath

    rc = slc.to_pixel(xyz)
    cut = PolyPath(FORNIX_CUT).contains_points(rc[:, ::-1])
    binary = ((val >= thr) & inb & slab & ~cut).reshape(shape)
    lab, _ = ndi.label(binary)
    s_ijk = tuple(np.round(seed - lo).astype(int))
    if lab[s_ijk] == 0:
        raise SystemExit(f"seed {seed} is not above the threshold {thr:.1f}; pick another seed")
    cc = lab == lab[s_ijk]
    for i in range(shape[0]):
        cc[i] = ndi.binary_fill_holes(cc[i])
    save_nifti(ROOT / "jaxmesh/data/itk_cc_reference.nii.gz", cc.astype(np.uint8), aff)
    ref2d = resample_mask(cc, aff, slc)
    info = {
        "subject": "KmeansTest_T1UCharRaw",
        "source": "Insight Toolkit examples (Debian insighttoolkit5-examples), Apache-2.0, see ITK_NOTICE.txt",
        "split": "test",
        "reference_plane": {"normal": plane.normal.round(6).tolist(), "point": plane.point.round(3).tolist(),
                            "fissure_points": int(len(fpts)), "fissure_mad_mm": round(mad, 3)},
        "brain_centre_mm": np.round(bm.to_world(np.argwhere(brain).mean(0)), 3).tolist(),
        "cc_reference": {"file": "itk_cc_reference.nii.gz", "threshold": round(thr, 2), "wm_mean": round(wm, 2),
                         "gm_mean": round(gm, 2), "seed_mm": np.round(seed, 3).tolist(), "slab_mm": SLAB_MM,
                         "area_mm2_on_reference_plane": int(ref2d.sum()), "rule": __doc__.split("CC reference:")[1]
                         .split("The result")[0].replace("\n", " ").strip()},
    }
    (ROOT / "jaxmesh/data/itk_subject.json").write_text(json.dumps(info, indent=1) + "\n")
    import matplotlib.pyplot as plt

    rr, cc2 = np.nonzero(ref2d)
    fig, ax = plt.subplots(1, 3, figsize=(16, 5.5))
    vmax = np.percentile(slc.image, 99.5)
    ax[0].imshow(slc.image, cmap="gray", vmax=vmax)
    ax[0].contour(ref2d.astype(float), [0.5], colors="#2ca02c", linewidths=1)
    ax[0].set_title("reference plane slice (anterior right) and CC reference", fontsize=9)
    ax[1].imshow(slc.image, cmap="gray", vmax=vmax, interpolation="nearest")
    ax[1].contour(ref2d.astype(float), [0.5], colors="#2ca02c", linewidths=1.2)
    ax[1].plot(SEED_PIXEL[1], SEED_PIXEL[0], "r+")
    poly = np.array(FORNIX_CUT + FORNIX_CUT[:1])
    ax[1].plot(poly[:, 0], poly[:, 1], ":", color="#ff7f0e", lw=1, label="fornix cut")
    ax[1].legend(fontsize=7, loc="lower right")
    ax[1].set_xlim(cc2.min() - 12, cc2.max() + 12)
    ax[1].set_ylim(rr.max() + 12, rr.min() - 12)
    ax[1].set_title(f"CC reference: {int(ref2d.sum())} mm², T1 >= {thr:.1f} (WM {wm:.1f}, GM {gm:.1f})", fontsize=9)
    k = int(round(t1.to_voxel(seed)[2])) + 8
    ax[2].imshow(t1.data[:, :, k].T, origin="lower", cmap="gray", aspect=t1.voxel_mm[1] / t1.voxel_mm[0])
    sel = np.abs(t1.to_voxel(fpts)[:, 2] - k) < 0.5
    q = t1.to_voxel(fpts[sel])
    ax[2].plot(q[:, 0], q[:, 1], "r.", ms=3, label="fissure points")
    jj = np.arange(t1.shape[1])
    p0 = t1.to_world(np.stack([np.zeros_like(jj), jj, np.full_like(jj, k)], 1))
    p1 = t1.to_world(np.stack([np.ones_like(jj), jj, np.full_like(jj, k)], 1))
    ax[2].plot(-plane.distance(p0) / (plane.distance(p1) - plane.distance(p0)), jj, "y-", lw=1, label="plane")
    ax[2].legend(fontsize=7)
    ax[2].set_title(f"axial k={k}: fissure points and the reference plane", fontsize=9)
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    out = ROOT / "results/volume/itk_reference.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90, bbox_inches="tight")
    print(json.dumps(info["reference_plane"]), info["cc_reference"]["area_mm2_on_reference_plane"], "mm2")


if __name__ == "__main__":
    main()
