"""Regenerate jaxmesh's bundled MNI152 data (``jaxmesh/data/``) from nilearn.

Needs the optional extra ``jaxmesh[mri]`` (nilearn ships the ICBM 2009a
nonlinear symmetric T1 and white-matter templates inside its package; nothing
is downloaded). Writes, for x = 0..6 mm:

    mni_t1_x{X}.png   np.rot90(T1[98 + x]), uint8 (the template's own 8-bit values)
    mni_wm_x{X}.png   np.rot90(WM[98 + x]), uint8 (WM probability * 255)
    mni_cc_x{X}.png   the CC reference mask (jaxmesh.data.cc_reference_mask), 0/255

plus ``mni_index.json`` (the index the loader reads) and ``MNI152_NOTICE.txt``
(the template's copyright and permission notice). Every file is written
atomically. Run from the repository root:

    python experiments/make_mni_data.py [--out jaxmesh/data] [--check]

``--check`` regenerates into memory and only compares with the files in
``--out`` (exit status 1 on any difference).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from jaxmesh.data import CC_SEED, MNI_NOTICE, cc_reference_mask
from jaxmesh.io import atomic_write

X_MM = tuple(range(7))
MID = 98  # index of x = 0 on the template's first axis

ORIENTATION = (
    "np.rot90 of the sagittal slice volume[98 + x]: rows run superior to inferior, columns posterior to "
    "anterior (genu at higher col); pixel (row, col) of the 1 mm slice is at MNI y = col - 134, z = 116 - row"
)
RULE = (
    "CC reference at slice x: the 4-connected component containing the seed pixel (row, col) = "
    f"{tuple(CC_SEED)} (MNI y = -4, z = 26 mm) of {{WM(x) >= 0.5}}, restricted (for x != 0) to the "
    "mid-sagittal reference dilated by a disc of radius 2 px; holes filled. The mid-sagittal reference is "
    "the same component at x = 0 without the restriction."
)
SOURCE = (
    "MNI ICBM152 2009a nonlinear symmetric template (T1 and white-matter probability), as shipped in nilearn "
    "(nilearn.datasets.load_mni152_template / load_mni152_wm_template, resolution=1); Fonov et al., "
    "NeuroImage 47 S102 (2009) and 54(1) 313-327 (2011)"
)


def _to_uint8(vol):
    """nilearn rescales the 8-bit template to [0, 1] by its maximum (255): recover the 8-bit values exactly."""
    v = np.asarray(vol, np.float64) * 255.0
    q = np.rint(v)
    if np.max(np.abs(v - q)) > 1e-3:
        raise SystemExit("unexpected template values: not 8-bit / 255; check the nilearn version")
    return q.astype(np.uint8)


def _png_bytes(a):
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise SystemExit("PNG encoding failed")
    return buf.tobytes()


def build():
    try:
        from nilearn import datasets
    except ImportError:  # pragma: no cover - depends on the environment
        raise SystemExit("this script needs nilearn: pip install 'jaxmesh[mri]'") from None
    t1_img = datasets.load_mni152_template(resolution=1)
    wm_img = datasets.load_mni152_wm_template(resolution=1)
    for name, img in (("T1", t1_img), ("WM", wm_img)):
        if img.shape != (197, 233, 189):
            raise SystemExit(f"{name} template has shape {img.shape}; expected (197, 233, 189)")
        aff = np.asarray(img.affine)
        if not np.allclose(aff[:3, :3], np.eye(3)) or not np.allclose(aff[:3, 3], [-98, -134, -72]):
            raise SystemExit(f"{name} template affine {aff.tolist()} is not the expected 1 mm MNI grid")
    t1 = _to_uint8(t1_img.get_fdata())
    wm = _to_uint8(wm_img.get_fdata())
    files = {}
    slices = []
    wm_mid = np.rot90(wm[MID]).astype(np.float64) / 255.0
    for x in X_MM:
        img = np.rot90(t1[MID + x])
        w = np.rot90(wm[MID + x])
        ref = cc_reference_mask(w.astype(np.float64) / 255.0, None if x == 0 else wm_mid)
        names = {"image": f"mni_t1_x{x}.png", "wm": f"mni_wm_x{x}.png", "mask": f"mni_cc_x{x}.png"}
        files[names["image"]] = _png_bytes(img)
        files[names["wm"]] = _png_bytes(w)
        files[names["mask"]] = _png_bytes(ref.astype(np.uint8) * 255)
        slices.append({
            "x_mm": x,
            "index": MID + x,
            "shape": list(img.shape),
            "cc_area_px": int(ref.sum()),
            **names,
            "sha256": {k: hashlib.sha256(files[v]).hexdigest() for k, v in names.items()},
        })
    index = {
        "format": "jaxmesh.mni_slices",
        "version": 1,
        "source": SOURCE,
        "orientation": ORIENTATION,
        "pixel_mm": 1,
        "reference_rule": RULE,
        "notice_file": "MNI152_NOTICE.txt",
        "slices": slices,
    }
    files["mni_index.json"] = (json.dumps(index, indent=1) + "\n").encode()
    files["MNI152_NOTICE.txt"] = (
        "The MNI152 slices bundled with jaxmesh (mni_t1_x*.png, mni_wm_x*.png and the derived mni_cc_x*.png) are\n"
        "taken from the MNI ICBM152 2009a nonlinear symmetric template (Fonov et al. 2009, 2011), distributed\n"
        "under the following notice:\n\n" + MNI_NOTICE + "\n"
    ).encode()
    return files


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "jaxmesh" / "data"))
    ap.add_argument("--check", action="store_true", help="compare with the files in --out, write nothing")
    args = ap.parse_args(argv)
    out = Path(args.out)
    files = build()
    if args.check:
        bad = [n for n, b in files.items() if not (out / n).is_file() or (out / n).read_bytes() != b]
        for n in bad:
            print(f"differs: {out / n}")
        print("all bundled MNI files match" if not bad else f"{len(bad)} file(s) differ")
        return 1 if bad else 0
    for name, data in files.items():
        with atomic_write(out / name, "wb") as f:
            f.write(data)
    total = sum(len(b) for b in files.values())
    areas = {s["x_mm"]: s["cc_area_px"] for s in json.loads(files["mni_index.json"])["slices"]}
    print(f"wrote {len(files)} files ({total / 1024:.0f} KiB) to {out}; CC areas (px) by x: {areas}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
