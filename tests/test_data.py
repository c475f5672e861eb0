"""Bundled MNI152 CC slices and references, and the seeded CC phantom generator (jaxmesh.data)."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage as ndi
from skimage.measure import find_contours

import jaxmesh as jm
from jaxmesh import data as jd

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(jd.__file__).resolve().parent / "data"


def dice(a, b):
    return 2.0 * np.logical_and(a, b).sum() / (a.sum() + b.sum())


def medial_length(mesh):
    med = np.asarray(mesh.x, np.float64)[np.asarray(mesh.medial)]
    return float(np.linalg.norm(np.diff(med, axis=0), axis=1).sum())


# ---------------------------------------------------------------------------------------------
# MNI slices
# ---------------------------------------------------------------------------------------------
def test_bundled_slices_and_shapes():
    assert jd.mni_slices() == (0, 1, 2, 3, 4, 5, 6)
    for x in jd.mni_slices():
        img, mask, info = jd.load_mni_slice(x)
        assert img.shape == mask.shape == (189, 233)
        assert img.dtype == np.float32 and mask.dtype == bool
        assert 0.0 <= img.min() and img.max() <= 1.0
        assert info["x_mm"] == x and info["index"] == 98 + x and info["resolution_mm"] == 1
    img, mask, info = jd.load_mni_slice(2, crop=True)
    r0, r1, c0, c1 = jd.CC_CROP
    np.testing.assert_array_equal(img, jd.load_mni_slice(2)[0][r0:r1, c0:c1])
    np.testing.assert_array_equal(mask, jd.load_mni_slice(2)[1][r0:r1, c0:c1])
    assert img.shape == (80, 128) and mask.any() and not mask[[0, -1]].any() and not mask[:, [0, -1]].any()
    img2, mask2, _ = jd.load_mni_slice(0, resolution=2)
    assert img2.shape == mask2.shape == (94, 116)
    full = jd.load_mni_slice(0)[0][:188, :232]
    np.testing.assert_allclose(img2, full.reshape(94, 2, 116, 2).mean(axis=(1, 3)), atol=1e-6)
    assert jd.load_mni_slice(0, resolution=2, crop=True)[0].shape == (40, 64)


def test_negative_x_is_the_mirror_slice_and_bad_positions_raise():
    a = jd.load_mni_slice(4)
    b = jd.load_mni_slice(-4)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert b[2]["index"] == 98 - 4
    for bad in (7, 0.5, -9):
        with pytest.raises(ValueError, match="x_mm="):
            jd.load_mni_slice(bad)
    with pytest.raises(ValueError, match="resolution="):
        jd.load_mni_slice(0, resolution=3)


def test_outputs_are_fresh_arrays():
    img, mask, _ = jd.load_mni_slice(0)
    img[:] = 0.0
    mask[:] = False
    img2, mask2, _ = jd.load_mni_slice(0)
    assert img2.max() > 0.5 and mask2.any()


def test_reference_rule_reproduces_the_bundled_masks():
    wm0 = jd.load_mni_wm(0)
    for x in jd.mni_slices():
        ref = jd.cc_reference_mask(jd.load_mni_wm(x), None if x == 0 else wm0)
        np.testing.assert_array_equal(ref, jd.load_mni_slice(x)[1])


def test_references_are_the_cc_only():
    """One solid CC-sized component in the anatomical CC position, whose medial length stays within 10 % of
    the mid-sagittal one across x (a leak into fornix, cingulum or subcallosal white matter would not)."""
    lengths = {}
    for x in jd.mni_slices():
        img, mask, info = jd.load_mni_slice(x)
        lab, n = ndi.label(mask)
        assert n == 1 and np.array_equal(ndi.binary_fill_holes(mask), mask)
        assert 450 <= mask.sum() <= 1000  # human mid-sagittal CC areas are about 500-800 mm^2
        rows, cols = np.nonzero(mask)
        a = info["pixel_to_mni"]
        y = a[0, 1] * cols + a[0, 2]
        z = a[1, 0] * rows + a[1, 2]
        assert -48 < y.min() < -30 and 20 < y.max() < 42  # splenium ~ y -40, genu ~ y +32 mm
        assert -10 < z.min() and z.max() < 35
        assert img[mask].mean() > img[ndi.binary_dilation(mask, iterations=3) & ~mask].mean() + 0.1  # bright
        lengths[x] = jm.mesh_from_mask(mask, n_medial=30, return_info=True)[1].geometry.length
    assert all(abs(v / lengths[0] - 1.0) < 0.1 for v in lengths.values()), lengths
    # negative control: without the mid-sagittal restriction, x = 6 leaks into the subcallosal white matter
    raw = jd.cc_reference_mask(jd.load_mni_wm(6))
    assert raw.sum() > jd.load_mni_slice(6)[1].sum() + 30


def test_reference_rule_input_errors():
    with pytest.raises(ValueError, match="seed pixel"):
        jd.cc_reference_mask(np.zeros((189, 233)))
    with pytest.raises(ValueError, match="shape"):
        jd.cc_reference_mask(np.zeros((10, 10)))


def test_index_notice_and_checksums():
    index = json.loads((DATA / "mni_index.json").read_text())
    assert index["format"] == "jaxmesh.mni_slices" and index["version"] == 1
    for s in index["slices"]:
        for key in ("image", "wm", "mask"):
            assert hashlib.sha256((DATA / s[key]).read_bytes()).hexdigest() == s["sha256"][key]
    notice = (DATA / index["notice_file"]).read_text()
    assert "Copyright (C) 1993-2004 Louis Collins" in notice and jd.MNI_NOTICE in notice
    assert jd.load_mni_slice(0)[2]["notice"] == jd.MNI_NOTICE


def test_loading_needs_no_nilearn():
    code = (
        "import sys; sys.modules['nilearn'] = None; sys.modules['nibabel'] = None\n"
        "from jaxmesh.data import load_mni_slice\n"
        "img, mask, info = load_mni_slice(3, resolution=2)\n"
        "print(mask.sum())\n"
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(Path(jd.__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    assert int(res.stdout.strip()) > 100


def test_make_mni_data_regenerates_the_bundled_files():
    pytest.importorskip("nilearn")  # the optional [mri] extra; the bundled data needs no nilearn
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import make_mni_data
    finally:
        sys.path.pop(0)
    files = make_mni_data.build()
    # the MNI files (the ITK subject's, itk_*, ITK_*, come from experiments/make_itk_reference.py,
    # the confidence model from experiments/confidence.py)
    made_elsewhere = {"confidence.json"}
    assert set(files) == {p.name for p in DATA.iterdir() if p.suffix in (".png", ".json", ".txt")
                          and not p.name.lower().startswith("itk") and p.name not in made_elsewhere}
    for name, data in files.items():
        assert (DATA / name).read_bytes() == data, name


# ---------------------------------------------------------------------------------------------
# phantoms
# ---------------------------------------------------------------------------------------------
def test_phantom_is_seeded_and_well_formed():
    a = jd.cc_phantom(7)
    b = jd.cc_phantom(7)
    c = jd.cc_phantom(8)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(np.asarray(a.mesh.x), np.asarray(b.mesh.x))
    assert a.params == b.params and a.params != c.params and not np.array_equal(a.mask, c.mask)
    image, mask, mesh, params = a
    assert image.shape == mask.shape == (96, 144) and image.dtype == np.float32 and mask.dtype == bool
    assert 0.0 <= image.min() and image.max() <= 1.0 and np.isfinite(image).all()
    assert mesh.layout == jm.mesh.Ladder(30, tuple(jm.SpringKind))
    assert ndi.label(mask)[1] == 1 and not mask[[0, -1]].any() and not mask[:, [0, -1]].any()
    json.dumps(params.to_dict())


def test_phantom_true_mesh_matches_its_mask():
    for seed in range(4):
        ph = jd.cc_phantom(seed)
        x = np.asarray(ph.mesh.x, np.float64)
        assert dice(jm.rasterize(ph.mesh, ph.mask.shape), ph.mask) >= 0.97
        # boundary nodes lie on the continuous outline, within 1 px of the pixel mask's 0.5 iso-contour
        contour = max(find_contours(np.pad(ph.mask.astype(float), 1), 0.5), key=len) - 1.0
        bnd = x[np.concatenate([np.asarray(ph.mesh.left), np.asarray(ph.mesh.right)])]
        d = np.sqrt(((bnd[:, None, :] - contour[None]) ** 2).sum(-1)).min(1)
        assert d.max() < 1.0
        # the CC convention: medial[0] at the genu end (higher col), left is inferior over the body
        assert x[0, 1] > x[29, 1]
        assert np.all(x[30:60][10:20, 0] > x[60:90][10:20, 0])
        # uniform arc length along the medial axis
        seg = np.linalg.norm(np.diff(x[:30], axis=0), axis=1)
        assert seg.std() / seg.mean() < 0.02


@pytest.mark.x64
def test_mesh_from_phantom_mask_corresponds_to_the_true_mesh():
    for ph in jd.phantom_population(6, seed=3):
        mesh = jm.mesh_from_mask(ph.mask, n_medial=30, dtype="float64")
        err = np.linalg.norm(np.asarray(mesh.x) - np.asarray(ph.mesh.x, np.float64), axis=1)
        assert err.mean() < 0.5 * ph.params.t_body  # node for node, within half the body's thickness
        assert err.max() < 0.5 * ph.params.t_splenium


def test_phantom_parameters_control_the_shape():
    def thickness(ph, k):
        x = np.asarray(ph.mesh.x, np.float64)
        return np.linalg.norm(x[30 + k] - x[60 + k])

    base = dict(vary=False, noise=0.0)
    thin, thick = jd.cc_phantom(0, t_genu=9.0, **base), jd.cc_phantom(0, t_genu=13.0, **base)
    g = [max(thickness(p, k) for k in range(2, 10)) for p in (thin, thick)]
    assert g[1] - g[0] == pytest.approx(4.0, abs=1.0)
    thin, thick = jd.cc_phantom(0, t_splenium=10.0, **base), jd.cc_phantom(0, t_splenium=15.0, **base)
    s = [max(thickness(p, k) for k in range(20, 29)) for p in (thin, thick)]
    assert s[1] - s[0] == pytest.approx(5.0, abs=1.0)
    thin, thick = jd.cc_phantom(0, t_body=4.0, **base), jd.cc_phantom(0, t_body=8.0, **base)
    b = [thickness(p, 14) for p in (thin, thick)]
    assert b[1] - b[0] == pytest.approx(4.0, abs=1.0)
    short, long_ = jd.cc_phantom(0, length=80.0, **base), jd.cc_phantom(0, length=100.0, **base)
    assert medial_length(long_.mesh) - medial_length(short.mesh) == pytest.approx(20.0, abs=1.0)
    assert medial_length(short.mesh) == pytest.approx(80.0, abs=1.0)

    def turning(ph, k0=12):  # turning of the medial axis over the body and splenium, radians
        med = np.asarray(ph.mesh.x, np.float64)[:30]
        ch = np.diff(med[k0:], axis=0)
        return np.unwrap(np.arctan2(-ch[:, 0], ch[:, 1]))[[0, -1]] @ np.array([-1.0, 1.0])

    flat, curved = jd.cc_phantom(0, arch=np.deg2rad(20), **base), jd.cc_phantom(0, arch=np.deg2rad(70), **base)
    assert turning(curved) - turning(flat) == pytest.approx(np.deg2rad(50), abs=np.deg2rad(12))


def test_phantom_image_is_mri_like():
    ph = jd.cc_phantom(2, noise=0.0, bias=0.0, blur=0.0)
    img, mask = ph.image, ph.mask
    core = ndi.binary_erosion(mask)
    far = ~ndi.binary_dilation(mask, iterations=20)
    assert img[core].mean() == pytest.approx(0.85, abs=0.01)  # white matter
    assert img[far].mean() == pytest.approx(0.45, abs=0.01)  # tissue background
    assert img.min() < 0.2  # a dark ventricle ...
    rows, cols = np.nonzero(img < 0.2)
    x = np.asarray(ph.mesh.x, np.float64)
    assert cols.min() > x[:, 1].min() and cols.max() < x[:, 1].max()  # ... inside the arch
    # noise: the residual's standard deviation in the flat background is the requested sigma
    noisy = jd.cc_phantom(2, noise=0.05, bias=0.0, blur=0.0)
    assert np.std(noisy.image[far] - img[far]) == pytest.approx(0.05, rel=0.1)
    # bias field: smooth, within +-bias
    biased = jd.cc_phantom(2, noise=0.0, bias=0.2, blur=0.0)
    ratio = biased.image[far] / img[far]
    assert 0.79 < ratio.min() and ratio.max() < 1.21 and ratio.max() - ratio.min() > 0.1
    # blur spreads the edge
    blurred = jd.cc_phantom(2, noise=0.0, bias=0.0, blur=1.5)
    edge = ndi.binary_dilation(mask) & ~mask
    assert blurred.image[edge].mean() > img[edge].mean()


def test_phantom_population_varies_and_is_reproducible():
    pop = jd.phantom_population(10, seed=4)
    again = jd.phantom_population(3, seed=4)
    assert [p.params for p in pop[:3]] == [p.params for p in again]
    for name in ("length", "t_genu", "t_body", "t_splenium", "arch", "genu_turn"):
        vals = np.array([getattr(p.params, name) for p in pop])
        lo, hi = jd.PHANTOM_RANGES[name]
        assert np.all((vals >= lo) & (vals <= hi)) and vals.std() > 0.1 * (hi - lo)
    # measured thickness follows the drawn parameter across the population
    meas = [np.linalg.norm(np.asarray(p.mesh.x)[30 + 14] - np.asarray(p.mesh.x)[60 + 14]) for p in pop]
    assert np.corrcoef(meas, [p.params.t_body for p in pop])[0, 1] > 0.9


def test_phantom_at_2mm_meshes_at_30_nodes():
    ph = jd.cc_phantom(1, scale=0.5)
    assert ph.image.shape == (48, 72)
    mesh = jm.mesh_from_mask(ph.mask, n_medial=30)
    assert dice(jm.rasterize(mesh, ph.mask.shape), ph.mask) >= 0.95


def test_phantom_bad_arguments():
    with pytest.raises(ValueError, match="unknown parameter"):
        jd.cc_phantom(0, thickness=3.0)
    with pytest.raises(ValueError, match="t_body"):
        jd.cc_phantom(0, t_body=-1.0)
    with pytest.raises(ValueError, match="does not fit"):
        jd.cc_phantom(0, shape=(40, 60))
    with pytest.raises(ValueError, match="bias"):
        jd.cc_phantom(0, bias=1.5)
    with pytest.raises(ValueError, match="n="):
        jd.phantom_population(0)
