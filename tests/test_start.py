"""The fit's start (jaxmesh.fitting.start): the init's medial axis with the standard thickness, so that starts
drawn too thin, too thick or as a thin arc give the answer of a start drawn right."""

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh.fitting.start import profile_of, standard_profile, with_standard_thickness
from jaxmesh.metrics import dice

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import splits  # noqa: E402


def test_standard_thickness_against_numpy():
    mesh = jm.mesh_from_mask(splits.dev_split(quick=True)[0].template, n_medial=24)
    out = with_standard_thickness(mesh)
    x, y = np.asarray(mesh.x, np.float64), np.asarray(out.x, np.float64)
    med, left, right = (np.asarray(a) for a in (mesh.medial, mesh.left, mesh.right))
    assert np.allclose(y[med], x[med])  # the medial chain is kept
    # independently: arc fractions, normals by central differences, the profile interpolated, scaled by the length
    m = x[med]
    seg = np.hypot(*np.diff(m, axis=0).T)
    length = seg.sum()
    frac = np.concatenate([[0.0], np.cumsum(seg)]) / length
    t = np.gradient(m, axis=0)
    t /= np.hypot(t[:, 0], t[:, 1])[:, None]
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    origin = m.copy()
    origin[0], origin[-1] = (m[0] + m[1]) / 2, (m[-2] + m[-1]) / 2
    s0, l0, r0 = standard_profile()
    assert np.allclose(y[left], origin + (np.interp(frac, s0, l0) * length)[:, None] * n, atol=1e-9)
    assert np.allclose(y[right], origin - (np.interp(frac, s0, r0) * length)[:, None] * n, atol=1e-9)
    assert np.allclose(np.asarray(out.rest), np.asarray(out.lengths()), atol=1e-5)  # at rest
    # the profile of the mesh made is the standard one, at any number of nodes
    _, pl, pr = profile_of(out)
    assert np.allclose(pl, np.interp(frac, s0, l0), atol=1e-9) and np.allclose(pr, np.interp(frac, s0, r0), atol=1e-9)


def test_standard_profile_is_the_bundled_cc_and_scales_with_the_length():
    from jaxmesh.data import load_mni_slice

    s, left, right = standard_profile()
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0) and np.all(np.diff(s) > 0)
    assert 0.06 < np.mean(left + right) < 0.09  # a corpus callosum is about 13x longer than thick
    ref = load_mni_slice(0)[1]
    a = with_standard_thickness(jm.mesh_from_mask(ref, n_medial=30))
    b = with_standard_thickness(jm.transforms.transform_mesh(jm.mesh_from_mask(ref, n_medial=30), scale=1.5,
                                                             center=(100.0, 100.0)))
    assert np.allclose(np.asarray(b.rest), 1.5 * np.asarray(a.rest), rtol=1e-4)


def test_start_thickness_option():
    with pytest.raises(ValueError, match=r"start_thickness='thin' must be 'standard'"):
        jm.DynamicConfig.of(start_thickness="thin")
    case = splits.dev_split(quick=True)[0]
    init = splits.start_mask(case, "near")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, _, std = jm.segment(case.image, init, method="dynamic", pixel_mm=case.pixel_mm, steps=10)
        _, _, own = jm.segment(case.image, init, method="dynamic", pixel_mm=case.pixel_mm, steps=10,
                               start_thickness="init")
    mesh = jm.mesh_from_mask(init, n_medial=30)
    assert np.allclose(np.asarray(own.init_mesh.x), np.asarray(mesh.x))
    assert np.allclose(np.asarray(std.init_mesh.x), np.asarray(with_standard_thickness(mesh).x))


@pytest.mark.slow
@pytest.mark.parametrize("method", ["dynamic", "gradient"])
def test_reasonable_starts_give_the_same_answer(method):
    """Issue 35, part 4, on a dev slice: six reasonable starts, areas within 4 % and Dice >= 0.90 each."""
    case = next(c for c in splits.dev_split() if c.name == "MNI x=3 1mm none")
    areas, dices = {}, {}
    for name, start in splits.spread_starts(case).items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mask, _, _ = jm.segment(case.image, start, method=method, pixel_mm=case.pixel_mm)
        areas[name], dices[name] = float(mask.sum()), dice(mask, case.reference)
    a = np.array(list(areas.values()))
    assert np.ptp(a) / np.median(a) <= 0.04, areas
    assert min(dices.values()) >= 0.90, dices


def test_pose_dynamics_stay_in_their_trust_region():
    """A start 18 mm off in the white matter: the pose dynamics once scaled the mesh 36x (the boundary energy keeps
    falling as a mesh grows over bright tissue); they are reverted to the grid's pose instead."""
    from jaxmesh.fitting.posing import POSE_TRUST

    case = next(c for c in splits.dev_split() if c.name == "MNI x=6 1mm none")
    start = jm.transform_mask(case.template, translation=(-15.0, 10.0))  # a rule blind to the reference
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mask, mesh, info = jm.segment(case.image, start, pixel_mm=case.pixel_mm)
    (dyn,) = [s for s in info.stages if s.name == "pose dynamics"]
    assert dyn.status == "REVERTED to the grid pose: the dynamics left its trust region"
    assert info.pose["scale"] <= max(jm.DynamicConfig().pose.scales) * POSE_TRUST["scale"]
    extent = np.ptp(np.asarray(mesh.x), axis=0)
    assert np.all(extent <= np.asarray(case.image.shape) * 1.5)
