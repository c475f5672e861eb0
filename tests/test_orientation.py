"""Orientation of 2-D slices (anterior left or right) and pixel sizes: a mirrored slice fits as well as the
original, the side is inferred from the init mask's shape and reported, lengths follow ``pixel_mm``."""

import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh import data
from jaxmesh.fitting.orientation import ANTERIOR_MARGIN, end_thickness, infer_anterior, mirror_mesh
from jaxmesh.metrics import dice

NEAR = dict(translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95)


@pytest.fixture(scope="module")
def mni():
    img, ref, _ = data.load_mni_slice(0)
    init = jm.transform_mask(data.load_mni_slice(6)[1], **NEAR)  # another slice's shape, never the reference
    return img, ref, init


def test_infer_anterior_from_the_init_shape(mni):
    img, ref, init = mni
    right = infer_anterior(init)
    left = infer_anterior(init[:, ::-1])
    assert (right.anterior, left.anterior) == ("right", "left")
    assert right.rule == left.rule == "end thickness" and right.score > 1 + ANTERIOR_MARGIN
    # the thinner end (the rostrum tip) is the anterior one: an independent check on the mesh
    mesh = jm.mesh_from_mask(init, n_medial=30, start="max_col")
    first, last = end_thickness(mesh)
    x = np.asarray(mesh.x)
    ends = np.sort([x[int(mesh.medial[0]), 1], x[int(mesh.medial[-1]), 1]])
    thin_col = x[int(mesh.medial[0]), 1] if first < last else x[int(mesh.medial[-1]), 1]
    assert thin_col == ends[1]  # the thin end is the one at the larger column: anterior right
    # an ellipse has no thinner end: a tie keeps the default
    rr, cc = np.mgrid[:80, :120]
    ellipse = ((rr - 40) / 10.0) ** 2 + ((cc - 60) / 40.0) ** 2 <= 1
    tie = infer_anterior(ellipse)
    assert tie.anterior == "right" and tie.rule.startswith("tie")


def test_model_placement_decides_with_a_model(mni):
    img, ref, init = mni
    model = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=30) for x in (1, 3, 5)])
    assert infer_anterior(init, model=model).rule == "model placement"
    assert infer_anterior(init, model=model).anterior == "right"
    assert infer_anterior(init[:, ::-1], model=model).anterior == "left"


@pytest.mark.parametrize("method", ["dynamic", "gradient"])
def test_a_mirrored_slice_fits_as_well_as_the_original(mni, method):
    img, ref, init = mni
    mask, mesh, info = jm.segment(img, init, method=method)
    mmask, mmesh, minfo = jm.segment(img[:, ::-1], init[:, ::-1], method=method)
    assert info.orientation.anterior == "right" and minfo.orientation.anterior == "left"
    assert abs(dice(mmask, ref[:, ::-1]) - dice(mask, ref)) < 0.005
    assert dice(mask, ref) >= 0.90
    np.testing.assert_array_equal(mmask, jm.rasterize(mmesh, img.shape))  # the mirrored-back mesh is the product
    # medial[0] stays at the anterior tip: at the larger column unmirrored, at the smaller one mirrored
    assert float(mesh.x[int(mesh.medial[0]), 1]) > float(mesh.x[int(mesh.medial[-1]), 1])
    assert float(mmesh.x[int(mmesh.medial[0]), 1]) < float(mmesh.x[int(mmesh.medial[-1]), 1])


@pytest.mark.parametrize("flip", [False, True])
def test_a_model_fit_reuses_the_orientations_mesh(mni, monkeypatch, flip):
    """With a model and no side given, the init is meshed once per orientation, and the fit places the model on
    the mesh of the side it fits: the same fit as with that side given (which meshes the init itself)."""
    import importlib

    seg, orientation, md, placement = (importlib.import_module(f"jaxmesh.{m}") for m in (
        "fitting.segment", "fitting.orientation", "fitting.model_dynamic", "shape.placement"))

    img, ref, init = mni
    if flip:
        img, init = img[:, ::-1], init[:, ::-1]
    model = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=30) for x in (1, 3, 5)])
    calls = []

    def counted(mask, **kw):
        calls.append(kw)
        return jm.mesh_from_mask(mask, **kw)

    for mod in (seg, orientation, md, placement):
        monkeypatch.setattr(mod, "mesh_from_mask", counted)
    mask, mesh, info = jm.segment(img, init, model=model, steps=20)
    assert info.orientation.rule == "model placement"
    assert info.orientation.anterior == ("left" if flip else "right")
    assert len(calls) == 2 and all(kw["n_medial"] == model.n_medial for kw in calls)
    given, _, _ = jm.segment(img, init, model=model, steps=20, anterior=info.orientation.anterior)
    np.testing.assert_array_equal(mask, given)
    assert model.mesh_options() == dict(n_medial=30, sampling="uniform", start="max_col")

def test_a_given_side_is_used_and_reported(mni):
    img, ref, init = mni
    _, _, info = jm.segment(img, init, anterior="right")
    assert info.orientation.rule == "given" and info.orientation.anterior == "right"
    with pytest.raises(ValueError, match="anterior='up' is unknown"):
        jm.segment(img, init, anterior="up")


def test_mirror_mesh_is_an_involution():
    mesh = jm.ribbon(n_medial=7, length=60.0, width=16.0, center=(30.0, 40.0))
    back = mirror_mesh(mirror_mesh(mesh, 100), 100)
    np.testing.assert_allclose(np.asarray(back.x), np.asarray(mesh.x), atol=1e-5)
    flipped = np.asarray(mirror_mesh(mesh, 100).x)
    np.testing.assert_allclose(flipped[:, 1], 99.0 - np.asarray(mesh.x)[:, 1], atol=1e-5)


def test_pixel_mm_converts_the_lengths():

    from jaxmesh.fitting.config import LENGTHS, MIN_SIGMA

    cfg = jm.DynamicConfig.of(pixel_mm=2.0, sigmas=(3.0, 2.0, 1.0))
    px = cfg.in_pixels()
    assert px.energy.sigmas == (1.5, 1.0, max(0.5, MIN_SIGMA)) and px.pixel_mm is None
    assert px.pose.shift == cfg.pose.shift / 2 and px.pose.shift_step == cfg.pose.shift_step / 2
    # the units contract: every length option, the boundary samples' spacing and the speeds included
    assert px.energy.spacing == cfg.energy.spacing / 2 and px.dynamics.speed_tol == cfg.dynamics.speed_tol / 2
    assert px.pose.grid_sigma == cfg.pose.grid_sigma / 2
    g = jm.GradientConfig.of(pixel_mm=0.5)
    assert g.in_pixels().equilibrium.bptt_tol == g.equilibrium.bptt_tol * 2
    assert g.in_pixels().energy.spacing == g.energy.spacing * 2
    assert jm.DynamicConfig.of(pixel_mm=8.0, spacing=2.0).in_pixels().energy.spacing == 0.5  # floored at MIN_SPACING
    others = set(jm.GradientConfig().flat()) - set(LENGTHS) - {"pixel_mm"}
    unchanged = jm.GradientConfig.of(pixel_mm=2.0).in_pixels().flat()
    assert all(unchanged[n] == jm.GradientConfig().flat()[n] for n in others)  # dimensionless: as given
    assert px.in_pixels() == px and jm.DynamicConfig().in_pixels() == jm.DynamicConfig()
    assert min(jm.GradientConfig.of(pixel_mm=10.0).in_pixels().energy.sigmas) == MIN_SIGMA  # floored
    with pytest.raises(ValueError, match="pixel_mm=0"):
        jm.DynamicConfig.of(pixel_mm=0.0)


def test_a_2mm_slice_fits_with_its_pixel_size():
    img, ref, _ = data.load_mni_slice(0, resolution=2)
    init = jm.transform_mask(data.load_mni_slice(3, resolution=2)[1], translation=(1.0, 1.0), angle=np.deg2rad(3.0),
                             scale=0.95)
    mask, mesh, info = jm.segment(img, init, pixel_mm=2.0)
    assert info.pixel_mm == 2.0 and dice(mask, ref) >= 0.85
    assert info.stages[0].sigma == jm.DynamicConfig().energy.sigmas[0] / 2  # the pose grid at sigmas[0] mm, in 2 mm px
