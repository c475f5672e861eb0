"""Segmentation by dynamics (paper sec. 2, 3.1, 3.3): jm.segment, jaxmesh segment / demo, image I/O."""

import dataclasses
import hashlib
import json
import re
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh import data
from jaxmesh.image import normalize_image
from jaxmesh.io import read_image, read_mask, write_mask, write_png
from jaxmesh.metrics import dice, hd95, summary

NEAR = dict(translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95)
FAR = dict(translation=(-4.0, -8.0), angle=np.deg2rad(6.0), scale=0.9)


@pytest.fixture(scope="module")
def mni0():
    img, ref, _ = data.load_mni_slice(0)
    other = data.load_mni_slice(6)[1]  # the init is another slice's shape, never the reference itself
    return img, ref, other


@pytest.mark.parametrize("start, target", [(NEAR, 0.93), (FAR, 0.85)])
def test_mni_midsagittal_from_near_and_far_starts(mni0, start, target):
    img, ref, other = mni0
    init = jm.transform_mask(other, **start)
    mask, mesh, info = jm.segment(img, init)
    assert dice(mask, ref) >= target, (dice(init, ref), dice(mask, ref), info.stages)
    assert mask.shape == img.shape and mask.dtype == bool
    np.testing.assert_array_equal(mask, jm.rasterize(mesh, img.shape))  # the model is the product
    assert info.polarity == 1.0 and np.all(np.isfinite(np.asarray(mesh.x)))


def test_contrast_inversion_flips_polarity(mni0):
    img, ref, other = mni0
    mask, _, info = jm.segment(img.max() - img, jm.transform_mask(other, **NEAR))
    assert info.polarity == -1.0
    assert dice(mask, ref) >= 0.9


def test_grid_search_second_polarity_is_the_negated_pass(mni0):
    """The polarity energy is linear in the polarity: grid_search's shortcut equals a second explicit pass."""
    from jaxmesh.fitting.common import FieldCache, grid_energies, grid_search

    img, ref, other = mni0
    mesh = jm.mesh_from_mask(other, n_medial=20)
    c0 = jnp.mean(mesh.x, axis=0)
    grid = np.array([[tr, tc, a, s] for tr in (-4.0, 0.0, 4.0) for tc in (-4.0, 0.0, 4.0) for a in (-0.1, 0.0)
                     for s in (0.0, 0.1)])
    fields = FieldCache(jm.DynamicConfig.of(k_reg=0.05), normalize_image(img), other, mesh.x.dtype)
    best = grid_search(fields, 2.0, mesh, c0, grid, [1.0, -1.0], 4)
    e, pol, pose = best.energy, best.polarity, best.pose
    both = {p: np.asarray(grid_energies(fields.terms(2.0, mesh, polarity=p, per_edge=4), mesh.x, c0,
                                         jnp.asarray(grid, mesh.x.dtype))) for p in (1.0, -1.0)}
    np.testing.assert_allclose(both[-1.0], -both[1.0], rtol=1e-6, atol=1e-9)
    assert pol == 1.0  # a bright CC
    np.testing.assert_allclose(e, both[1.0].min(), rtol=1e-6)
    np.testing.assert_array_equal(pose, grid[np.argmin(both[1.0])])


def test_choose_polarity_keeps_the_estimate_on_a_near_tie():
    from jaxmesh.fitting.common import POLARITY_MARGIN, choose_polarity

    # grid minima measured on MNI x = 6 (a tie with the dark band below the CC) and phantom 101 (wrong estimate)
    assert choose_polarity({1.0: -512.68, -1.0: -512.72}, [1.0, -1.0]) == 1.0
    assert choose_polarity({-1.0: -545.7, 1.0: -854.0}, [-1.0, 1.0]) == 1.0
    e = -100.0
    assert choose_polarity({1.0: e, -1.0: e * (1 + 0.99 * POLARITY_MARGIN)}, [1.0, -1.0]) == 1.0
    assert choose_polarity({1.0: e, -1.0: e * (1 + 1.01 * POLARITY_MARGIN)}, [1.0, -1.0]) == -1.0
    assert choose_polarity({-1.0: 3.0}, [-1.0]) == -1.0


def test_settle_halves_dt_when_the_guard_catches_a_step(monkeypatch):
    """A blurred MNI slice (the case where eq. 4 at 0.9x the linear bound once overshot the image force).

    Whether a given float32 run overshoots depends on its rounding, so the overshoot is made certain: the
    first run of each deformation stage reports an energy gain, as the guard saw it on that case. The stage
    must rerun at half the dt, say so, and the fit must end well.
    """
    from skimage.filters import gaussian

    from jaxmesh.fitting import relax
    from jaxmesh.stability import Status

    real, seen = relax.simulate, []

    def overshoot_once(mesh, **kw):
        out, info = real(mesh, **kw)
        key = float(kw["dt"])
        if not any(abs(key - d) < 1e-12 for d in seen):  # the first try at this dt: report an energy gain
            seen.append(key)
            if len(seen) <= 2:
                return out, dataclasses.replace(info, status=jnp.asarray(Status.ENERGY_GAIN))
        return out, info

    monkeypatch.setattr(relax, "simulate", overshoot_once)
    img, ref, _ = data.load_mni_slice(5)
    img = gaussian(np.asarray(img, float), sigma=1.5, preserve_range=True)
    init = jm.transform_mask(data.load_mni_slice(1)[1], angle=np.deg2rad(3.0), scale=0.95, translation=(2.0, 2.0))
    mask, mesh, info = jm.segment(img, init, dtype="float32")
    halved = [s for s in info.stages if "halved" in s.status]
    assert halved and all(s.dt < 0.1 for s in halved), info.stages
    assert dice(mask, ref) >= 0.9 and np.all(np.isfinite(np.asarray(mesh.x)))


def test_settle_gives_up_with_a_clear_error(monkeypatch):
    from jaxmesh.fitting import relax as fit
    from jaxmesh.stability import Status

    real = fit.simulate
    calls = []

    def always_bad(mesh, **kw):
        out, info = real(mesh, **kw)
        calls.append(kw["dt"])
        return out, dataclasses.replace(info, status=jnp.asarray(Status.DIVERGED))

    monkeypatch.setattr(fit, "simulate", always_bad)
    img, _, _ = data.load_mni_slice(0)
    with pytest.raises(jm.NonFiniteError, match=r"DIVERGED even at dt=.*lower k_ext"):
        jm.segment(img, data.load_mni_slice(6)[1])
    assert len(calls) == fit.SETTLE_RETRIES + 1
    np.testing.assert_allclose(np.diff(np.log2(calls)), -1.0)  # dt halves on each retry


def test_a_persisting_energy_gain_is_reported_not_raised(monkeypatch):
    """An energy gain that no halving of dt removes is no time-step instability: kept, and the stage says so."""
    from jaxmesh.fitting import relax as fit
    from jaxmesh.stability import Status

    real = fit.simulate

    def always_gain(mesh, **kw):
        out, info = real(mesh, **kw)
        return out, dataclasses.replace(info, status=jnp.asarray(Status.ENERGY_GAIN))

    monkeypatch.setattr(fit, "simulate", always_gain)
    img, ref, _ = data.load_mni_slice(0)
    mask, mesh, info = jm.segment(img, jm.transform_mask(data.load_mni_slice(6)[1], **NEAR))
    deform = [s for s in info.stages if s.name == "deform"]
    assert deform and all("ENERGY_GAIN at every dt" in s.status for s in deform)
    assert np.all(np.isfinite(np.asarray(mesh.x)))


@pytest.fixture(scope="module")
def mni_model():
    return jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=30) for x in (1, 3, 5)])


def test_model_stage_is_guarded_and_reports_the_runs_status(mni0, mni_model, monkeypatch):
    """The model-driven stage: dt within the stability bound, halved when a round gains energy, the status the run's."""
    from jaxmesh.fitting import model_dynamic as md
    from jaxmesh.stability import Status

    img, ref, other = mni0
    real = md.projected_dynamics
    calls = []

    def first_bad(mesh, term, basis, dt, *a, **k):
        out, w, s, status = real(mesh, term, basis, dt, *a, **k)
        calls.append(float(dt))
        if len(calls) == 1:  # the first try of the first stage: one round gained energy
            status = status.at[3].set(Status.ENERGY_GAIN)
        return out, w, s, status

    monkeypatch.setattr(md, "projected_dynamics", first_bad)
    mask, mesh, info = jm.segment(img, jm.transform_mask(other, **NEAR), model=mni_model)
    model_stages = [s for s in info.stages if s.name.startswith("model level")]
    # the injected gain halves dt for the retry; the run may catch further steps of its own at the smaller dt
    # (the projections change the rest lengths, so a round can gain energy at any dt), and the status counts them
    halvings = re.search(r"dt halved (\d+)x", model_stages[0].status)
    assert halvings and calls[1] == pytest.approx(calls[0] / 2)
    assert model_stages[0].dt == pytest.approx(calls[0] / 2 ** int(halvings.group(1)))
    assert all(s.status.startswith(("OK", "CONVERGED")) for s in model_stages[1:])
    assert calls[0] <= float(np.float32(jm.DynamicConfig().dynamics.dt)) and dice(mask, ref) >= 0.9  # dt in float32

    def always_bad(mesh, term, basis, dt, *a, **k):
        out, w, s, status = real(mesh, term, basis, dt, *a, **k)
        return out, w, s, status.at[0].set(Status.DIVERGED)

    monkeypatch.setattr(md, "projected_dynamics", always_bad)
    with pytest.raises(jm.NonFiniteError, match=r"model level 0 stage .*DIVERGED even at dt="):
        jm.segment(img, jm.transform_mask(other, **NEAR), model=mni_model)


def test_a_model_never_makes_a_warped_shape_worse(mni0, mni_model):
    """A subject-like CC outside the model's span (the slice warped smoothly): the gradient fit with the model is
    no worse than without. (The model-driven dynamic fit is not held to this: on this slice it ends at 0.912
    against 0.924 without the model; the docs' test tables report the gap.)"""
    method = "gradient"
    from scipy import ndimage as ndi

    img, ref, other = mni0
    rr, cc = np.mgrid[: img.shape[0], : img.shape[1]].astype(float)
    d = np.stack([4.0 * np.sin(2 * np.pi * cc / 50.0 + 0.3), 3.0 * np.cos(2 * np.pi * rr / 45.0 + 1.1)])
    warped = ndi.map_coordinates(np.asarray(img, float), np.stack([rr, cc]) + d, order=1, mode="nearest")
    wref = ndi.map_coordinates(ref.astype(float), np.stack([rr, cc]) + d, order=1, mode="nearest") > 0.5
    init = jm.transform_mask(other, **NEAR)  # the unwarped x = 6 shape
    without = dice(jm.segment(warped, init, method=method)[0], wref)
    with_model = dice(jm.segment(warped, init, method=method, model=mni_model)[0], wref)
    assert without >= 0.85
    assert with_model >= without - 0.005, (with_model, without)


def test_eq3_image_term_by_name(mni0):
    img, ref, other = mni0
    mask, _, _ = jm.segment(img, jm.transform_mask(other, **NEAR), image_term="potential")
    assert dice(mask, ref) >= 0.8  # eq. 3 alone (with the region term) still works from a near start


def test_missing_edge_does_not_leak():
    ph = data.cc_phantom(3, vary=False)
    img = np.array(ph.image, dtype=float)
    inside = float(np.median(img[ph.mask]))
    rr, cc = np.nonzero(ph.mask)
    top = rr.min()
    body = cc[rr == top].mean()
    # a bright slab touching the top of the body: the edge there is gone over ~20 px
    leak = np.zeros_like(ph.mask)
    leak[max(top - 14, 0):top + 1, int(body) - 10:int(body) + 10] = True
    leak &= ~ph.mask
    img[leak] = inside
    init = jm.transform_mask(ph.mask, **NEAR)
    mask, _, _ = jm.segment(img, init)
    assert dice(mask, ph.mask) >= 0.85
    assert (mask & leak).sum() < 0.25 * leak.sum(), "the boundary leaked into the slab"


def test_transform_mask_is_ccw_and_keeps_input():
    m = np.zeros((60, 60), bool)
    m[28:32, 10:50] = True  # a horizontal bar
    before = m.copy()
    r = jm.transform_mask(m, angle=np.deg2rad(30.0))
    np.testing.assert_array_equal(m, before)
    rr, cc = np.nonzero(r)
    # counterclockwise as displayed: the right end (high col) moves up (lower row)
    assert rr[cc > 40].mean() < 30 < rr[cc < 20].mean()
    t = jm.transform_mask(m, translation=(5.0, -3.0))
    np.testing.assert_allclose(np.argwhere(t).mean(0) - np.argwhere(m).mean(0), [5.0, -3.0], atol=1e-9)


@pytest.mark.parametrize(
    "image, mask, match",
    [
        (np.full((40, 40), np.nan), np.ones((40, 40), bool), "NaN/inf pixels"),
        (np.zeros((40, 40)), np.ones((30, 40), bool), "has shape"),
        (np.zeros((40, 40)), np.zeros((40, 40), bool), "empty"),
    ],
)
def test_bad_inputs(image, mask, match):
    if mask.shape == (40, 40) and mask.any():
        mask = mask.copy()
        mask[0] = False
    with pytest.raises(ValueError, match=match):
        jm.segment(image, mask)


def test_bad_options(mni0):
    img, ref, _ = mni0
    with pytest.raises(ValueError, match="unknown segment option"):
        jm.segment(img, ref, k_exd=3)
    with pytest.raises(ValueError, match="image_term='edges' is unknown"):
        jm.segment(img, ref, image_term="edges")


def test_metrics_against_hand_values():
    a = np.zeros((20, 20), bool)
    b = np.zeros((20, 20), bool)
    a[5:15, 5:15] = True
    b[5:15, 7:17] = True
    assert dice(a, b) == pytest.approx(2 * 80 / 200)
    assert hd95(a, a) == 0.0
    assert hd95(a, b) == pytest.approx(2.0, abs=1e-6)  # the contours are 2 px apart on the left/right sides
    assert summary(a, b, pixel_mm=2.0)["hd95_mm"] == pytest.approx(4.0, abs=1e-6)
    # an empty mask has no boundary: the distances are infinite, never NaN
    empty = np.zeros_like(a)
    assert hd95(empty, a) == np.inf and hd95(a, empty) == np.inf and hd95(empty, empty) == 0.0
    s = summary(empty, a)
    assert s["dice"] == 0.0 and s["hd95_px"] == np.inf and s["hd95_mm"] == np.inf and s["mcd_px"] == np.inf


# ---------------------------------------------------------------------------------------------
# I/O
# ---------------------------------------------------------------------------------------------
def test_read_image_formats(tmp_path):
    import cv2

    base = (np.arange(30 * 40).reshape(30, 40) % 251).astype(np.uint8)
    write_png(tmp_path / "a8.png", base)
    np.testing.assert_array_equal(read_image(tmp_path / "a8.png"), base)
    u16 = base.astype(np.uint16) * 250
    write_png(tmp_path / "a16.png", u16)
    np.testing.assert_array_equal(read_image(tmp_path / "a16.png"), u16)
    rgb = np.stack([base, base, base], -1)
    write_png(tmp_path / "rgb.png", rgb)
    np.testing.assert_allclose(read_image(tmp_path / "rgb.png"), base, atol=1e-9)
    cv2.imwrite(str(tmp_path / "a.tif"), u16)
    np.testing.assert_array_equal(read_image(tmp_path / "a.tif"), u16)
    cv2.imwrite(str(tmp_path / "a.jpg"), base)
    assert read_image(tmp_path / "a.jpg").shape == base.shape
    np.save(tmp_path / "a.npy", base.astype(np.float32))
    np.testing.assert_array_equal(read_image(tmp_path / "a.npy"), base)


def test_read_nifti_slice(tmp_path):
    nib = pytest.importorskip("nibabel")
    vol = np.random.default_rng(0).normal(size=(5, 12, 9))
    nib.save(nib.Nifti1Image(vol, np.eye(4)), str(tmp_path / "v.nii.gz"))
    np.testing.assert_allclose(read_image(tmp_path / "v.nii.gz", slice_index=3), np.rot90(vol[3]))
    np.testing.assert_allclose(read_image(tmp_path / "v.nii.gz"), np.rot90(vol[2]))  # the middle slice
    with pytest.raises(ValueError, match="slice_index=7 is out of range"):
        read_image(tmp_path / "v.nii.gz", slice_index=7)


def test_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_image(tmp_path / "missing.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="cannot read image file"):
        read_image(tmp_path / "junk.png")
    np.save(tmp_path / "nan.npy", np.full((8, 8), np.nan))
    with pytest.raises(ValueError, match="NaN/inf pixels"):
        read_image(tmp_path / "nan.npy")
    write_mask(tmp_path / "empty.png", np.zeros((8, 8), bool))
    with pytest.raises(ValueError, match="is empty"):
        read_mask(tmp_path / "empty.png")


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def _run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "jaxmesh", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=900)


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def cli_inputs(tmp_path_factory, mni0):
    d = tmp_path_factory.mktemp("cli")
    img, ref, other = mni0
    write_png(d / "img.png", np.round(img * 65535).astype(np.uint16))
    write_mask(d / "init.png", jm.transform_mask(other, **NEAR))
    write_mask(d / "ref.png", ref)
    return d


def test_cli_segment_writes_outputs(cli_inputs, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mask.png").write_bytes(b"old")  # an existing file is replaced whole
    before = {p.name: _sha(p) for p in cli_inputs.iterdir()}
    r = _run("segment", "--image", str(cli_inputs / "img.png"), "--init-mask", str(cli_inputs / "init.png"),
             "--out", str(out), "--reference", str(cli_inputs / "ref.png"))
    assert r.returncode == 0, r.stderr
    assert "Dice" in r.stdout and "HD95" in r.stdout and len(r.stdout.strip().splitlines()) == 1
    m = read_image(out / "mask.png")
    assert m.shape == (189, 233) and set(np.unique(m)) <= {0.0, 255.0}
    assert dice(m > 0, read_mask(cli_inputs / "ref.png")) >= 0.93
    assert jm.load_mesh(out / "mesh.json").n_nodes == 90
    assert (out / "overlay.png").stat().st_size > 1000
    assert {p.name: _sha(p) for p in cli_inputs.iterdir()} == before  # inputs untouched
    assert sorted(p.name for p in out.iterdir()) == ["mask.png", "measures.json", "mesh.json", "overlay.png"]
    measures = json.loads((out / "measures.json").read_text())  # issue 15: segment writes the measures too
    assert measures["pixel_mm"] == 1.0 and measures["anterior"] == "right" and len(measures["thickness_mm"]) == 100
    assert abs(measures["area_mm2"] - m.astype(bool).sum()) < 0.1 * m.astype(bool).sum()
    assert json.loads((out / "mesh.json").read_text())["meta"]["image_path"] == str((cli_inputs / "img.png").resolve())


@pytest.mark.parametrize(
    "case, match",
    [
        ("missing", "does not exist"),
        ("unreadable", "cannot read image file"),
        ("shape", "has shape"),
        ("empty", "is empty"),
        ("nan", "NaN/inf pixels"),
        ("preset", "is a gradient-fit preset"),
    ],
)
def test_cli_segment_bad_input(cli_inputs, tmp_path, case, match):
    image, init = cli_inputs / "img.png", cli_inputs / "init.png"
    if case == "missing":
        image = tmp_path / "nope.png"
    elif case == "unreadable":
        image = tmp_path / "bad.png"
        image.write_bytes(b"\x89PNG garbage")
    elif case == "shape":
        init = tmp_path / "small.png"
        write_mask(init, np.ones((20, 20), bool))
    elif case == "empty":
        init = tmp_path / "empty.png"
        write_mask(init, np.zeros((189, 233), bool))
    elif case == "nan":
        image = tmp_path / "nan.npy"
        a = np.zeros((189, 233))
        a[5, 5] = np.nan
        np.save(image, a)
    out = tmp_path / "out"
    extra = ("--preset", "fast") if case == "preset" else ()
    r = _run("segment", "--image", str(image), "--init-mask", str(init), "--out", str(out), *extra)
    assert r.returncode == 2
    assert match in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists() or not any(out.iterdir())


def test_cli_help_lists_every_option():
    r = _run("segment", "--help")
    for opt in ("--image", "--init-mask", "--out", "--reference", "--method", "--n-medial", "--slice", "--preset"):
        assert opt in r.stdout


def test_demo_mni_slice_runs(tmp_path):
    """The earlier 2-D demo (``jaxmesh demo --mni-slice``); ``jaxmesh demo`` itself is the volume job
    (tests/test_volume.py)."""
    r = _run("demo", "--mni-slice", "--out", str(tmp_path / "demo"))
    assert r.returncode == 0, r.stderr
    assert "Dice" in r.stdout
    d = float(r.stdout.split("->")[1].split(",")[0])
    assert d >= 0.93
    assert (tmp_path / "demo" / "overlay.png").exists()


def test_a_slice_fitted_at_the_wrong_pixel_size_warns(monkeypatch):
    """A 2 mm slice's CC is half as long in px: without pixel_mm=2 the fit assumes 1 mm and says so."""
    import importlib
    import warnings

    from jaxmesh.fitting import common

    seg = importlib.import_module("jaxmesh.fitting.segment")  # the module (the package's `segment` is the function)

    img1, ref1, _ = data.load_mni_slice(0)
    img2, ref2, _ = data.load_mni_slice(0, resolution=2)
    assert common.check_size(ref1, None) is None  # 1 mm slice, 1 mm assumed
    assert common.check_size(ref2, 2.0) is None  # 2 mm slice, its pixel size given
    msg = common.check_size(ref2, None)
    assert re.search(r"mm with pixel_mm not given.*pass the slice's pixel size", msg), msg
    length = float(re.search(r"is (\d+) px long", msg).group(1))
    rows, cols = np.nonzero(ref2)
    assert 0.9 * np.ptp(cols) <= length <= 1.2 * np.hypot(np.ptp(rows), np.ptp(cols)) + 1  # the mask's extent
    assert "pixel_mm=0.5" in common.check_size(ref1, 0.5)  # a 1 mm slice claimed to be 0.5 mm

    # jm.segment checks before it fits (the fit itself is replaced: only the check is under test)
    monkeypatch.setattr(seg, "_run", lambda image, mask, *a: (mask, None, jm.SegmentInfo(
        method="dynamic", polarity=1.0, pose={}, stages=[], seconds=0.0, energy=0.0, warnings=["from the fit"])))
    with pytest.warns(UserWarning, match="pass the slice's pixel size"):
        info = jm.segment(img2, ref2, anterior="right")[2]
    assert info.warnings == [msg, "from the fit"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jm.segment(img2, ref2, anterior="right", pixel_mm=2.0)
        jm.segment(img2, ref2, anterior="right", config=jm.DynamicConfig.of(pixel_mm=2.0))


@pytest.mark.parametrize("shear_ks", [0.1, None])
def test_relaxation_softens_the_shear_springs_by_their_own_factor(monkeypatch, shear_ks):
    """relax_shear_ks softens the shear springs, relax_ks every other spring; the fit keeps its own ks."""
    from jaxmesh.fitting import relax as rx
    from jaxmesh.fitting.common import Stage

    mesh = jm.mesh_from_mask(data.cc_phantom(100).mask, n_medial=12)
    seen = []

    def fake_settle(start, term, cfg, **kw):
        seen.append(np.asarray(start.ks, np.float64))
        return start, Stage(name="relax", sigma=1.0, steps=1, status="OK", energy=0.0)

    monkeypatch.setattr(rx, "settle", fake_settle)
    monkeypatch.setattr(rx, "guard_dt", lambda *a, **k: 0.1)
    ctx = type("Ctx", (), {"term": staticmethod(lambda sigma, m, k_reg=None: None)})()
    cfg = jm.DynamicConfig.of(relax_ks=0.3, relax_shear_ks=shear_ks, relax_rounds=2)
    out, stages = rx.relax(mesh, cfg, ctx)
    ks0, kind = np.asarray(mesh.ks, np.float64), np.asarray(mesh.kind)
    shear = kind == int(jm.SpringKind.SHEAR)
    assert shear.any() and (~shear).any() and len(seen) == 2 == len(stages)
    for ks in seen:
        np.testing.assert_allclose(ks[~shear], 0.3 * ks0[~shear], rtol=1e-6)
        np.testing.assert_allclose(ks[shear], (0.3 if shear_ks is None else shear_ks) * ks0[shear], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.ks), np.asarray(mesh.ks))
    with pytest.raises(ValueError, match=r"relax_shear_ks=1.5 must be in \(0, 1\] or None"):
        jm.DynamicConfig.of(relax_shear_ks=1.5)


def test_relax_k_reg_sets_the_region_term_of_the_relaxation_only(monkeypatch):
    """relax_k_reg is the region term's strength in the relaxation's settles, k_reg in every other stage's."""
    from jaxmesh.fitting import dynamic as dynamic_fit
    from jaxmesh.fitting import relax as rx

    ph = data.cc_phantom(100)
    # the start: the mean-shape phantom moved by a fixed offset, not this phantom's own mask
    init = np.roll(np.asarray(data.cc_phantom(0, vary=False).mask, bool), (2, 2), axis=(0, 1))
    seen = []
    real = rx.settle

    def spy(mesh, term, cfg, **kw):
        region = [t for t in term.terms if isinstance(t, jm.image.RegionForce)]
        seen.append((kw["name"], abs(float(region[0].k_reg))))  # k_reg times the polarity
        return real(mesh, term, cfg, **kw)

    monkeypatch.setattr(rx, "settle", spy)
    monkeypatch.setattr(dynamic_fit, "settle", spy)  # the deformation stages' settles
    masks = {}
    for k in (None, 0.2, 0.9):
        seen.clear()
        masks[k] = jm.segment(ph.image, init, config=jm.DynamicConfig.of(n_medial=12, relax_k_reg=k),
                              anterior="right")[0]
        relax_k = np.array([v for name, v in seen if name.endswith("relax")])  # the fit's and the splenium refit's
        other_k = np.array([v for name, v in seen if not name.endswith("relax")])
        assert relax_k.size and other_k.size, seen
        np.testing.assert_allclose(relax_k, 0.2 if k is None else k, rtol=1e-6)
        np.testing.assert_allclose(other_k, 0.2, rtol=1e-6)
    np.testing.assert_array_equal(masks[None], masks[0.2])  # None is k_reg
    assert masks[0.9].sum() > masks[None].sum()  # a stronger pull outward grows the outline
    with pytest.raises(ValueError, match=r"relax_k_reg=-1.0 must be a finite number >= 0 or None \(None: k_reg\)"):
        jm.DynamicConfig.of(relax_k_reg=-1.0)


def test_folded_cells_counts_inverted_cells():
    """An unfolded mesh (and its mirror image) has no inverted cell; reflected boundary nodes invert theirs."""
    from jaxmesh.fitting.splenium import folded_cells

    mesh = jm.mesh_from_mask(data.cc_phantom(0, vary=False).mask, n_medial=12)
    assert folded_cells(mesh) == 0
    x = np.asarray(mesh.x, np.float64)
    mirrored = x * np.array([1.0, -1.0])
    assert folded_cells(dataclasses.replace(mesh, x=jnp.asarray(mirrored, mesh.x.dtype))) == 0
    med, left = np.asarray(mesh.medial), np.asarray(mesh.left)
    folded = x.copy()
    for i in (5, 6, 7):  # three left nodes reflected through their medial nodes: the two cells between them flip
        folded[left[i]] = 2 * x[med[i]] - x[left[i]]
    assert 2 <= folded_cells(dataclasses.replace(mesh, x=jnp.asarray(folded, mesh.x.dtype))) <= 4


def _thick_splenium_case():
    """A dev phantom of the thick-splenium probe (seed 132, 19 px splenium) and the mean-shape start moved (2, 2)."""
    ph = data.cc_phantom(132, t_splenium=19.0)
    init = np.roll(np.asarray(data.cc_phantom(0, vary=False).mask, bool), (2, 2), axis=(0, 1))
    return np.asarray(ph.image, float), np.asarray(ph.mask, bool), init


def test_splenium_refit_reaches_a_splenium_thicker_than_the_start():
    """The default fit ends with the splenium refit (eq. 6 at the posterior end); on a bulb twice the start's
    thickness it is kept, and it reaches the bulb that the fit without it stops inside."""
    img, ref, init = _thick_splenium_case()
    before = init.copy()
    off, _, info_off = jm.segment(img, init, anterior="right", splenium_scale=None)
    on, mesh, info = jm.segment(img, init, anterior="right")
    np.testing.assert_array_equal(init, before)
    assert not any(s.name.startswith("splenium") for s in info_off.stages)
    last = info.stages[-1]
    assert last.name == "splenium" and last.status.startswith("KEPT"), last
    assert last.details["energy_refit"] < last.details["energy_fit"] and info.energy == last.details["energy_refit"]
    assert dice(on, ref) > dice(off, ref) + 0.05, (dice(off, ref), dice(on, ref))
    assert on.sum() > off.sum()
    np.testing.assert_array_equal(on, jm.rasterize(mesh, img.shape))


def test_splenium_refit_not_kept_leaves_the_fit_as_it_was():
    """A refit with a higher energy (a splenium shrunk, K < 1, on a CC the start fits) is reported and not kept:
    the mask, mesh and energy are those of the fit without the refit."""
    ph = data.cc_phantom(100)
    init = np.roll(np.asarray(data.cc_phantom(0, vary=False).mask, bool), (2, 2), axis=(0, 1))
    off, mesh_off, info_off = jm.segment(ph.image, init, anterior="right", n_medial=12, splenium_scale=None)
    out, mesh, info = jm.segment(ph.image, init, anterior="right", n_medial=12, splenium_scale=0.5)
    last = info.stages[-1]
    assert last.name == "splenium" and last.status.startswith("NOT KEPT: energy"), last
    assert last.details["energy_refit"] >= last.details["energy_fit"]
    np.testing.assert_array_equal(out, off)
    np.testing.assert_array_equal(np.asarray(mesh.x), np.asarray(mesh_off.x))
    assert info.energy == info_off.energy
    assert [s.name for s in info.stages if not s.name.startswith("splenium")] == [s.name for s in info_off.stages]


@pytest.mark.parametrize("bad", [0.0, -1.4, float("nan"), True, "1.4"])
def test_splenium_scale_is_checked(bad):
    with pytest.raises(ValueError, match=r"splenium_scale=.* must be a finite number > 0 \(eq. 6's amplitude"):
        jm.DynamicConfig.of(splenium_scale=bad)


def _eq6_factor(mesh, fraction, radius, amplitude):
    """Plain numpy eq. 6: each spring's factor ``(1 - d/R)_+ (K - 1) + 1`` where an endpoint is within R of C,
    C at ``fraction`` of the medial arclength and R ``radius`` of it; 1 elsewhere."""
    x, springs = np.asarray(mesh.x, np.float64), np.asarray(mesh.springs)
    med = x[np.asarray(mesh.medial)]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(med, axis=0), axis=1))])
    c = np.array([np.interp(fraction * s[-1], s, med[:, k]) for k in range(2)])
    r = radius * s[-1]
    xi, xj = x[springs[:, 0].astype(int)], x[springs[:, 1].astype(int)]
    inside = (np.linalg.norm(xi - c, axis=1) <= r) | (np.linalg.norm(xj - c, axis=1) <= r)
    d = np.linalg.norm(0.5 * (xi + xj) - c, axis=1)
    return np.where(inside, np.clip(1 - d / r, 0, 1) * (amplitude - 1) + 1, 1.0), xi, med, s


def test_enlarge_splenium_is_eq6_at_the_posterior_end():
    """The refit's start: eq. 6, ``r = ((1 - d/R)_+ (K - 1) + 1) r_old`` for springs with an endpoint within R of
    C, C at 90 % of the medial arclength and R 20 % of it, checked against plain numpy."""
    from jaxmesh.fitting.splenium import SPLENIUM_OPERATOR, enlarge_splenium

    assert (SPLENIUM_OPERATOR.kind, SPLENIUM_OPERATOR.fraction, SPLENIUM_OPERATOR.radius) == ("local_scale", 0.9, 0.2)

    mesh = jm.mesh_from_mask(data.cc_phantom(0, vary=False).mask, n_medial=12)
    out = enlarge_splenium(mesh, 1.4)
    rest = np.asarray(mesh.rest, np.float64)
    factor, xi, med, s = _eq6_factor(mesh, 0.9, 0.2, 1.4)
    expected = factor * rest
    np.testing.assert_allclose(np.asarray(out.rest, np.float64), expected, rtol=1e-5)
    assert np.any(expected > rest * 1.1)  # the splenium grows
    np.testing.assert_array_equal(np.asarray(out.x), np.asarray(mesh.x))  # only the rest lengths change
    genu = (np.linalg.norm(xi - med[0], axis=1) < 0.3 * s[-1]) & (factor == 1.0)  # the anterior end keeps its springs
    assert genu.sum() > 10
    np.testing.assert_array_equal(np.asarray(out.rest)[genu], np.asarray(mesh.rest)[genu])


def test_genu_refit_enlarges_the_anterior_end_and_keeps_a_kept_splenium():
    """The genu refit's start: eq. 6 at 10 % of the medial arclength (R 20 %), and, after a kept splenium
    refit, both ends (the two factors multiply: the operators act in turn on unchanged positions)."""
    from jaxmesh.fitting.splenium import GENU_OPERATOR, SPLENIUM_OPERATOR, enlarge_ends

    assert (GENU_OPERATOR.kind, GENU_OPERATOR.fraction, GENU_OPERATOR.radius) == ("local_scale", 0.1, 0.2)
    mesh = jm.mesh_from_mask(data.cc_phantom(0, vary=False).mask, n_medial=12)
    rest = np.asarray(mesh.rest, np.float64)
    genu, _, _, _ = _eq6_factor(mesh, 0.1, 0.2, 1.3)
    splenium, _, _, _ = _eq6_factor(mesh, 0.9, 0.2, 1.5)
    out = enlarge_ends(mesh, ((GENU_OPERATOR, 1.3),))
    np.testing.assert_allclose(np.asarray(out.rest, np.float64), genu * rest, rtol=1e-5)
    assert np.any(genu > 1.1) and np.all(genu[splenium > 1.0] == 1.0)  # the ends' regions do not overlap
    both = enlarge_ends(mesh, ((GENU_OPERATOR, 1.3), (SPLENIUM_OPERATOR, 1.5)))
    np.testing.assert_allclose(np.asarray(both.rest, np.float64), genu * splenium * rest, rtol=1e-5)


def test_genu_refit_runs_after_the_splenium_refit_and_says_so():
    """``genu_scale`` on: the fit's stages end with the genu refit's, its decision last; off (the default): none."""
    ph = data.cc_phantom(3)
    init = jm.transform_mask(ph.mask, translation=(2.0, -2.0))
    with pytest.raises(ValueError, match=r"genu_scale=0 must be a finite number > 0 .*or None \(no genu refit\)"):
        jm.DynamicConfig.of(genu_scale=0)
    for method in ("dynamic", "gradient"):
        mask, _, info = jm.segment(ph.image, init, method=method, genu_scale=1.4)
        names = [s.name for s in info.stages]
        assert names[-1] == "genu" and info.stages[-1].status.startswith(("KEPT", "NOT KEPT"))
        assert names.index("splenium") < names.index("genu") and any(n.startswith("genu ") for n in names)
        assert info.stages[-1].details["amplitude"] == 1.4
        assert dice(mask, ph.mask) >= 0.9
        _, _, off = jm.segment(ph.image, init, method=method)
        assert not any(s.name.startswith("genu") for s in off.stages)
