"""The data everyone works with: MNI152 corpus callosum slices and synthetic CC phantoms.

Real data (bundled, offline, no nilearn needed)
-----------------------------------------------
Sagittal slices x = 0, 1, ..., 6 mm of the MNI ICBM 2009a nonlinear symmetric T1
template, as shipped inside nilearn (``load_mni152_template(resolution=1)``,
shape (197, 233, 189), 1 mm voxels, first-axis index 98 is x = 0), each with
the template's white-matter probability slice
(``load_mni152_wm_template(resolution=1)``) and a corpus callosum (CC)
reference mask derived from it. The template is exactly left/right symmetric,
so x = -k is x = +k. ``experiments/make_mni_data.py`` regenerates the files
from nilearn; the template's copyright and permission notice is
:data:`MNI_NOTICE` (and ``jaxmesh/data/MNI152_NOTICE.txt``).

Orientation: every slice is ``np.rot90(volume[98 + x])``, the whole slice
(189 x 233 px at 1 mm): rows run superior to inferior, columns posterior to
anterior, so the CC is a bright arch with the genu at higher col and the
splenium at lower col. Pixel ``(row, col)`` is at MNI ``y = col - 134``,
``z = 116 - row`` (mm). ``crop=True`` returns the fixed window
``rows 64:144, cols 64:192`` (80 x 128 px) that holds the CC of every bundled
slice. ``resolution=2`` returns a 2 mm/px version: the (even-cropped, 188 x 232)
1 mm slice averaged over 2x2 pixel blocks, its reference mask being the block
mean of the 1 mm mask >= 0.5 (the CC is then about 45 px long along its
medial axis).

**Reference rule** (:func:`cc_reference_mask`): the CC at slice x is the
4-connected component containing the seed pixel ``(row, col) = (90, 130)``
(MNI y = -4, z = 26 mm, inside the CC body in every slice x = 0..7) of
``{WM(x) >= 0.5}`` restricted to the mid-sagittal reference dilated by a disc
of radius 2 px; holes are filled. The mid-sagittal reference (x = 0) is the same
component without the restriction. The 0.5 threshold separates the CC from
the fornix (a separate component below it at x <= 4) and from the cingulum
(above it, separated by the callosal sulcus up to x = 6); the restriction to
within 2 mm of the mid-sagittal CC cuts the subcallosal white matter that
joins the rostrum at x = 6. At x >= 7 the CC merges with the hemispheres'
white matter and no rule of this kind isolates it; only x = 0..6 are bundled.
``results/meshing/mni_references.png`` shows every reference on its slice.

Synthetic data (:mod:`jaxmesh.phantoms`, re-exported here)
-----------------------------------------------------------
:func:`cc_phantom` draws a seeded CC-like shape with controlled variation
(length, thickness at the genu, body and splenium, arch curvature, genu turn,
pose), renders an MRI-like image (tissue background, a lateral ventricle
under the body, blur, a multiplicative bias field and Gaussian noise) and
returns the true mask and the true mesh. :func:`phantom_population` draws many.
MNI is a single symmetric brain (its parasagittal slices are near-duplicates);
the phantoms supply the shape variation a training set of many subjects would.
"""

from __future__ import annotations

import functools
import json
from importlib import resources

import numpy as np
from scipy import ndimage as ndi

from .phantoms import PHANTOM_DEFAULTS as PHANTOM_DEFAULTS
from .phantoms import PHANTOM_RANGES as PHANTOM_RANGES
from .phantoms import Phantom as Phantom
from .phantoms import PhantomParams as PhantomParams
from .phantoms import cc_phantom as cc_phantom
from .phantoms import phantom_population as phantom_population

__all__ = [
    "CC_CROP",
    "CC_SEED",
    "MNI_NOTICE",
    "PHANTOM_DEFAULTS",
    "PHANTOM_RANGES",
    "Phantom",
    "PhantomParams",
    "cc_phantom",
    "cc_reference_mask",
    "load_mni_slice",
    "load_mni_wm",
    "mni_slices",
    "phantom_population",
]

#: Seed pixel (row, col) of the CC reference rule, in the rot90 1 mm slice (MNI y = -4, z = 26 mm).
CC_SEED = (90, 130)
#: Crop window (row0, row1, col0, col1) of ``load_mni_slice(..., crop=True)`` at 1 mm.
CC_CROP = (64, 144, 64, 192)
_REF_THRESHOLD = 0.5
_REF_MARGIN = 2  # px: parasagittal references stay within this of the mid-sagittal one
_INDEX = "mni_index.json"

#: Copyright and permission notice of the MNI ICBM152 template (it must go with every copy of the data).
MNI_NOTICE = (
    "Copyright (C) 1993-2004 Louis Collins, McConnell Brain Imaging Centre, Montreal Neurological "
    "Institute, McGill University. Permission to use, copy, modify, and distribute this software and "
    "its documentation for any purpose and without fee is hereby granted, provided that the above "
    "copyright notice appear in all copies. The authors and McGill University make no representations "
    "about the suitability of this software for any purpose. It is provided \"as is\" without express "
    "or implied warranty. The authors are not responsible for any data loss, equipment damage, property "
    "loss, or injury to subjects or patients resulting from the use or misuse of this software package."
)


# ---------------------------------------------------------------------------------------------
# the reference rule
# ---------------------------------------------------------------------------------------------
def _seed_component(binary, seed):
    lab, _ = ndi.label(binary)  # 4-connectivity (cross structure)
    k = lab[seed]
    if k == 0:
        raise ValueError(
            f"the CC seed pixel {seed} is not white matter (WM < {_REF_THRESHOLD}) in this slice; "
            "pass a sagittal slice in the bundled np.rot90 orientation at 1 mm"
        )
    return lab == k


def cc_reference_mask(wm, mid_wm=None):
    """The corpus callosum reference mask of a WM probability slice (the rule of the module docstring).

    Parameters
    ----------
    wm : (189, 233) float
        White-matter probability in [0, 1] of the slice, ``np.rot90(wm_volume[98 + x])`` at 1 mm.
    mid_wm : (189, 233) float or None
        The mid-sagittal (x = 0) WM slice; None when ``wm`` is itself mid-sagittal.

    Returns
    -------
    (189, 233) bool
    """
    wm = np.asarray(wm, np.float64)
    if wm.ndim != 2 or not (0 <= CC_SEED[0] < wm.shape[0] and 0 <= CC_SEED[1] < wm.shape[1]):
        raise ValueError(f"wm has shape {wm.shape}; pass a 2D 1 mm sagittal slice (189, 233) in rot90 orientation")
    binary = wm >= _REF_THRESHOLD
    if mid_wm is not None:
        mid = cc_reference_mask(mid_wm)
        if mid.shape != wm.shape:
            raise ValueError(f"mid_wm has shape {mid.shape}; it must match wm {wm.shape}")
        disc = _disc(_REF_MARGIN)
        binary &= ndi.binary_dilation(mid, structure=disc)
    return ndi.binary_fill_holes(_seed_component(binary, CC_SEED))


def _disc(r):
    rr, cc = np.mgrid[-r : r + 1, -r : r + 1]
    return rr * rr + cc * cc <= r * r


# ---------------------------------------------------------------------------------------------
# bundled MNI slices
# ---------------------------------------------------------------------------------------------
def _data_file(name):
    return resources.files("jaxmesh").joinpath("data", name)


@functools.lru_cache(maxsize=1)
def _index():
    f = _data_file(_INDEX)
    if not f.is_file():  # pragma: no cover - only a broken install gets here
        raise FileNotFoundError(
            "jaxmesh's bundled MNI data is missing; reinstall jaxmesh or run experiments/make_mni_data.py"
        )
    return json.loads(f.read_text())


@functools.lru_cache(maxsize=64)
def _png(name):
    import cv2

    buf = np.frombuffer(_data_file(name).read_bytes(), np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint8:  # pragma: no cover
        raise ValueError(f"bundled file {name!r} is not an 8-bit grayscale PNG; reinstall jaxmesh")
    img.setflags(write=False)
    return img


def mni_slices() -> tuple[int, ...]:
    """The bundled sagittal positions x (mm): ``(0, 1, 2, 3, 4, 5, 6)``."""
    return tuple(int(s["x_mm"]) for s in _index()["slices"])


def _entry(x_mm):
    if isinstance(x_mm, bool) or not float(x_mm).is_integer():
        raise ValueError(f"x_mm={x_mm!r} must be an integer number of mm; bundled slices are {mni_slices()}")
    x = abs(int(x_mm))  # the template is exactly left/right symmetric
    for s in _index()["slices"]:
        if int(s["x_mm"]) == x:
            return s
    raise ValueError(
        f"x_mm={x_mm!r} is not bundled; choose one of {mni_slices()} (or their negatives: the template is "
        "symmetric). Beyond 6 mm the CC merges with the hemispheres' white matter"
    )


def _block_mean(a):
    h, w = (a.shape[0] // 2) * 2, (a.shape[1] // 2) * 2
    a = a[:h, :w]
    return a.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))


def _finish(img, crop, resolution):
    if crop:
        r0, r1, c0, c1 = CC_CROP
        img = img[r0:r1, c0:c1]
    if resolution == 2:
        img = _block_mean(img)
    return img


def _check_resolution(resolution):
    if resolution not in (1, 2) or isinstance(resolution, bool):
        raise ValueError(f"resolution={resolution!r} must be 1 or 2 (mm per pixel)")
    return int(resolution)


def load_mni_slice(x_mm: int = 0, *, resolution: int = 1, crop: bool = False):
    """A bundled MNI152 sagittal T1 slice and its corpus callosum reference mask.

    Parameters
    ----------
    x_mm : int
        Sagittal position, mm (0 is mid-sagittal); one of :func:`mni_slices`
        or its negative.
    resolution : {1, 2}
        Pixel size, mm. 2 gives the 2x2 block mean of the 1 mm slice (mask:
        block mean of the 1 mm mask >= 0.5).
    crop : bool
        Return the fixed CC window :data:`CC_CROP` (80 x 128 px at 1 mm,
        40 x 64 at 2 mm) instead of the whole slice (189 x 233, or 94 x 116).

    Returns
    -------
    image : (H, W) float32
        T1 intensity in [0, 1] (the template's 8-bit values / 255); the CC is a
        bright arch, genu at higher col.
    mask : (H, W) bool
        The CC reference (see the module docstring for the rule).
    info : dict
        ``x_mm``, ``resolution_mm``, ``index`` (voxel index on the template's
        first axis), ``crop`` (row0, row1, col0, col1 in 1 mm slice pixels, or
        None), ``pixel_to_mni`` (3x3: ``[y, z, 1] = A @ [row, col, 1]``, mm),
        ``orientation``, ``reference_rule``, ``source`` and ``notice``.

    Examples
    --------
    >>> from jaxmesh.data import load_mni_slice
    >>> image, mask, info = load_mni_slice(0, crop=True)
    >>> image.shape, mask.dtype
    ((80, 128), dtype('bool'))
    """
    res = _check_resolution(resolution)
    e = _entry(x_mm)
    img = _finish(_png(e["image"]).astype(np.float32) / np.float32(255.0), crop, res).astype(np.float32)
    m = _png(e["mask"]) > 0
    mask = _finish(m.astype(np.float64), crop, res) >= 0.5 if res == 2 else _finish(m, crop, res).copy()
    idx = _index()
    r0, c0 = (CC_CROP[0], CC_CROP[2]) if crop else (0, 0)
    # 1 mm slice pixel (row1, col1) is at y = col1 - 134, z = 116 - row1; 2 mm pixel (R, C) covers 2R..2R+1
    f, off = (2.0, 0.5) if res == 2 else (1.0, 0.0)
    a = np.array([[0.0, f, c0 + off - 134.0], [-f, 0.0, 116.0 - r0 - off], [0.0, 0.0, 1.0]])
    info = {
        "x_mm": int(x_mm),
        "resolution_mm": res,
        "index": int(e["index"]) if int(x_mm) >= 0 else 196 - int(e["index"]),
        "crop": tuple(CC_CROP) if crop else None,
        "pixel_to_mni": a,
        "orientation": idx["orientation"],
        "reference_rule": idx["reference_rule"],
        "source": idx["source"],
        "notice": MNI_NOTICE,
    }
    return img, mask, info


def load_mni_wm(x_mm: int = 0, *, resolution: int = 1, crop: bool = False) -> np.ndarray:
    """The template's white-matter probability at slice x, (H, W) float32 in [0, 1] (as :func:`load_mni_slice`)."""
    res = _check_resolution(resolution)
    e = _entry(x_mm)
    return _finish(_png(e["wm"]).astype(np.float32) / np.float32(255.0), crop, res).astype(np.float32)
