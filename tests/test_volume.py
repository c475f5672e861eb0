"""The volume pipeline: NIfTI geometry, the mid-sagittal plane under poses, automatic init, bad input."""

from __future__ import annotations

import json

import nibabel
import numpy as np
import pytest

from jaxmesh.metrics import dice
from jaxmesh.volume import (
    Plane,
    Volume,
    detect_midsagittal_plane,
    extract_slice,
    itk_cc_reference,
    itk_reference_plane,
    itk_subject_path,
    load_volume,
    locate_cc,
    mni_cc_reference,
    plane_angle_deg,
    plane_offset_mm,
    resample_mask,
    run_subject,
    segment_volume,
    volume_from_array,
)
from jaxmesh.volume.synth import random_pose, rigid_matrix, transform_volume

MNI_BRAIN_CENTRE = np.array([0.0, -18.0, 18.0])


@pytest.fixture(scope="module")
def mni2():
    from nilearn import datasets

    t = datasets.load_mni152_template(resolution=2)
    return volume_from_array(np.asarray(t.get_fdata(), np.float32), t.affine, source="MNI152 2 mm")


@pytest.fixture(scope="module")
def itk():
    return load_volume(itk_subject_path())


def _save(tmp_path, data, affine, name="v.nii.gz"):
    p = tmp_path / name
    nibabel.save(nibabel.Nifti1Image(np.asarray(data), np.asarray(affine, float)), str(p))
    return p


# ---------------------------------------------------------------- geometry
def test_load_keeps_world_and_reorients(tmp_path, itk):
    raw = nibabel.load(str(itk_subject_path()))
    assert nibabel.aff2axcodes(raw.affine) == ("L", "S", "A")
    assert itk.shape == (128, 62, 128)
    np.testing.assert_allclose(itk.voxel_mm, [2.0, 3.0, 2.0])
    # a voxel of the canonical volume is at the same world point as the raw voxel holding the same value
    ijk = np.array([70, 30, 64])
    xyz = itk.to_world(ijk)
    raw_ijk = np.round(np.linalg.inv(raw.affine) @ np.r_[xyz, 1])[:3].astype(int)
    assert itk.data[tuple(ijk)] == np.asarray(raw.dataobj)[tuple(raw_ijk)]


def test_slice_affine_round_trip(tmp_path, itk):
    """A pixel of midsagittal.nii.gz maps to the world point it was sampled from, and holds that value."""
    plane = Plane([0.98, 0.1, 0.17], itk.center_mm())
    slc = extract_slice(itk, plane, 1.0)
    from jaxmesh.volume import save_nifti

    save_nifti(tmp_path / "m.nii.gz", slc.image[:, :, None], slc.affine)
    img = nibabel.load(str(tmp_path / "m.nii.gz"))
    data = np.asarray(img.dataobj)[:, :, 0]
    rng = np.random.default_rng(0)
    rr, cc = np.nonzero(slc.inside)
    for k in rng.choice(len(rr), 20, replace=False):
        r, c = rr[k], cc[k]
        world = (img.affine @ [r, c, 0, 1])[:3]
        # the NIfTI header stores the affine in float32: 1e-4 mm is its rounding at a few hundred mm
        assert abs(plane.distance(world)) < 1e-4
        np.testing.assert_allclose(world, slc.to_world([r, c]), atol=1e-4)
        assert data[r, c] == pytest.approx(float(itk.sample(world)), rel=1e-5, abs=1e-4)
    # orientation: +col toward anterior, +row toward inferior, square pixels
    a = img.affine[:3, :3]
    assert a[1, 1] > 0.9 and a[2, 0] < -0.9
    np.testing.assert_allclose(np.linalg.norm(a, axis=0), [1.0, 1.0, 1.0], atol=1e-9)


def test_resample_mask_follows_a_pose():
    ref, aff = mni_cc_reference()
    vol = Volume(np.zeros((100, 120, 100), np.float32), np.array(
        [[2.0, 0, 0, -99], [0, 2.0, 0, -130], [0, 0, 2.0, -80], [0, 0, 0, 1]]), "grid")
    t = rigid_matrix((12.0, -5.0, 7.0), (4.0, -6.0, 3.0), MNI_BRAIN_CENTRE)
    plane = Plane([1, 0, 0], [0, 0, 0]).transformed(t)
    moved = resample_mask(ref, aff, extract_slice(vol, plane), world_transform=t)
    still = resample_mask(ref, aff, extract_slice(vol, Plane([1, 0, 0], [0, 0, 0])))
    assert abs(int(moved.sum()) - int(still.sum())) < 0.03 * still.sum()
    assert abs(int(still.sum()) - int(ref[6].sum())) < 0.03 * ref[6].sum()


# ---------------------------------------------------------------- plane
def test_plane_under_random_poses(mni2):
    truth = Plane([1, 0, 0], [0, 0, 0])
    rng = np.random.default_rng(14)
    errors = []
    for _ in range(3):
        t, _, _ = random_pose(rng, center_mm=MNI_BRAIN_CENTRE)
        p = detect_midsagittal_plane(transform_volume(mni2, t))
        moved = truth.transformed(t)
        centre = t[:3, :3] @ MNI_BRAIN_CENTRE + t[:3, 3]
        errors.append((plane_angle_deg(p, moved), plane_offset_mm(p, moved, centre)))
    errors = np.array(errors)
    assert np.all(errors[:, 0] <= 2.0) and np.median(errors[:, 0]) <= 1.0, errors
    assert np.all(errors[:, 1] <= 1.5), errors


def test_plane_of_the_real_subject(itk):
    p = detect_midsagittal_plane(itk)
    ref = itk_reference_plane()
    assert plane_angle_deg(p, ref) <= 2.0
    info = json.loads((itk_subject_path().parent / "itk_subject.json").read_text())
    assert plane_offset_mm(p, ref, info["brain_centre_mm"]) <= 1.5


def test_hand_placed_landmarks_check_the_reference_plane(itk):
    """The landmarks file is consistent (world = affine x voxel), its plane is their least-squares plane
    (checked against an independent numpy fit: the smallest eigenvector of the scatter matrix), and the
    detector's plane and the darkest-voxel reference cross it within 1 mm at the CC, at most 2.5 deg apart."""
    from importlib import resources

    from jaxmesh.volume import itk_landmark_plane, itk_landmarks

    doc = json.loads(resources.files("jaxmesh").joinpath("data", "itk_midline_landmarks.json").read_text())
    ijk, aff = np.asarray(doc["voxel_ijk"]), np.asarray(doc["affine"])
    np.testing.assert_allclose(aff, itk.affine)
    np.testing.assert_allclose(itk_landmarks(), ijk @ aff[:3, :3].T + aff[:3, 3], atol=1e-3)
    w = itk_landmarks()
    c = w.mean(axis=0)
    evals, evecs = np.linalg.eigh((w - c).T @ (w - c))
    plane = itk_landmark_plane()
    assert abs(np.dot(plane.normal, evecs[:, 0])) == pytest.approx(1.0, abs=1e-9) and plane.normal[0] > 0
    np.testing.assert_allclose(plane.point, c)
    assert np.sqrt(evals[0] / len(w)) < 1.0  # RMS residual, mm: the points lie near one plane
    cc, caff = itk_cc_reference()
    cc_centre = np.argwhere(cc).mean(axis=0) @ caff[:3, :3].T + caff[:3, 3]
    for p in (detect_midsagittal_plane(itk), itk_reference_plane()):
        assert plane_angle_deg(p, plane) <= 2.5
        assert plane_offset_mm(p, plane, cc_centre) <= 1.0


# ---------------------------------------------------------------- automatic init and the pipeline
def test_autoinit_and_fit_on_the_real_subject(tmp_path):
    rec = run_subject(itk_subject_path(), tmp_path / "s")
    for f in ("midsagittal.nii.gz", "cc_mask.nii.gz", "mesh.json", "measures.json", "qc.png"):
        assert (tmp_path / "s" / f).stat().st_size > 0
    m = json.loads((tmp_path / "s" / "measures.json").read_text())
    assert m["plane"]["normal"][0] > 0.9 and m["fit_status"] == rec["fit_status"]
    # a good fit: a high confidence from its own evidence, and no QC flag
    assert 0.5 < m["confidence"] <= 1.0 and m["qc_flags"] == [] and m["evidence"]["edge_support"] > 0.8
    assert m["meshing_fallback"] is False and isinstance(m["fit_warnings"], list)  # the template init is elongated
    mask_img = nibabel.load(str(tmp_path / "s" / "cc_mask.nii.gz"))
    mid = nibabel.load(str(tmp_path / "s" / "midsagittal.nii.gz"))
    np.testing.assert_allclose(mask_img.affine, mid.affine)
    mask = np.asarray(mask_img.dataobj)[:, :, 0] > 0
    ref, aff = itk_cc_reference()
    from jaxmesh.volume.slicing import Slice

    slc = Slice(np.asarray(mid.dataobj)[:, :, 0], mid.affine, 1.0, Plane(m["plane"]["normal"], m["plane"]["point"]),
                np.ones(mask.shape, bool))
    truth = resample_mask(ref, aff, slc)
    assert dice(mask, truth) >= 0.85
    assert abs(mask.sum() - truth.sum()) <= 0.10 * truth.sum()

    # cc's own outputs go back in with no flags: measure its mask, refit from it on its slice
    from jaxmesh import cli

    assert cli.main(["measure", "--mask", str(tmp_path / "s" / "cc_mask.nii.gz"), "--out", str(tmp_path / "m")]) == 0
    mm = json.loads((tmp_path / "m" / "measures.json").read_text())
    assert mm["pixel_mm"] == 1.0 and mm["area_mm2"] == pytest.approx(m["area_mm2"], rel=0.03)
    assert mm["length_mm"] == pytest.approx(m["length_mm"], rel=0.03)
    assert cli.main(["segment", "--image", str(tmp_path / "s" / "midsagittal.nii.gz"), "--init-mask",
                     str(tmp_path / "s" / "cc_mask.nii.gz"), "--out", str(tmp_path / "g")]) == 0
    from jaxmesh.io import read_mask

    assert dice(read_mask(tmp_path / "g" / "mask.png"), mask) >= 0.9


def test_the_slice_pixel_size_reaches_the_fit(itk):
    """segment_volume fits the slice it extracts at ``pixel_mm`` with that pixel size (it once fitted a 2 mm
    slice with 1 mm settings and then warned to pass the pixel size): no size warning, the same CC."""
    one = segment_volume(itk)
    for pixel_mm in (0.7, 2.0):
        res = segment_volume(itk, plane=one.plane, pixel_mm=pixel_mm)
        assert res.info.pixel_mm == pixel_mm and res.slice.pixel_mm == pixel_mm
        assert not any("pixel size" in w for w in res.info.warnings), res.info.warnings
        assert res.area_mm2 == pytest.approx(one.area_mm2, rel=0.06), pixel_mm


def test_cc_pixel_mm_reaches_the_fit_through_the_cohort_path(tmp_path):
    """``jaxmesh cc --pixel-mm``: the cohort path (the command, the runner, run_subject) fits the slice at the
    pixel size asked, records it, and measures the same CC (the volume path's test above, at the command)."""
    import json

    from jaxmesh.cli import main

    areas = {}
    for pixel_mm in ("1", "0.7", "2"):
        out = tmp_path / pixel_mm
        assert main(["cc", str(itk_subject_path()), "--out", str(out), "--pixel-mm", pixel_mm, "--workers", "0"]) == 0
        m = json.loads((out / "KmeansTest_T1UCharRaw" / "measures.json").read_text())
        assert m["pixel_mm"] == float(pixel_mm) and not any("pixel size" in w for w in m["fit_warnings"]), m
        areas[float(pixel_mm)] = m["area_mm2"]
    # measured 6.8 % max - min over the 1 mm area (606-649 mm^2): a guard, not the library issue's 3 % target,
    # which this head does not meet yet (the 2 mm fit is 3 % larger, the 0.7 mm one 4 % smaller)
    assert max(areas.values()) - min(areas.values()) <= 0.08 * areas[1.0], areas


def test_a_nifti_slice_is_read_as_the_slice_it_is(tmp_path):
    """2-D NIfTI and 3-D NIfTI with one axis of size 1: read superior up, anterior right, by the affine."""
    from jaxmesh.io import image_pixel_mm, image_to_nifti_slice, read_image

    rng = np.random.default_rng(0)
    img = rng.random((30, 40))  # rows inferior, cols anterior, 0.8 x 0.5 mm
    sup, ant, right = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    aff = np.eye(4)
    aff[:3, 0], aff[:3, 1], aff[:3, 2], aff[:3, 3] = -0.8 * sup, 0.5 * ant, right, [3.0, -40.0, 60.0]
    stored = {  # the same slice stored in four voxel layouts, each with its own affine
        "as cc writes it": (img[:, :, None], aff),
        "2-D": (img, aff),
        "transposed, singleton first": (img.T[None], aff[:, [2, 1, 0, 3]]),
        "flipped both ways": (img[::-1, ::-1, None], aff @ np.array([[-1, 0, 0, 29], [0, -1, 0, 39], [0, 0, 1, 0],
                                                                     [0, 0, 0, 1.0]])),
    }
    for name, (data, a) in stored.items():
        p = _save(tmp_path, data, a, name=name.replace(" ", "_").replace(",", "") + ".nii.gz")
        np.testing.assert_allclose(read_image(p), img, err_msg=name)
        assert image_pixel_mm(p) == pytest.approx((0.8, 0.5)), name
        back = image_to_nifti_slice(img, p)
        np.testing.assert_allclose(back, np.asarray(nibabel.load(str(p)).dataobj), err_msg=name)
    vol = _save(tmp_path, rng.random((5, 6, 7)), np.diag([1.0, 2.0, 3.0, 1.0]), name="vol.nii.gz")
    assert image_to_nifti_slice(img, vol) is None and image_pixel_mm(vol) == (3.0, 2.0)  # axis 0, one turn


def test_autoinit_on_pitched_scaled_mni(mni2):
    ref, aff = mni_cc_reference()
    t = rigid_matrix((18.0, 0.0, 0.0), (0.0, 5.0, -5.0), MNI_BRAIN_CENTRE, scale=0.85)
    vol = transform_volume(mni2, t)
    res = segment_volume(vol)
    truth = resample_mask(ref, aff, res.slice, world_transform=t)
    assert dice(res.init_mask, truth) >= 0.7
    assert dice(res.mask, truth) >= 0.85


# ---------------------------------------------------------------- bad input
def test_not_nifti(tmp_path):
    p = tmp_path / "x.png"
    p.write_bytes(b"\x89PNG not really")
    with pytest.raises(ValueError, match="not a NIfTI file"):
        run_subject(p, tmp_path / "o")
    q = tmp_path / "y.nii.gz"
    q.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable NIfTI file"):
        run_subject(q, tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_two_d_image(tmp_path):
    p = _save(tmp_path, np.ones((64, 64, 1), np.float32) * np.arange(64.0)[:, None, None], np.eye(4))
    with pytest.raises(ValueError, match="2-D image where a 3-D volume is needed"):
        run_subject(p, tmp_path / "o")


def test_constant_and_empty(tmp_path):
    p = _save(tmp_path, np.full((80, 80, 80), 7, np.int16), np.diag([2, 2, 2, 1]))
    with pytest.raises(ValueError, match="is constant"):
        run_subject(p, tmp_path / "o")
    e = _save(tmp_path, np.zeros((80, 80, 80), np.uint8), np.diag([2, 2, 2, 1]), "e.nii.gz")
    with pytest.raises(ValueError, match="is constant"):
        run_subject(e, tmp_path / "o")


def test_nan_voxels(tmp_path):
    a = np.random.default_rng(0).random((80, 80, 80)).astype(np.float32)
    a[3, 4, 5] = np.nan
    p = _save(tmp_path, a, np.diag([2, 2, 2, 1]))
    with pytest.raises(ValueError, match="1 NaN/inf voxels"):
        run_subject(p, tmp_path / "o")


def test_smaller_than_a_head(tmp_path, itk):
    p = _save(tmp_path, itk.data[40:80, 10:40, 40:80], itk.affine)
    with pytest.raises(ValueError, match="smaller than a head"):
        run_subject(p, tmp_path / "o")


def test_singular_affine(tmp_path):
    a = np.random.default_rng(0).random((60, 60, 60)).astype(np.float32)
    img = nibabel.Nifti1Image(a, np.eye(4))
    img.set_qform(None, code=0)
    img.set_sform(np.diag([2.0, 0.0, 2.0, 1.0]), code=2)  # a header whose voxels have no size along y
    p = tmp_path / "s.nii.gz"
    nibabel.save(img, str(p))
    with pytest.raises(ValueError, match="singular affine"):
        run_subject(p, tmp_path / "o")


def test_no_cc_found(tmp_path):
    # a symmetric head-sized ellipsoid of smooth noise: a plane is found, a CC is not
    rng = np.random.default_rng(1)
    from scipy import ndimage as ndi

    g = np.stack(np.meshgrid(*[np.linspace(-1, 1, 80)] * 3, indexing="ij"))
    blob = (np.sum(g ** 2, axis=0) < 0.8).astype(np.float32)
    tex = ndi.gaussian_filter(rng.random((80, 80, 80)).astype(np.float32), 2.0)
    data = blob * (0.5 + tex + tex[::-1])
    p = _save(tmp_path, data, np.diag([2.5, 2.5, 2.5, 1]))
    with pytest.raises(ValueError, match="no corpus callosum found"):
        run_subject(p, tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_no_cc_in_a_slice_of_noise():
    img = np.random.default_rng(2).random((200, 200)).astype(np.float32)
    with pytest.raises(ValueError, match="no corpus callosum found"):
        locate_cc(img, 1.0)


def test_a_slice_smaller_than_the_template_is_one_line_value_error():
    """60-99 mm slices passed the 60 mm check but fitted the template at no scale (a TypeError once)."""
    rng = np.random.default_rng(3)
    with pytest.raises(ValueError, match=r"too small to hold a corpus callosum"):
        locate_cc(rng.random((50, 120)).astype(np.float32), 1.0)
    for shape, pixel_mm in (((60, 60), 1.0), ((80, 80), 1.0), ((45, 45), 2.0)):
        with pytest.raises(ValueError, match=r"^the slice is \d+ x \d+ mm, smaller than the 70 x 99 mm .* or an init "
                                             r"mask$"):
            locate_cc(rng.random(shape).astype(np.float32), pixel_mm)


def test_input_is_not_modified(tmp_path, itk):
    import shutil

    p = tmp_path / "in.nii.gz"
    shutil.copy(itk_subject_path(), p)
    before = p.read_bytes()
    stat = p.stat().st_mtime_ns
    extract_slice(load_volume(p), detect_midsagittal_plane(load_volume(p)))
    assert p.read_bytes() == before and p.stat().st_mtime_ns == stat


def test_demo_is_the_volume_job(tmp_path, capsys):
    """``jaxmesh demo``: the bundled real volume to DIR/SUBJECT/ with measures.json and qc.png, printing the
    plane, the CC area, the mean thickness, the Dice against the bundled reference and the time."""
    import json

    from jaxmesh.cli import main

    assert main(["demo", "--out", str(tmp_path / "demo")]) == 0
    line = capsys.readouterr().out.strip()
    assert "plane normal" in line and "CC area" in line and "mean thickness" in line and " s in all" in line
    dice = float(line.split("Dice ")[1].split(" ")[0])
    assert dice >= 0.90, line
    folder = tmp_path / "demo" / "KmeansTest_T1UCharRaw"
    assert sorted(p.name for p in folder.iterdir()) == ["cc_mask.nii.gz", "measures.json", "mesh.json",
                                                        "midsagittal.nii.gz", "qc.png"]
    m = json.loads((folder / "measures.json").read_text())
    assert m["fit_status"] and len(m["thickness_mm"]) == 100 and "msp_brain_area_mm2" not in m
    # the frame's ends in world mm: the genu's front lies anterior (+y, RAS) of the splenium's back
    a, p = np.asarray(m["frame"]["anterior_end_mm"]), np.asarray(m["frame"]["posterior_end_mm"])
    assert a[1] - p[1] > 50 and np.linalg.norm(a - p) == pytest.approx(m["straight_length_mm"], rel=0.05)
    assert set(m["plane"]) == {"normal", "point", "score"} or {"normal", "point"} <= set(m["plane"])


def test_fit_status_names_the_stages_that_did_not_end_well():
    """A stage that ended NONFINITE, ENERGY_GAIN, ... is the fit status (and a QC flag); decisions are not."""
    import types

    from jaxmesh.fitting import Stage
    from jaxmesh.volume.pipeline import fit_status

    def info(*statuses):
        return types.SimpleNamespace(stages=[Stage(name=f"s{i}", sigma=1.0, steps=1, status=s, energy=0.0)
                                             for i, s in enumerate(statuses)])

    fine = ("OK", "CONVERGED", "OK (dt halved 1x after the guard caught a step)", "REVERTED to the grid pose",
            "KEPT: energy -3 < the fit's -2", "NOT KEPT: energy -1 not below the fit's -2 (ties within 1e-05 kept)")
    assert fit_status(info(*fine)) == "ok"
    bad = fit_status(info("OK", "ENERGY_GAIN at every dt down to 0.01 (4 halvings): ...",
                       "REVERTED to the round before: the dynamics ended NONFINITE"))
    assert bad.startswith("stage status: s1: ENERGY_GAIN") and "s2: REVERTED to the round before" in bad
