"""The fitting package's public surface: configs (no pre-1.0 aliases), typed records, the one binarisation
rule, and the one similarity transform."""

import dataclasses
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh.fitting.common import pose_search
from jaxmesh.geometry import pose_transform, similarity_fit, transform_points
from jaxmesh.image import binarize
from jaxmesh.metrics import dice


def test_configs_are_composed_of_small_parts_with_one_table_of_flat_names():
    """No config class inherits from another, none has more than 15 fields, and the flat option names
    (jaxmesh.fitting.OPTIONS) reach each part's field."""
    from jaxmesh.fitting import OPTIONS, RelaxConfig

    fitting = jm.fitting
    parts = (fitting.EnergyConfig, fitting.PoseConfig, fitting.DynamicsConfig, fitting.RelaxConfig,
             fitting.EndsConfig, fitting.ModelConfig, fitting.EquilibriumConfig, fitting.OptimConfig)
    for cls in (jm.DynamicConfig, jm.GradientConfig, *parts, fitting.ModelSchedule):
        assert cls.__bases__ == (object,), cls
        assert len(dataclasses.fields(cls)) <= 15, cls
    # both fits share the image energy and pose parts, and are made of parts only (and the pixel size)
    for cls in (jm.DynamicConfig, jm.GradientConfig):
        kinds = {f.name: f.type for f in dataclasses.fields(cls)}
        assert set(kinds) - {"pixel_mm"} <= {"energy", "pose", "dynamics", "relax", "ends", "model", "equilibrium",
                                             "optim"}
    # every flat name lands on its part, and back
    g = jm.GradientConfig()
    for name, (part, field) in OPTIONS.items():
        assert g.flat()[name] == getattr(getattr(g, part), field), name
    a = jm.DynamicConfig.of(relax_ks=0.5, sigmas=(3.0, 1.0), n_medial=20)
    assert a == jm.DynamicConfig(relax=RelaxConfig(ks=0.5), energy=fitting.EnergyConfig(sigmas=(3.0, 1.0)),
                                 model=fitting.ModelConfig(n_medial=20))
    assert a.replace(relax_ks=0.3).relax == jm.DynamicConfig().relax  # the other relax fields kept
    # "equilibrium" is the gradient fit's part and the flat name of its method: both readings work
    g = jm.GradientConfig.of(equilibrium="bptt", bptt_steps=5)
    assert g.equilibrium == fitting.EquilibriumConfig(method="bptt", bptt_steps=5) and g.flat()["equilibrium"] == "bptt"
    assert jm.GradientConfig(equilibrium=g.equilibrium) == g.replace(equilibrium=g.equilibrium)
    with pytest.raises(ValueError, match="equilibrium='euler' is unknown"):
        jm.GradientConfig.of(equilibrium="euler")
    # defaults differ by part, not by subclass: the gradient fit's relaxation softens shear as the others
    assert jm.DynamicConfig().relax.shear_ks == 0.1 and jm.GradientConfig().relax.shear_ks is None
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['lr_pose'\]; see jm.DynamicConfig"):
        jm.DynamicConfig.of(lr_pose=0.1)  # a gradient-fit option on the dynamic fit
    grid = jm.DynamicConfig.of(shift=4.0, shift_step=4.0, angles=(0.0, 5.0), scales=(1.0,)).pose.coarse_grid()
    assert grid.shape == (3 * 3 * 2 * 1, 4)
    np.testing.assert_allclose(grid[:, 2].max(), np.deg2rad(5.0))


def test_pose_grids_list_every_pose_in_nested_loop_order():
    """Coarse and fine grids equal plain nested loops (t_row, t_col, angle, scale; the last varying fastest)."""
    cfg = jm.DynamicConfig.of(shift=8.0, shift_step=4.0, angles=(-5.0, 0.0, 10.0), scales=(0.9, 1.0))
    shifts = [-8.0, -4.0, 0.0, 4.0, 8.0]
    loops = [[r, c, np.pi * a / 180.0, np.log(s)]
             for r in shifts for c in shifts for a in cfg.pose.angles for s in cfg.pose.scales]
    np.testing.assert_allclose(cfg.pose.coarse_grid(), loops, rtol=1e-15, atol=0)
    q = np.array([1.0, -2.0, 0.1, 0.05])
    da, ds = np.pi * 2.5 / 180.0, 0.5 * np.log(1.0 / 0.9)
    steps = [-2.0, -1.0, 0.0, 1.0, 2.0]
    fine = [q + [a, b, c, d] for a in steps for b in steps for c in (-da, 0.0, da) for d in (-ds, 0.0, ds)]
    np.testing.assert_allclose(cfg.pose.fine_grid(q), fine, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("cls, old", [(jm.DynamicConfig, "tol"), (jm.GradientConfig, "tol"),
                                      (jm.GradientConfig, "bound")])
def test_the_pre_1_0_option_names_are_gone(cls, old):
    """This is 0.x: the renamed options (tol, bound) are not aliases any more; an old name is one clear error."""
    with pytest.raises(TypeError, match=old):
        cls(**{old: 0.05})
    with pytest.raises(ValueError, match=rf"unknown .*'{old}'"):
        cls.resolve(None, "segment option", **{old: 0.05})
    assert not hasattr(jm.fitting.ModelSchedule(), "levels") and not hasattr(jm, "shape_model")
    with pytest.raises(TypeError):
        jm.fitting.Stage(name="deform", sigma=2.0, steps=10, status="OK", energy=0.0)["status"]  # attributes only
    with pytest.raises(ValueError, match="mode_bound=-1"):
        jm.DynamicConfig.of(mode_bound=-1.0)


def test_stage_is_typed():
    st = jm.fitting.Stage(name="deform", sigma=2.0, steps=10, status="CONVERGED", energy=-3.0, details=dict(modes=4))
    assert st.name == "deform" and st.details["modes"] == 4 and st.status == "CONVERGED"


def test_one_binarisation_rule():
    a = np.array([[0, 255], [255, 0]], np.uint8)
    np.testing.assert_array_equal(binarize(a), a > 0)
    b16 = np.array([[0, 65535], [0, 0]], np.uint16)  # a two-valued 16-bit mask is binary, no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(binarize(b16), b16 > 0)
    soft = np.array([[0.0, 0.2], [0.7, 1.0]])
    with pytest.warns(UserWarning, match="not binary.*thresholding it at 0.5"):
        np.testing.assert_array_equal(binarize(soft), soft > 0.5)
    with pytest.raises(ValueError, match="NaN"):
        binarize(np.array([[0.0, np.nan], [1.0, 0.0]]))
    inp = soft.copy()
    binarize(inp, 0.1)
    np.testing.assert_array_equal(inp, soft)  # the input is never modified


def test_every_entry_point_binarises_a_probability_map_alike():
    """jm.measure, the metrics, transform_mask and the image terms read a probability map by the one rule:
    as ``binarize`` does (> 0.5, with a warning), not as ``!= 0`` or ``astype(bool)``, which took its faint
    fringe for object."""
    from jaxmesh.image import region_field

    ph = jm.data.cc_phantom(0, vary=False)
    hard = np.asarray(ph.mask, bool)
    from scipy import ndimage as ndi

    prob = np.clip(ndi.gaussian_filter(hard.astype(float), 2.0), 0.0, 1.0)  # a soft map with a wide faint fringe
    prob[prob < 0.02] = 0.0
    rule = prob > 0.5
    assert (prob != 0).sum() > rule.sum() * 1.2  # the two readings differ a lot on this map
    with pytest.warns(UserWarning, match="not binary"):
        got = jm.measure(prob, pixel_mm=1.0)
    assert got.area_mm2 == pytest.approx(jm.measure(rule, pixel_mm=1.0).area_mm2)
    with pytest.warns(UserWarning, match="not binary"):
        assert dice(prob, hard) == dice(rule, hard)
    with pytest.warns(UserWarning, match="not binary"):
        np.testing.assert_array_equal(jm.transform_mask(prob, translation=(1.0, 2.0)),
                                      jm.transform_mask(rule, translation=(1.0, 2.0)))
    with pytest.warns(UserWarning, match="not binary"):
        soft_field = region_field(ph.image, 1.5, prob)
    np.testing.assert_array_equal(np.asarray(soft_field.data), np.asarray(region_field(ph.image, 1.5, rule).data))


@pytest.mark.x64
def test_one_similarity_transform():
    """pose_transform (the fits' q), transform_points and transform_mesh agree; similarity_fit inverts them."""
    rng = np.random.default_rng(0)
    p = jnp.asarray(rng.normal(size=(12, 2)) * 10.0 + 50.0)
    c = jnp.asarray([50.0, 48.0])
    q = jnp.asarray([3.0, -2.0, 0.2, np.log(1.1)])
    a = pose_transform(p, c, q)
    b = transform_points(p, angle=0.2, scale=1.1, translation=(3.0, -2.0), center=c)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    # independent numpy formula: c + t + s R (p - c) with R = [[cos, -sin], [sin, cos]] on (row, col)
    ca, sa = np.cos(0.2), np.sin(0.2)
    d = np.asarray(p) - np.asarray(c)
    ref = np.asarray(c) + np.array([3.0, -2.0]) + 1.1 * np.stack([ca * d[:, 0] - sa * d[:, 1],
                                                                   sa * d[:, 0] + ca * d[:, 1]], axis=1)
    np.testing.assert_allclose(np.asarray(a), ref, rtol=1e-12)
    s, rot, t, angle = similarity_fit(np.asarray(p), np.asarray(a))
    np.testing.assert_allclose([s, angle], [1.1, 0.2], rtol=1e-9)


def test_transform_mask_matches_transform_points():
    m = np.zeros((40, 60), bool)
    m[15:25, 10:40] = True
    out = jm.transform_mask(m, angle=np.pi / 2, center=(19.5, 24.5))
    rr, cc = np.nonzero(out)
    # a quarter turn about the centre swaps the extents: 10 rows x 30 cols -> 30 rows x 10 cols
    assert rr.max() - rr.min() + 1 == 30 and cc.max() - cc.min() + 1 == 10


def test_pose_search_refines_the_grid(small_ribbon):
    """The fine grid never ends above the coarse grid's best energy (it contains the coarse pose)."""
    from jaxmesh.fitting.common import FieldCache

    img = np.zeros((100, 100))
    img[np.asarray(jm.rasterize(small_ribbon, (100, 100)))] = 1.0
    mask = jm.transform_mask(img > 0, translation=(3.0, 2.0))
    cfg = jm.DynamicConfig.of(shift=4.0, angles=(0.0,), scales=(1.0,), k_reg=0.0)
    fields = FieldCache(cfg, img, mask, small_ribbon.x.dtype)
    c0 = jnp.mean(small_ribbon.x, axis=0)
    coarse = pose_search(fields, cfg, small_ribbon, c0, [1.0], per_edge=2, refine=False)
    fine = pose_search(fields, cfg, small_ribbon, c0, [1.0], per_edge=2, refine=True)
    assert fine.energy <= coarse.energy + 1e-12 and fine.evaluated > coarse.evaluated


def test_pose_search_coarse_grid_at_grid_sigma_fine_grid_at_sigmas0(small_ribbon, monkeypatch):
    """The coarse grid reads the fields at ``grid_sigma``; the fine grid, the result's term and its energy are at
    ``sigmas[0]``; ``grid_sigma=None`` runs the coarse grid at ``sigmas[0]`` too."""
    from jaxmesh.fitting import common
    from jaxmesh.fitting.common import FieldCache, boundary_energy

    img = np.zeros((100, 100))
    img[np.asarray(jm.rasterize(small_ribbon, (100, 100)))] = 1.0
    mask = jm.transform_mask(img > 0, translation=(3.0, 2.0))
    c0 = jnp.mean(small_ribbon.x, axis=0)
    seen = []
    orig = common.grid_search

    def spy(fields, sigma, *a, **k):
        seen.append(sigma)
        return orig(fields, sigma, *a, **k)

    monkeypatch.setattr(common, "grid_search", spy)
    for grid_sigma, coarse_sigma in ((4.0, 4.0), (None, 3.0)):
        cfg = jm.DynamicConfig.of(shift=4.0, angles=(0.0,), scales=(1.0,), k_reg=0.0, sigmas=(3.0, 1.0),
                               grid_sigma=grid_sigma)
        fields = FieldCache(cfg, img, mask, small_ribbon.x.dtype)
        res = pose_search(fields, cfg, small_ribbon, c0, [1.0], per_edge=2, refine=True)
        assert seen.pop() == coarse_sigma == cfg.coarse_grid_sigma
        at3 = fields.terms(3.0, small_ribbon, polarity=1.0, per_edge=2)
        posed = pose_transform(small_ribbon.x, c0, jnp.asarray(res.pose, small_ribbon.x.dtype))
        assert abs(float(boundary_energy(at3, posed)) - res.energy) <= 1e-5 * abs(res.energy)
        assert ("intensity", 4.0) in fields._cache if grid_sigma else ("intensity", 4.0) not in fields._cache


def test_grid_sigma_is_converted_with_pixel_mm_and_checked():
    cfg = jm.DynamicConfig.of(pixel_mm=2.0).in_pixels()
    assert cfg.pose.grid_sigma == 2.0 and cfg.energy.sigmas == (1.75, 1.0, 1.0)
    assert jm.GradientConfig.of(pixel_mm=2.0).in_pixels().energy.sigmas == (1.75, 1.0, 1.0)  # (3.5, 2, 1) at 1 mm
    assert jm.DynamicConfig.of(pixel_mm=8.0).in_pixels().pose.grid_sigma == 1.0  # at least MIN_SIGMA
    assert jm.DynamicConfig.of(grid_sigma=None, pixel_mm=2.0).in_pixels().pose.grid_sigma is None
    for bad in (0.0, -1.0, float("nan"), "4"):
        with pytest.raises(ValueError, match="grid_sigma=.* must be a positive px value"):
            jm.DynamicConfig.of(grid_sigma=bad)


def test_field_cache_shares_one_smoothing_and_equals_the_public_fields(small_ribbon):
    """The cache smooths the normalised image once per sigma for the intensity and region fields; both equal
    ``intensity_field`` / ``region_field`` of the image exactly."""
    from jaxmesh.fitting.common import FieldCache
    from jaxmesh.image import intensity_field, region_field

    rng = np.random.default_rng(0)
    img = rng.normal(0.0, 0.1, (64, 80))
    img[np.asarray(jm.rasterize(small_ribbon, (64, 80)))] += 1.0
    mask = jm.transform_mask(img > 0.5, translation=(2.0, 1.0))
    fields = FieldCache(jm.DynamicConfig(), img, mask, np.float32)
    for sigma in (1.0, 2.5):
        got, want = fields.get("intensity", sigma), intensity_field(img, sigma, dtype=np.float32)
        np.testing.assert_array_equal(np.asarray(got.data), np.asarray(want.data))
        assert got.scale == want.scale
        got, want = fields.get("region", sigma), region_field(img, sigma, mask, dtype=np.float32)
        np.testing.assert_array_equal(np.asarray(got.data), np.asarray(want.data))
        assert got.scale == want.scale
    assert fields.smoothed(1.0) is fields.smoothed(1.0)
    assert sorted(k for k in fields._cache if isinstance(k, tuple) and k[0] == "smoothed") == [
        ("smoothed", 1.0), ("smoothed", 2.5)]


@pytest.mark.parametrize("anterior, start", [(None, "standard"), ("right", "standard"), ("right", "init")])
def test_the_meshing_fallback_is_recorded_in_the_fits_info(anterior, start):
    """An init with no elongated part (a square) is meshed along its principal axis: jm.segment warns, and
    says so in info.meshing_fallback and info.warnings, whether it meshed the init itself (to infer the
    anterior side, or for the standard-thickness start) or the fit did (the init's own thickness, anterior
    given); an elongated init records nothing."""
    rr, cc = np.mgrid[:128, :160]
    image = np.where(((rr - 64) / 16.0) ** 2 + ((cc - 80) / 50.0) ** 2 <= 1, 1.0, 0.0)
    square = (np.abs(rr - 64) <= 24) & (np.abs(cc - 80) <= 24)
    with pytest.warns(UserWarning, match="no elongated part"):
        _, _, info = jm.segment(image, square, anterior=anterior, n_medial=12, steps=20, start_thickness=start)
    assert info.meshing_fallback and jm.meshing.FALLBACK_WARNING in info.warnings
    ellipse = ((rr - 64) / 12.0) ** 2 + ((cc - 80) / 46.0) ** 2 <= 1
    _, _, info = jm.segment(image, ellipse, anterior=anterior, n_medial=12, steps=20, start_thickness=start)
    assert not info.meshing_fallback and jm.meshing.FALLBACK_WARNING not in info.warnings


def test_the_presets_are_one_table():
    """--preset, segment_volume(preset=) and GradientConfig.fast()/with_operators() all read PRESETS."""
    from jaxmesh.cli import _preset, build_parser
    from jaxmesh.fitting import PRESETS, preset_config
    from jaxmesh.volume.pipeline import _preset_config

    for name, options in PRESETS.items():
        cfg = preset_config(name)
        assert all(cfg.flat()[k] == v for k, v in options.items())
        assert _preset(name) == cfg == _preset_config("gradient", name)
    assert jm.GradientConfig.fast() == preset_config("fast") and preset_config("default") == jm.GradientConfig()
    assert jm.GradientConfig.with_operators(energy_rtol=1e-2).optim.energy_rtol == 1e-2
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for cmd in ("segment", "batch", "cc"):
        preset = next(a for a in sub.choices[cmd]._actions if a.dest == "preset")
        assert tuple(preset.choices) == tuple(PRESETS), cmd
    with pytest.raises(ValueError, match="preset='slow' is unknown"):
        preset_config("slow")


def test_energy_choices_have_a_documented_tie_tolerance():
    """Every choice between candidates compares energies with ENERGY_RTOL: a near-tie keeps the incumbent."""
    from jaxmesh.fitting.common import ENERGY_RTOL, lower

    def plain(a, b):  # the rule, written out: lower by more than ENERGY_RTOL of the larger size (or of 1)
        return a < b - ENERGY_RTOL * max(abs(a), abs(b), 1.0)

    for a, b in ((-1000.0, -1000.005), (-1000.02, -1000.0), (0.0, 1e-6), (-1.0, 0.0), (5.0, 5.0), (-3e4, -2.9999e4)):
        assert lower(a, b) == plain(a, b), (a, b)
    assert not lower(-1000.0 * (1 + 0.5 * ENERGY_RTOL), -1000.0)  # float32 rounding of a sum is a tie
    assert lower(-1000.0 * (1 + 2 * ENERGY_RTOL), -1000.0)
