"""The pose grid's axial stretches of the starting mesh (``PoseConfig.stretches``,
:func:`jaxmesh.fitting.posing.stretched`): a short template fitted to a long object."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh.fitting.fields import FieldCache
from jaxmesh.fitting.posing import AXIAL_KINDS, find_pose, stretched
from jaxmesh.metrics import dice

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64


def _medial_length(x, medial):
    med = np.asarray(x, np.float64)[np.asarray(medial)]
    return float(np.sum(np.linalg.norm(np.diff(med, axis=0), axis=1)))


def _half_widths(x, mesh):
    x = np.asarray(x, np.float64)
    med, left, right = (x[np.asarray(idx)] for idx in (mesh.medial, mesh.left, mesh.right))
    return np.linalg.norm(left - med, axis=1), np.linalg.norm(right - med, axis=1)


def test_stretch_lengthens_the_axis_keeps_the_thickness_and_is_at_rest():
    mesh = jm.ribbon(n_medial=12, length=60.0, width=12.0, dtype="float64")
    out = stretched(mesh, 1.3)
    # the axis grows by about the factor; the shear springs, not actuated, resist it and thin the mesh a little
    ratio = _medial_length(out.x, out.medial) / _medial_length(mesh.x, mesh.medial)
    assert 1.2 <= ratio <= 1.3
    for before, after in zip(_half_widths(mesh.x, mesh), _half_widths(out.x, out)):
        assert np.all(after < before) and np.all(after > 0.85 * before)
    # at rest in its new shape: rest lengths are its lengths (plain numpy), velocities zero
    x = np.asarray(out.x)
    s = np.asarray(out.springs)
    np.testing.assert_allclose(np.asarray(out.rest), np.linalg.norm(x[s[:, 1]] - x[s[:, 0]], axis=1), rtol=1e-9)
    assert float(jnp.max(jnp.abs(out.v))) == 0.0
    # only the axial springs were actuated: the others' rest lengths moved far less than the factor
    kind = np.asarray(mesh.kind)
    axial = np.isin(kind, np.asarray(AXIAL_KINDS, np.int32))
    change = np.asarray(out.rest) / np.asarray(mesh.rest)
    assert np.median(change[axial]) > 1.2 and np.all(np.abs(change[~axial] - 1.0) < 0.15)
    assert stretched(mesh, 1.0) is mesh


def _short():
    """A 60 x 14 px ribbon in the middle of a 90 x 140 image."""
    mesh = jm.ribbon(n_medial=12, length=60.0, width=14.0, dtype="float64")
    shift = np.array([45.0, 70.0]) - np.asarray(mesh.x).mean(axis=0)
    return jm.transforms.transform_mesh(mesh, translation=tuple(shift))


def _long_object(short):
    """A bright object 1.3x as long as ``short`` and as thick, and ``short``'s mask as the init."""
    long = stretched(short, 1.3)
    shape = (90, 140)
    img = np.full(shape, 0.2)
    ref = np.asarray(jm.rasterize(long, shape))
    img[ref] = 0.8
    img += np.random.default_rng(0).normal(0.0, 0.02, shape)
    assert 0 < ref.sum() < ref.size and ref[[0, -1]].sum() + ref[:, [0, -1]].sum() == 0  # inside the frame
    return img, ref, np.asarray(jm.rasterize(short, shape))


def test_the_pose_grid_keeps_the_stretch_of_lowest_energy():
    short = _short()
    img, ref, init = _long_object(short)
    cfg = jm.DynamicConfig.of(shift=4.0, angles=(0.0,), scales=(1.0, 1.1)).in_pixels()
    fields = FieldCache(cfg, img, init, short.x.dtype)
    c0 = jnp.mean(short.x, axis=0)
    out = {st: find_pose(fields, cfg, short, c0, [1.0], per_edge=2, stretches=st) for st in ((1.0,), (1.0, 1.3))}
    _, _, _, stages_one, mesh_one, c_one = out[(1.0,)]
    _, _, _, stages_two, mesh_two, c_two = out[(1.0, 1.3)]
    assert mesh_one is short and stages_one[0].details["stretch"] == 1.0
    grid = stages_two[0].details
    assert grid["stretch"] == 1.3 and [f for f, _ in grid["stretch_energies"]] == [1.0, 1.3]
    assert grid["stretch_energies"][1][1] < grid["stretch_energies"][0][1]  # the long object prefers 1.3
    assert stages_two[0].energy < stages_one[0].energy and mesh_two is not short
    assert _medial_length(mesh_two.x, mesh_two.medial) > 1.2 * _medial_length(short.x, short.medial)
    # the pose centre is the stretched mesh's own centroid
    np.testing.assert_allclose(np.asarray(c_two), np.asarray(mesh_two.x).mean(axis=0), atol=1e-9)


def test_a_fit_of_a_long_object_gains_from_the_stretch():
    short = _short()
    img, ref, init = _long_object(short)
    d = {}
    for st in ((1.0,), (1.0, 1.3)):
        m, _, info = jm.segment(img, init, init_mesh=short, stretches=st, anterior="right")
        d[st] = dice(m, ref)
        assert info.stages[0].details["stretch"] == max(st)
    assert d[(1.0, 1.3)] > d[(1.0,)] + 0.01 and d[(1.0, 1.3)] > 0.9


def test_fits_with_a_model_and_the_fast_preset_do_not_stretch():
    assert jm.GradientConfig.fast().pose.stretches == (1.0,)
    assert jm.DynamicConfig().pose.stretches == (1.0, 1.3) == jm.GradientConfig().pose.stretches


@pytest.mark.parametrize("bad", [(), (0.0,), (1.0, -1.3), (float("nan"),), ("a",), 1.3, None])
def test_bad_stretches_are_a_one_line_error(bad):
    with pytest.raises(ValueError, match=r"stretches=.* must be a non-empty tuple of factors > 0") as e:
        jm.DynamicConfig.of(stretches=bad)
    assert "\n" not in str(e.value)
