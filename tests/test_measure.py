"""Corpus callosum morphometry (jm.measure, jaxmesh.morphometry): exact shapes, invariances, files, commands.

The exact shapes are drawn at 4 px/mm (pixel_mm = 0.25), so that a binary mask's staircase stays well inside the
tolerances, and compared in mm.
"""

import csv
import json
import re
import warnings

import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh.cli import main
from jaxmesh.morphometry import SCALAR_COLUMNS, SCHEMES, THICKNESS_COLUMNS, measure

PX = 0.25  # mm per pixel: 4 px/mm
R1, R2, SPAN = 14.0, 20.0, 150.0  # bent stadium: inner and outer radii (mm) and the span of its arc (degrees)


def stadium(r1=R1, r2=R2, span=SPAN, px=PX, pad=2.0):
    """A bent stadium: the annular sector r1 <= rho <= r2 over ``span`` degrees centred on superior, capped at
    both ends by half-discs of radius (r2 - r1) / 2 (round ends like a corpus callosum's). Pixel centres inside;
    returns the mask and the (row, col) pixel position of the centre of curvature."""
    rm, w = 0.5 * (r1 + r2), 0.5 * (r2 - r1)
    half = np.deg2rad(span / 2)
    x_ext = rm * np.sin(half) + w
    y_lo = min(rm * np.cos(half) - w, r1 * np.cos(half))
    h = int(np.ceil((r2 - y_lo + 2 * pad) / px))
    wid = int(np.ceil((2 * x_ext + 2 * pad) / px))
    c0 = np.array([(r2 + pad) / px, (wid - 1) / 2])
    rr, cc = np.mgrid[:h, :wid].astype(float)
    y, x = (c0[0] - rr) * px, (cc - c0[1]) * px
    rho, th = np.hypot(x, y), np.arctan2(x, y)  # th: angle from superior
    inside = (rho >= r1) & (rho <= r2) & (np.abs(th) <= half)
    for sgn in (-1.0, 1.0):
        ex, ey = sgn * rm * np.sin(half), rm * np.cos(half)
        inside |= np.hypot(x - ex, y - ey) <= w
    return inside, c0


def stadium_truth(r1=R1, r2=R2, span=SPAN):
    """Area, perimeter and extent along x of :func:`stadium`'s shape (exact)."""
    s, w = np.deg2rad(span), 0.5 * (r2 - r1)
    area = 0.5 * s * (r2**2 - r1**2) + np.pi * w**2
    perimeter = s * (r1 + r2) + 2 * np.pi * w
    extent = 2 * (0.5 * (r1 + r2) * np.sin(s / 2) + w)
    return area, perimeter, extent


def bar(length_px=160, width_px=24, shape=(100, 220)):
    rr, cc = np.mgrid[: shape[0], : shape[1]]
    r0, c0 = (shape[0] - width_px) // 2, (shape[1] - length_px) // 2
    return (rr >= r0) & (rr < r0 + width_px) & (cc >= c0) & (cc < c0 + length_px)


def taper(w_ant=32.0, w_post=16.0, c0=30, c1=190, shape=(100, 220)):
    """A bar whose width (px) runs linearly from w_post at col c0 (posterior) to w_ant at col c1 (anterior)."""
    rr, cc = np.mgrid[: shape[0], : shape[1]]
    w = w_post + (w_ant - w_post) * (cc - c0) / (c1 - c0)
    return (cc >= c0) & (cc <= c1) & (np.abs(rr - (shape[0] - 1) / 2) <= w / 2)


def moved(mesh, angle_deg, shift=(0.0, 0.0)):
    """The mesh rotated by ``angle_deg`` about its mean node (counterclockwise as displayed) and shifted (px)."""
    import dataclasses

    import jax.numpy as jnp

    x = np.asarray(mesh.x, np.float64)
    c = x.mean(axis=0)
    a = np.deg2rad(angle_deg)
    r, q = x[:, 0] - c[0], x[:, 1] - c[1]
    out = np.stack([r * np.cos(a) - q * np.sin(a), q * np.cos(a) + r * np.sin(a)], axis=1) + c + np.asarray(shift)
    return dataclasses.replace(mesh, x=jnp.asarray(out, mesh.x.dtype))


@pytest.fixture(scope="module")
def stadium_mask():
    return stadium()


@pytest.fixture(scope="module")
def mni():
    from jaxmesh.data import load_mni_slice

    return load_mni_slice(0)


def smoothed_radius(r):
    """A circle's radius after the shape outline's Gaussian smoothing (curve shortening to second order)."""
    from jaxmesh.morphometry import SHAPE_SIGMA_MM

    return r - SHAPE_SIGMA_MM**2 / (2 * r)


# ---------------------------------------------------------------------------------------------
# exact shapes
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["laplace", "medial"])
def test_bent_stadium(stadium_mask, method):
    mask, centre = stadium_mask
    m = measure(mask, pixel_mm=PX, thickness=method)
    area, perimeter, extent = stadium_truth()
    assert m.area_mm2 == pytest.approx(area, rel=0.005)
    assert m.perimeter_mm == pytest.approx(perimeter, rel=0.01)  # the staircase is smoothed away
    assert m.circularity == pytest.approx(4 * np.pi * m.area_mm2 / m.perimeter_mm**2)
    assert m.straight_length_mm == pytest.approx(extent, abs=2 * PX)
    # the frame: symmetric about the vertical, so its axis is the image's anterior direction, A and P mirror images
    assert m.frame.angle_deg == pytest.approx(0.0, abs=0.05)
    a, p = m.geometry.ends
    assert a[1] - centre[1] == pytest.approx(centre[1] - p[1], abs=0.5) and a[0] == pytest.approx(p[0], abs=2.0)
    # in an annulus u = log(r / r1) / log(r2 / r1): radial streamlines and chords of length r2 - r1, and the
    # midline u = 1/2 on the circle of radius sqrt(r1 r2) (of the smoothed shape outline's radii)
    r1, r2 = smoothed_radius(R1), smoothed_radius(R2)
    pos = (np.arange(100) + 0.5) / 100
    mid = (pos >= 0.2) & (pos <= 0.8)
    assert np.all(np.abs(m.thickness_mm[mid] - (r2 - r1)) <= 0.05), m.thickness_mm[mid]
    ax = m.geometry.axis
    rho = np.hypot(ax[:, 0] - centre[0], ax[:, 1] - centre[1]) * PX
    n = len(ax)
    dev = np.abs(rho[n // 4 : 3 * n // 4] - np.sqrt(r1 * r2))
    assert np.median(dev) <= 0.03 and dev.max() <= 0.1  # 0.1 mm: less than half a pixel of the mask's staircase
    # the length is the midline's; the bending angle the angle at its midpoint (the top, by symmetry)
    assert m.length_mm == pytest.approx(np.sum(np.linalg.norm(np.diff(ax, axis=0), axis=1)) * PX, rel=1e-9)
    s_ax = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ax, axis=0), axis=1))])
    top = np.array([np.interp(0.5 * s_ax[-1], s_ax, ax[:, j]) for j in (0, 1)])
    assert top[1] == pytest.approx(centre[1], abs=0.5)  # the midline's midpoint is the top of the arch
    v1, v2 = top - a, p - top
    want = np.degrees(np.arccos(v1 @ v2 / np.linalg.norm(v1) / np.linalg.norm(v2)))
    assert m.bending_angle_deg == pytest.approx(want, abs=1e-6)
    assert m.thickness_max_pos < 0.15 or m.thickness_max_pos > 0.85 or np.ptp(m.thickness_mm[mid]) < 0.1
    assert m.flags == ()


def test_straight_bar_subdivisions():
    m = measure(bar(), pixel_mm=PX)
    want = {"witelson": [1 / 3, 1 / 6, 1 / 6, 2 / 15, 1 / 5], "hofer_frahm": [1 / 6, 1 / 3, 1 / 6, 1 / 12, 1 / 4],
            "equal_axis": [0.2] * 5}
    for scheme, fractions in want.items():
        got = m.subdivisions[scheme] / m.area_mm2
        assert np.all(np.abs(got - fractions) <= 0.01), (scheme, got)
    for scheme in SCHEMES:
        assert m.subdivisions[scheme].sum() == pytest.approx(m.area_mm2, rel=1e-9)
    assert m.straight_length_mm == pytest.approx(160 * PX, abs=PX)
    assert m.length_mm == pytest.approx(160 * PX, abs=2 * PX)  # the shape outline rounds the square ends a little
    pos = (np.arange(100) + 0.5) / 100
    assert np.allclose(m.thickness_mm[(pos >= 0.2) & (pos <= 0.8)], 24 * PX, atol=0.01)
    assert np.allclose(m.thickness_mm[(pos >= 0.1) & (pos <= 0.9)], 24 * PX, atol=0.05)  # the ends' corners
    assert m.curvature_deg_per_mm == pytest.approx(0.0, abs=0.05)
    assert m.bending_angle_deg == pytest.approx(0.0, abs=0.1)


@pytest.mark.parametrize("method", ["laplace", "medial"])
def test_linear_taper_profile(method):
    m = measure(taper(), pixel_mm=PX, thickness=method)
    pos = (np.arange(100) + 0.5) / 100
    mid = (pos >= 0.1) & (pos <= 0.9)
    s = pos[mid] * m.length_mm
    slope = np.polyfit(s, m.thickness_mm[mid], 1)[0]
    want = -(32 - 16) * PX / ((190 - 30) * PX)  # anterior 8 mm -> posterior 4 mm over 40 mm
    assert slope == pytest.approx(want, rel=0.05)
    assert m.thickness_max_pos < 0.2 and m.thickness_min_pos > 0.8  # thickest anterior


def test_curvature_and_bending_of_a_circular_arc():
    from jaxmesh.morphometry.midline import bending_angle, curvature

    r, span = 30.0, np.deg2rad(120.0)
    t = np.linspace(-span / 2, span / 2, 2001)
    arc = np.stack([r * np.sin(t), r * np.cos(t)], axis=1)[::-1]  # from +x to -x over the top
    assert np.degrees(curvature(arc)) == pytest.approx(np.degrees(1 / r), rel=1e-4)
    assert np.degrees(bending_angle(arc)) == pytest.approx(np.degrees(span / 2), rel=1e-4)
    line = np.stack([np.linspace(40, -40, 50), np.zeros(50)], axis=1)
    assert curvature(line) == pytest.approx(0.0, abs=1e-12) and bending_angle(line) == pytest.approx(0.0, abs=1e-7)
    # more than half a turn is counted as such (a spiral-like curl)
    t = np.linspace(0, 1.6 * np.pi, 4001)
    curl = np.stack([20 * np.cos(t), 20 * np.sin(t)], axis=1)
    assert np.degrees(curvature(curl)) == pytest.approx(np.degrees(1 / 20), rel=1e-3)


def test_anatomical_frame_against_numpy():
    from jaxmesh.morphometry import anatomical_frame

    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    for _ in range(5):
        ang, c = rng.uniform(-1.2, 1.2), rng.uniform(-50, 50, 2)
        e = np.stack([30 * np.cos(t), 9 * np.sin(t)], axis=1)
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        pts = e @ rot.T + c
        f = anatomical_frame(pts)
        # independent: the second moment of area of the polygon by triangle fans, in plain numpy
        q = np.roll(pts, -1, axis=0)
        cr = pts[:, 0] * q[:, 1] - q[:, 0] * pts[:, 1]
        area = 0.5 * cr.sum()
        cen = np.array([((pts[:, 0] + q[:, 0]) * cr).sum(), ((pts[:, 1] + q[:, 1]) * cr).sum()]) / (6 * area)
        assert np.allclose(f.centre, cen, atol=1e-9)
        assert abs(f.angle_deg - np.degrees(ang)) < 1e-6
        assert np.allclose(f.from_frame(f.to_frame(pts)), pts, atol=1e-9)
    with pytest.raises(ValueError, match=r"the outline is not elongated \(principal axes ratio 1.0"):
        anatomical_frame(np.stack([10 * np.cos(t), 10 * np.sin(t)], axis=1))


@pytest.mark.x64  # exact invariance, at float64 precision (float32 agreement: tests/test_float32.py)
def test_a_rigid_motion_changes_no_measure(mni):
    mesh = jm.mesh_from_mask(mni[1], n_medial=30)
    a = measure(mesh, pixel_mm=1.0)
    for angle, shift in ((25.0, (3.0, -7.0)), (-40.0, (-5.5, 12.25)), (80.0, (0.0, 0.0))):
        b = measure(moved(mesh, angle, shift), pixel_mm=1.0)
        ra, rb = a.csv_row(), b.csv_row()
        for k in ra:
            assert rb[k] == pytest.approx(ra[k], rel=1e-6, abs=1e-6), (angle, k)
        assert np.allclose(b.thickness_mm, a.thickness_mm, rtol=1e-6, atol=1e-6)
        assert b.frame.angle_deg == pytest.approx(a.frame.angle_deg + angle, abs=1e-6)


def test_a_mask_measured_in_any_pose_gives_the_same_numbers(mni):
    """The same object drawn at another in-plane angle and pixel size: the pixelisation moves the numbers only."""
    from skimage.transform import rescale, rotate

    ref = np.pad(mni[1], 20)
    a = measure(ref, pixel_mm=1.0)
    for angle, zoom in ((20.0, 1.0), (-15.0, 2.0)):
        img = rescale(rotate(ref.astype(float), angle, order=1), zoom, order=1) >= 0.5
        b = measure(img, pixel_mm=1.0 / zoom)
        for k in ("area_mm2", "perimeter_mm", "length_mm", "straight_length_mm", "thickness_mean_mm"):
            assert getattr(b, k) == pytest.approx(getattr(a, k), rel=0.02), (angle, k)
        for k in ("thickness_max_mm", "thickness_min_mm"):
            assert getattr(b, k) == pytest.approx(getattr(a, k), rel=0.06), (angle, k)
        assert b.bending_angle_deg == pytest.approx(a.bending_angle_deg, abs=3.0)
        for s in ("witelson", "hofer_frahm"):
            assert np.allclose(b.subdivisions[s], a.subdivisions[s], rtol=0.06), (angle, s)
        assert np.corrcoef(a.thickness_mm, b.thickness_mm)[0, 1] > 0.97


def test_streamlines_stay_inside_a_curled_end(mni):
    """The genu's rostrum curls back under it: no thickness is a chord across the curl."""
    from jaxmesh.morphometry.geometry import points_in_polygon

    m = measure(mni[1], pixel_mm=1.0)
    o = m.geometry.shape_outline
    for line in m.geometry.streamlines:
        inner = line[1:-1]
        assert np.all(points_in_polygon(inner, o)), "a streamline left the outline"
    assert m.thickness_max_mm < 20.0 and m.flags == ()
    # the profile starts at the genu's front (the anterior end) and ends at the splenium's back
    a, p = m.geometry.ends
    assert a[1] > p[1] and np.allclose(m.geometry.axis[0], a) and np.allclose(m.geometry.axis[-1], p)


def test_an_outline_far_too_big_is_measured_on_a_wider_grid():
    """A fit gone astray (60 x 15 cm) still measures: the Laplace grid widens to at most MAX_GRID_NODES nodes."""
    from jaxmesh.morphometry.thickness import MAX_GRID_NODES

    mesh = jm.ribbon(n_medial=21, length=600.0, width=150.0, center=(100.0, 350.0))
    m = measure(mesh, pixel_mm=1.0)
    pos = (np.arange(100) + 0.5) / 100
    assert np.allclose(m.thickness_mm[(pos >= 0.2) & (pos <= 0.8)], 150.0, rtol=0.01)
    assert m.straight_length_mm == pytest.approx(600.0) and len(m.flags) == 1
    assert (600 + 2) * (150 + 2) / 0.25**2 > MAX_GRID_NODES  # so the default 0.25 mm grid was widened


def test_implausible_thickness_is_flagged():
    m = measure(bar(200, 100, shape=(130, 240)), pixel_mm=0.25)  # 50 x 25 mm: no corpus callosum is that thick
    assert len(m.flags) == 1 and re.match(r"thickness \d\d\.\d mm at \d+% of the length exceeds 20 mm", m.flags[0])
    assert m.to_dict()["measure_flags"] == list(m.flags)


def test_flip_and_anterior_leave_every_number_unchanged(mni):
    ref = mni[1]
    a = measure(ref, pixel_mm=1.0)
    b = measure(np.fliplr(ref), pixel_mm=1.0, anterior="left")
    da, db = a.to_dict(), b.to_dict()
    assert db.pop("anterior") == "left" and da.pop("anterior") == "right"
    fa, fb = da.pop("frame"), db.pop("frame")
    assert da == db
    w = ref.shape[1]  # the geometry maps back to the mirrored image
    assert fb["anterior_end_px"] == pytest.approx([fa["anterior_end_px"][0], w - 1 - fa["anterior_end_px"][1]])
    assert np.allclose(b.geometry.axis[:, 1], w - 1 - a.geometry.axis[:, 1])
    assert np.array_equal(b.geometry.labels["witelson"], np.fliplr(a.geometry.labels["witelson"]))
    # a mirrored mesh with the mirrored anterior: the same numbers (to rounding)
    mesh = jm.mesh_from_mask(ref, n_medial=30)
    x = np.asarray(mesh.x)
    mirrored = jm.templates.from_medial(*(np.stack([x[i][:, 0], w - 1 - x[i][:, 1]], 1) for i in
                                (np.asarray(mesh.medial), np.asarray(mesh.right), np.asarray(mesh.left))))
    ma, mb = measure(mesh, pixel_mm=1.0).csv_row(), measure(mirrored, pixel_mm=1.0, anterior="left").csv_row()
    for k, v in ma.items():
        assert mb[k] == pytest.approx(v, rel=1e-6, abs=1e-6), k


def test_anterior_left_reverses_the_profile(mni):
    ref = mni[1]
    a = measure(ref, pixel_mm=1.0)
    b = measure(np.fliplr(ref), pixel_mm=1.0)  # mirrored image, anterior wrongly taken as right
    assert b.geometry.axis[0, 1] > b.geometry.axis[-1, 1]  # the anterior end is the right-hand one
    # the splenium (thick) is now first: the profile is roughly reversed
    assert np.corrcoef(a.thickness_mm, b.thickness_mm[::-1])[0, 1] > np.corrcoef(a.thickness_mm, b.thickness_mm)[0, 1]


def test_anisotropic_pixels():
    # 160 x 12 pixels of 0.5 mm (rows) x 0.25 mm (cols): a 40 x 6 mm bar
    m = measure(bar(160, 12, shape=(60, 220)), pixel_mm=(0.5, 0.25))
    assert m.straight_length_mm == pytest.approx(40.0, abs=0.25)
    assert m.area_mm2 == pytest.approx(240.0, rel=0.015)
    assert m.thickness_mm[50] == pytest.approx(6.0, abs=0.25)
    assert m.to_dict()["pixel_mm"] == [0.5, 0.25]


def two_bars():
    return np.roll(bar(60, 20), -50, axis=1) | np.roll(bar(60, 20), 50, axis=1)


def test_two_components_is_an_error():
    two = two_bars()
    with pytest.raises(ValueError, match=r"2 connected components \(1200, 1200 px\); measure one object"):
        measure(two, pixel_mm=PX)


def test_holes_are_filled_with_a_warning():
    solid = bar()
    holed = solid.copy()
    holed[48:52, 100:104] = False
    with pytest.warns(UserWarning, match=r"1 hole\(s\) \(16 px\); they are filled"):
        m = measure(holed, pixel_mm=PX)
    assert m.holes_filled_px == 16
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ref = measure(solid, pixel_mm=PX)
    assert ref.holes_filled_px == 0
    assert m.to_dict() == ref.to_dict()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(pixel_mm=0.0), r"pixel_mm=0.0 must be a positive number of mm"),
        (dict(pixel_mm=(1.0, -1.0)), r"pixel_mm=\(1.0, -1.0\) must be a positive"),
        (dict(pixel_mm="a"), r"pixel_mm='a' must be a positive"),
        (dict(pixel_mm=1.0, anterior="up"), r"anterior='up' must be 'right' \(toward \+col\) or 'left'"),
        (dict(pixel_mm=1.0, thickness="mean"), r"thickness='mean' is unknown; choose one of"),
        (dict(pixel_mm=1.0, laplace_step_mm=0), r"laplace_step_mm=0 must be a positive number of mm"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        measure(bar(), **kwargs)


@pytest.mark.parametrize(
    "mask, match",
    [
        (np.zeros((20, 20), bool), r"the mask is empty"),
        (np.ones((2, 20, 20), bool), r"the mask has shape \(2, 20, 20\); pass one 2D"),
        (np.full((20, 20), np.nan), r"the mask contains NaN or inf"),
        (np.array([["a"]]), r"the mask has dtype <U1"),
    ],
)
def test_bad_masks(mask, match):
    with pytest.raises(ValueError, match=match):
        measure(mask, pixel_mm=1.0)


def test_folded_mesh_is_measured_by_its_mask():
    mesh = jm.ribbon(n_medial=11, length=100.0, width=20.0, center=(50.0, 80.0))
    x = np.asarray(mesh.x).copy()
    left, right = np.asarray(mesh.left), np.asarray(mesh.right)
    x[left[5]], x[right[5]] = x[right[5]].copy(), x[left[5]].copy()  # the outline crosses itself
    import dataclasses

    import jax.numpy as jnp

    folded = dataclasses.replace(mesh, x=jnp.asarray(x, mesh.x.dtype))
    with pytest.warns(UserWarning, match=r"the mesh's outline crosses itself \(boundary edges .*\); it folds.*"
                      r"measuring its rasterized mask instead"):
        m = measure(folded, pixel_mm=1.0, shape=(100, 160))
    assert m.measured_on == "mask of the folded mesh" and m.mesh is folded
    assert np.array_equal(m.geometry.mask, jm.rasterize(folded, (100, 160)))
    assert measure(mesh, pixel_mm=1.0).measured_on == "mesh"


# ---------------------------------------------------------------------------------------------
# meshes, the result, the file format
# ---------------------------------------------------------------------------------------------
def test_ribbon_mesh_is_measured_exactly():
    mesh = jm.ribbon(n_medial=21, length=200.0, width=40.0, center=(128.0, 128.0), angle=0.0)
    m = measure(mesh, pixel_mm=0.5)
    assert m.straight_length_mm == pytest.approx(100.0, rel=1e-9)
    assert m.area_mm2 == pytest.approx(2000.0, rel=1e-9)
    assert m.perimeter_mm == pytest.approx(240.0, rel=1e-9)
    pos = (np.arange(100) + 0.5) / 100
    assert np.allclose(m.thickness_mm[(pos >= 0.2) & (pos <= 0.8)], 20.0, atol=0.01)
    # medial[0] is at the lower column: the anterior end is near medial[-1] for anterior="right"
    assert m.geometry.axis[0, 1] == pytest.approx(228.0, abs=1.0)
    assert m.geometry.mask.shape == (151, 231) and m.geometry.mask.sum() > 0  # rows 108-148, cols 28-228


def test_mesh_and_mask_of_the_same_shape_agree(mni):
    ref = mni[1]
    a = measure(ref, pixel_mm=1.0)
    b = measure(jm.mesh_from_mask(ref, n_medial=60), pixel_mm=1.0)
    assert b.area_mm2 == pytest.approx(a.area_mm2, rel=0.03)
    assert b.length_mm == pytest.approx(a.length_mm, rel=0.03)
    assert b.thickness_mean_mm == pytest.approx(a.thickness_mean_mm, abs=0.2)


def test_measures_json_keys_and_csv_columns(mni):
    m = measure(mni[1], pixel_mm=1.0)
    d = m.to_dict()
    assert list(d) == ["area_mm2", "perimeter_mm", "circularity", "length_mm", "straight_length_mm", "thickness_mm",
                       "thickness_mean_mm", "thickness_min_mm", "thickness_max_mm", "thickness_min_pos",
                       "thickness_max_pos", "curvature_deg_per_mm", "bending_angle_deg", "subdivisions",
                       "thickness_method", "frame", "measure_flags", "pixel_mm", "anterior"]
    assert len(d["thickness_mm"]) == 100 and d["thickness_mean_mm"] == pytest.approx(np.mean(d["thickness_mm"]))
    assert list(d["subdivisions"]) == list(SCHEMES) and all(len(v) == 5 for v in d["subdivisions"].values())
    assert d["pixel_mm"] == 1.0 and d["anterior"] == "right" and d["thickness_method"] == "laplace"
    assert set(d["frame"]) == {"anterior_end_px", "posterior_end_px", "axis_angle_deg"}
    assert d["length_mm"] > d["straight_length_mm"] > 0.8 * d["length_mm"]
    json.dumps(d, allow_nan=False)
    pos = (np.arange(100) + 0.5) / 100
    t = np.asarray(d["thickness_mm"])
    avg = np.array([t[max(k - 2, 0):k + 3].sum() + t[0] * max(2 - k, 0) + t[-1] * max(k + 3 - 100, 0)
                    for k in range(100)]) / 5  # the profile averaged over 5 stations, its ends repeated
    inner = (pos >= 0.1) & (pos <= 0.9)
    assert d["thickness_min_mm"] == pytest.approx(avg[inner].min())
    assert d["thickness_max_mm"] == pytest.approx(avg.max())
    assert d["thickness_min_pos"] == pos[inner][np.argmin(avg[inner])] and 0.1 <= d["thickness_min_pos"] <= 0.9
    assert list(m.csv_row()) == list(SCALAR_COLUMNS)
    assert list(m.thickness_row()) == list(THICKNESS_COLUMNS) == [f"thickness_{k:03d}" for k in range(1, 101)]
    assert m.to_dict({"confidence": 0.9})["confidence"] == 0.9
    with pytest.raises(ValueError, match="extra key 'area_mm2' would overwrite a measure"):
        m.to_dict({"area_mm2": 1.0})
    # labels 1-5 cover the mask, anterior = 1 on the anterior side
    for s in SCHEMES:
        lab = m.geometry.labels[s]
        assert set(np.unique(lab[m.geometry.mask])) == {1, 2, 3, 4, 5} and not lab[~m.geometry.mask].any()
        cols = [np.nonzero(lab == k)[1].mean() for k in (1, 5)]
        assert cols[0] > cols[1]


def test_laplace_and_medial_agree_away_from_the_ends(mni):
    a = measure(mni[1], pixel_mm=1.0, thickness="medial")
    b = measure(mni[1], pixel_mm=1.0)
    pos = (np.arange(100) + 0.5) / 100
    mid = (pos >= 0.2) & (pos <= 0.8)
    assert np.abs(a.thickness_mm[mid] - b.thickness_mm[mid]).max() < 0.5
    assert a.geometry.streamlines is None
    assert b.geometry.streamlines is not None and len(b.geometry.streamlines) == 100
    for line, t in zip(b.geometry.streamlines, b.thickness_mm):  # 1 mm pixels: a streamline's length is the value
        assert np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)) == pytest.approx(t, rel=1e-6)


# ---------------------------------------------------------------------------------------------
# the commands
# ---------------------------------------------------------------------------------------------
def test_cli_measure_mask(tmp_path, mni, capsys):
    import cv2

    image, ref, _ = mni
    np.save(tmp_path / "ref.npy", ref)
    np.save(tmp_path / "img.npy", image)
    out = tmp_path / "out"
    rc = main(["measure", "--mask", str(tmp_path / "ref.npy"), "--pixel-mm", "1", "--image", str(tmp_path / "img.npy"),
               "--out", str(out)])
    assert rc == 0
    assert "jaxmesh measure: ref.npy: area" in capsys.readouterr().out
    d = json.loads((out / "measures.json").read_text())
    assert d == json.loads(json.dumps(measure(ref, pixel_mm=1.0).to_dict()))
    for s in SCHEMES:
        lab = cv2.imread(str(out / f"subdivisions_{s}.png"), cv2.IMREAD_UNCHANGED)
        assert lab.dtype == np.uint8 and lab.shape == ref.shape
        assert set(np.unique(lab)) == {0, 1, 2, 3, 4, 5} and np.array_equal(lab > 0, ref)
    for name in ("qc.png", "thickness_profile.png"):
        assert (out / name).stat().st_size > 10_000
    assert not list(out.glob(".*tmp"))


def test_cli_measure_nifti_uses_its_pixel_size(tmp_path):
    nib = pytest.importorskip("nibabel")
    m2 = bar(80, 12, shape=(50, 110))  # 80 cols x 12 rows, as a one-slice RAS volume (x, y, z)
    vol = np.rot90(m2, k=-1)[None].astype(np.uint8)  # read_image takes volume[0] and turns it by rot90(k=1)
    affine = np.diag([1.0, 2.0, 1.0, 1.0])  # y (the slice's columns) 2 mm, z (its rows) 1 mm
    nib.save(nib.Nifti1Image(vol, affine), str(tmp_path / "cc.nii.gz"))
    rc = main(["measure", "--mask", str(tmp_path / "cc.nii.gz"), "--out", str(tmp_path / "o")])
    assert rc == 0
    d = json.loads((tmp_path / "o" / "measures.json").read_text())
    assert d["pixel_mm"] == [1.0, 2.0]
    assert d["length_mm"] == pytest.approx(160.0, abs=2.0) and d["thickness_mean_mm"] == pytest.approx(12, abs=1.0)
    rc = main(["measure", "--mask", str(tmp_path / "cc.nii.gz"), "--pixel-mm", "1", "--out", str(tmp_path / "o1")])
    assert rc == 0 and json.loads((tmp_path / "o1" / "measures.json").read_text())["pixel_mm"] == 1.0


def test_cli_measure_mesh_and_errors(tmp_path, capsys):
    mesh = jm.ribbon(n_medial=21, length=200.0, width=40.0, center=(128.0, 128.0))
    jm.save_mesh(tmp_path / "mesh.json", mesh)
    rc = main(["measure", "--mesh", str(tmp_path / "mesh.json"), "--pixel-mm", "0.5", "--anterior", "left",
               "--thickness", "laplace", "--shape", "256,256", "--out", str(tmp_path / "m")])
    assert rc == 0
    d = json.loads((tmp_path / "m" / "measures.json").read_text())
    assert d["length_mm"] == pytest.approx(100.0) and d["anterior"] == "left"
    assert np.allclose(d["thickness_mm"][10:90], 20.0, atol=0.2)
    capsys.readouterr()
    assert main(["measure", "--mesh", str(tmp_path / "mesh.json"), "--out", str(tmp_path / "x")]) == 2
    assert "--pixel-mm is required with --mesh" in capsys.readouterr().err
    np.save(tmp_path / "two.npy", two_bars())
    assert main(["measure", "--mask", str(tmp_path / "two.npy"), "--pixel-mm", "1", "--out", str(tmp_path / "y")]) == 2
    assert "2 connected components" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()
    with pytest.raises(SystemExit):
        main(["measure", "--mask", str(tmp_path / "two.npy"), "--pixel-mm", "0", "--out", str(tmp_path / "z")])


def test_cli_report(tmp_path, capsys):
    from jaxmesh.data import load_mni_slice

    rows, thick = [], []
    for x, conf in zip(range(3), ("0.9", "0.2", "")):
        m = measure(load_mni_slice(x)[1], pixel_mm=1.0)
        rows.append({"subject": f"s{x}", "status": "ok", "qc_flags": "edge" if x == 1 else "", "confidence": conf,
                     **m.csv_row()})
        thick.append({"subject": f"s{x}", **m.thickness_row()})
    rows.append({"subject": "bad", "status": "error", "qc_flags": "", "confidence": "",
                 **{c: "" for c in SCALAR_COLUMNS}})
    for name, table in (("measures.csv", rows), ("thickness.csv", thick)):
        with open(tmp_path / name, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(table[0]))
            w.writeheader()
            w.writerows(table)
    assert main(["report", str(tmp_path)]) == 0
    assert "3 subject(s), 1 left out" in capsys.readouterr().out
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["n_subjects"] == 3 and rep["skipped"] == [{"subject": "bad", "reason": "status error"}]
    assert rep["scalars"]["area_mm2"]["n"] == 3
    assert rep["scalars"]["area_mm2"]["mean"] == pytest.approx(np.mean([r["area_mm2"] for r in rows[:3]]))
    assert len(rep["thickness_sd_mm"]) == 100
    # the fits to look at first: no confidence, then the lowest
    assert [(r["subject"], r["confidence"], r["qc_flags"]) for r in rep["by_confidence"]] == [
        ("s2", None, []), ("s1", 0.2, ["edge"]), ("s0", 0.9, [])]
    assert (tmp_path / "thickness_profiles.png").stat().st_size > 10_000
    assert "| area_mm2 | 3 |" in (tmp_path / "report.md").read_text()
    (tmp_path / "thickness.csv").unlink()
    assert main(["report", str(tmp_path)]) == 2
    assert "thickness.csv" in capsys.readouterr().err


def test_accuracy_script_quick(tmp_path, monkeypatch):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "measure_accuracy.py"
    spec = importlib.util.spec_from_file_location("measure_accuracy", path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # its dataclass looks itself up there
    spec.loader.exec_module(module)
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    obj = json.loads((tmp_path / "accuracy.json").read_text())
    (fit,) = obj["fits"]
    assert fit["case"] == "MNI x=0" and fit["dice"] > 0.9
    assert fit["area_err"] == pytest.approx(fit["area_mesh"] / fit["area_ref"] - 1)
    assert {r["case"] for r in obj["medial_vs_laplace"]} == {"MNI x=0", "phantom 100"}
    text = (tmp_path / "accuracy.md").read_text()
    assert "| MNI x=0 | near |" in text and "known geometry" in text
    for name in ("qc_mni_x0.png", "qc_mni_x0_laplace.png", "qc_mni_x0_fit.png", "profiles_mni.png",
                 "medial_vs_laplace.png", "qc_phantom.png", "cohort/thickness_profiles.png", "cohort/report.md"):
        assert (tmp_path / name).stat().st_size > 1000, name


def test_fitted_mesh_that_folds_at_an_end():
    """A real fit (phantom 106, the accuracy script's near start) that folded its genu: measured by its mask."""
    from pathlib import Path

    mesh = jm.load_mesh(Path(__file__).parent / "data" / "folded_fit_mesh.json")
    with pytest.warns(UserWarning, match=r"it folds.*measuring its rasterized mask instead"):
        m = measure(mesh, pixel_mm=1.0, shape=(96, 144))
    assert m.measured_on == "mask of the folded mesh"
    mask = jm.rasterize(mesh, (96, 144))
    assert m.area_mm2 == pytest.approx(mask.sum(), rel=0.02)
    assert np.all(np.isfinite(m.thickness_mm)) and m.thickness_mm.min() > 0
