"""Mesh generation from masks and rasterization (paper sec. 4, Fig. 16): jm.mesh_from_mask, jm.rasterize."""

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage as ndi
from skimage.measure import find_contours

import jaxmesh as jm
from jaxmesh import meshing
from jaxmesh.cli import main as cli_main
from jaxmesh.data import cc_phantom, load_mni_slice
from jaxmesh.meshing import medial

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# independent references (plain numpy)
# ---------------------------------------------------------------------------------------------
def pnpoly(points, poly):
    """Classic even-odd point-in-polygon (W. R. Franklin's PNPOLY), vectorized over points; poly (P, 2) (row, col)."""
    y, x = points[:, 0][:, None], points[:, 1][:, None]
    yi, xi = poly[:, 0][None, :], poly[:, 1][None, :]
    yj, xj = np.roll(poly[:, 0], 1)[None, :], np.roll(poly[:, 1], 1)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = ((yi > y) != (yj > y)) & (x < (xj - xi) * (y - yi) / (yj - yi) + xi)
    return (cross.sum(axis=1) % 2) == 1


def iso_contour(mask):
    """The mask's 0.5 iso-contour(s) on the zero-padded mask, (row, col)."""
    return [c - 1.0 for c in find_contours(np.pad(np.asarray(mask, float), 1), 0.5)]


def dist_to_polylines(p, polys):
    best = np.full(len(p), np.inf)
    for poly in polys:
        a, b = poly[:-1], poly[1:]
        e = b - a
        ee = np.maximum((e * e).sum(1), 1e-18)
        u = np.clip(((p[:, None, :] - a[None]) * e[None]).sum(-1) / ee[None], 0.0, 1.0)
        q = a[None] + u[..., None] * e[None]
        best = np.minimum(best, np.sqrt(((p[:, None, :] - q) ** 2).sum(-1)).min(1))
    return best


def np_dice(a, b):
    return 2.0 * np.logical_and(a, b).sum() / (a.sum() + b.sum())


def ellipse(shape=(64, 96), center=(32.0, 48.0), axes=(12.0, 36.0), angle=0.0):
    rr, cc = np.mgrid[: shape[0], : shape[1]].astype(float)
    u = (rr - center[0]) * np.cos(angle) + (cc - center[1]) * np.sin(angle)
    v = -(rr - center[0]) * np.sin(angle) + (cc - center[1]) * np.cos(angle)
    return (u / axes[0]) ** 2 + (v / axes[1]) ** 2 <= 1.0


def arch_mask(n=41, shape=(96, 128)):
    m = jm.templates.arch(n_medial=n, length=120.0, width=14.0, bend=np.pi * 0.8, center=(50.0, 64.0), dtype="float64")
    return jm.rasterize(m, shape)


def spring_lengths(mesh):
    x = np.asarray(mesh.x, np.float64)
    sp = np.asarray(mesh.springs)
    return np.sqrt(((x[sp[:, 0]] - x[sp[:, 1]]) ** 2).sum(1))


def medial_normals(mesh):
    """Left normals n = (-t_col, t_row) of the medial polyline (central differences)."""
    med = np.asarray(mesh.x, np.float64)[np.asarray(mesh.medial)]
    t = np.gradient(med, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.stack([-t[:, 1], t[:, 0]], 1)


@pytest.fixture(scope="module")
def mni0():
    return load_mni_slice(0)[1]


# ---------------------------------------------------------------------------------------------
# rasterize
# ---------------------------------------------------------------------------------------------
def test_rasterize_matches_pnpoly_reference():
    rng = np.random.default_rng(0)
    for k in range(4):
        mesh = jm.templates.arch(n_medial=9 + 4 * k, length=60.0 + 10 * k, width=12.0, bend=1.0 + 0.5 * k,
                       center=(40.3, 50.7), angle=0.3 * k, dtype="float64")
        x = np.asarray(mesh.x) + rng.normal(scale=0.7, size=mesh.x.shape)
        mesh = jm.mesh.make_mesh(x, mesh.springs, kind=mesh.kind, medial=mesh.medial, left=mesh.left, right=mesh.right,
                            dtype="float64")
        shape = (80, 100)
        got = jm.rasterize(mesh, shape)
        rr, cc = np.mgrid[: shape[0], : shape[1]]
        ref = pnpoly(np.stack([rr.ravel(), cc.ravel()], 1).astype(float), np.asarray(mesh.boundary_polygon()))
        assert got.dtype == bool and got.shape == shape
        np.testing.assert_array_equal(got, ref.reshape(shape))


def test_rasterize_axis_aligned_ribbon_counts_pixel_centres():
    # a 40 x 10 px rectangle with edges on half-integers covers exactly 40 x 10 pixel centres
    mesh = jm.ribbon(n_medial=5, length=40.0, width=10.0, center=(25.5, 30.5), dtype="float64")
    m = jm.rasterize(mesh, (50, 60))
    assert m.sum() == 400
    rows, cols = np.nonzero(m)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (21, 30, 11, 50)
    # edges through pixel centres: half-open, the upper/left edge is inside, the lower/right edge outside
    mesh = jm.ribbon(n_medial=5, length=40.0, width=10.0, center=(25.0, 30.0), dtype="float64")
    rows, cols = np.nonzero(jm.rasterize(mesh, (50, 60)))
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (20, 29, 10, 49)


def test_rasterize_clips_to_shape_and_rejects_bad_input(small_ribbon):
    m = jm.rasterize(small_ribbon, (50, 40))  # the ribbon sticks out of this small image
    assert m.shape == (50, 40) and m.any()
    np.testing.assert_array_equal(m, jm.rasterize(small_ribbon, (100, 100))[:50, :40])
    with pytest.raises(ValueError, match="shape="):
        jm.rasterize(small_ribbon, (0, 10))
    with pytest.raises(ValueError, match="shape="):
        jm.rasterize(small_ribbon, (10.5, 10))
    with pytest.raises(ValueError, match="one mesh"):
        import jax

        jm.rasterize(jax.tree_util.tree_map(lambda a: np.stack([a, a]), small_ribbon), (10, 10))


# ---------------------------------------------------------------------------------------------
# round trip mask -> mesh -> mask
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("x_mm", range(7))
def test_roundtrip_dice_mni_references(x_mm):
    mask = load_mni_slice(x_mm)[1]
    mesh = jm.mesh_from_mask(mask, n_medial=30, dtype="float64")
    assert np_dice(jm.rasterize(mesh, mask.shape), mask) >= 0.95


@pytest.mark.parametrize("sampling", meshing.SAMPLING_METHODS)
def test_roundtrip_dice_each_sampling_method(sampling, mni0):
    cases = {"mni": mni0, "mni_2mm": load_mni_slice(0, resolution=2)[1], "ellipse": ellipse(),
             "arch": arch_mask(), "phantom": cc_phantom(5).mask}
    for name, mask in cases.items():
        mesh = jm.mesh_from_mask(mask, n_medial=30, sampling=sampling, dtype="float64")
        d = np_dice(jm.rasterize(mesh, mask.shape), mask)
        assert d >= 0.95, (name, d)


def test_2mm_mni_cc_meshes_at_30_nodes():
    for x in (0, 3, 6):
        mask = load_mni_slice(x, resolution=2)[1]
        mesh, info = jm.mesh_from_mask(mask, n_medial=30, return_info=True)
        assert 30 <= info.geometry.length <= 60  # about 35-50 px: the CC is ~75-95 mm along its axis
        assert mesh.layout == jm.mesh.Ladder(30, tuple(jm.SpringKind))


def test_boundary_nodes_on_the_half_iso_contour(mni0):
    for mask in (mni0, cc_phantom(2).mask, ellipse(angle=0.4), load_mni_slice(4, resolution=2)[1]):
        mesh = jm.mesh_from_mask(mask, n_medial=30, dtype="float64")
        x = np.asarray(mesh.x)
        contours = iso_contour(mask)
        bnd = x[np.concatenate([np.asarray(mesh.left), np.asarray(mesh.right)])]
        assert dist_to_polylines(bnd, contours).max() <= 1e-6  # on the contour (so within 1 px of the boundary)
        tips = x[np.asarray(mesh.medial)[[0, -1]]]
        assert dist_to_polylines(tips, contours).max() <= 1e-6  # both ends extended to the tips
        # interior medial nodes lie inside the object
        inner = x[np.asarray(mesh.medial)[1:-1]]
        assert pnpoly(inner, max(contours, key=len)).all()


def test_no_degenerate_springs_at_the_tips(mni0):
    for mask in (mni0, ellipse(), cc_phantom(0).mask):
        mesh = jm.mesh_from_mask(mask, n_medial=30, dtype="float64")
        lengths = spring_lengths(mesh)
        kind = np.asarray(mesh.kind)
        thick = lengths[(kind == jm.SpringKind.THICKNESS_LEFT) | (kind == jm.SpringKind.THICKNESS_RIGHT)]
        assert thick.min() > 0.5  # the end left/right nodes do not coincide with the end medial nodes
        assert lengths.min() > 0.1


def test_spurs_are_removed_and_the_pruned_skeleton_is_a_path():
    bar = np.zeros((30, 80), bool)
    bar[10:20, 5:75] = True
    bar[7:10, 30:33] = True  # bumps make skeleton spurs
    bar[20:23, 50:53] = True
    _, info = jm.mesh_from_mask(bar, n_medial=20, return_info=True)
    g = info.geometry
    _, nbrs, _ = medial._skeleton_graph(g.skeleton)
    assert max(len(n) for n in nbrs) >= 3  # the raw skeleton branches
    _, nbrs, _ = medial._skeleton_graph(g.pruned)
    deg = np.array([len(n) for n in nbrs])
    assert deg.max() <= 2 and (deg == 1).sum() == 2  # one simple path
    # the medial axis is the bar's centre line, from tip to tip (blunt ends: the middle of each end edge)
    assert np.abs(g.medial_path[:, 0] - 14.5).max() < 0.6
    np.testing.assert_allclose(sorted(g.tips[:, 1]), [4.5, 74.5], atol=1e-9)


# ---------------------------------------------------------------------------------------------
# topology and ordering
# ---------------------------------------------------------------------------------------------
def test_same_topology_for_every_mask(mni0):
    ref = jm.ribbon(n_medial=30)
    for mask in (mni0, ellipse(), cc_phantom(1).mask, arch_mask()):
        for sampling in ("uniform", "douglas_peucker"):
            mesh = jm.mesh_from_mask(mask, n_medial=30, sampling=sampling)
            assert mesh.layout == ref.layout
            np.testing.assert_array_equal(np.asarray(mesh.springs), np.asarray(ref.springs))
            np.testing.assert_array_equal(np.asarray(mesh.kind), np.asarray(ref.kind))
            for role in ("medial", "left", "right"):
                np.testing.assert_array_equal(np.asarray(getattr(mesh, role)), np.asarray(getattr(ref, role)))
    kinds = set(np.asarray(ref.kind).tolist())
    assert kinds == set(int(k) for k in jm.SpringKind)  # stretch, bend, thickness L/R, boundary, shear


def test_left_is_the_positive_normal_side_and_medial0_has_max_col(mni0):
    for mask in (mni0, arch_mask(), cc_phantom(4).mask, ellipse(angle=-0.3)):
        mesh = jm.mesh_from_mask(mask, n_medial=30, dtype="float64")
        x = np.asarray(mesh.x)
        med, left, right = x[:30], x[30:60], x[60:]
        n = medial_normals(mesh)
        k = slice(1, -1)
        assert np.all(np.sum((left[k] - med[k]) * n[k], 1) > 0)
        assert np.all(np.sum((right[k] - med[k]) * n[k], 1) < 0)
        assert med[0, 1] >= med[-1, 1]  # the default rule: medial[0] is the tip with the larger column


def test_cc_convention_genu_first_left_inferior(mni0):
    _, _, info = load_mni_slice(0)
    mesh = jm.mesh_from_mask(mni0, n_medial=30, dtype="float64")
    x = np.asarray(mesh.x)
    a = info["pixel_to_mni"]
    y_mm = a[0, 1] * x[:30, 1] + a[0, 2]
    assert y_mm[0] > 10.0 > -20.0 > y_mm[-1]  # medial[0] anterior (genu end), medial[-1] posterior (splenium)
    body = slice(10, 20)
    assert np.all(x[30:60][body, 0] > x[60:][body, 0])  # left nodes below (larger row): the inferior side


def test_start_override_reverses_the_order(mni0):
    base = jm.mesh_from_mask(mni0, n_medial=30, dtype="float64")
    tip = np.asarray(base.x)[29]  # the splenium tip
    for start in ("min_col", tuple(tip + 2.0)):
        rev = jm.mesh_from_mask(mni0, n_medial=30, start=start, dtype="float64")
        xb, xr = np.asarray(base.x), np.asarray(rev.x)
        np.testing.assert_allclose(xr[:30], xb[:30][::-1], atol=0.3)
        np.testing.assert_allclose(xr[30:60], xb[60:][::-1], atol=0.3)  # left and right swap
    m = jm.mesh_from_mask(np.rot90(mni0), n_medial=30, start="max_row", dtype="float64")
    assert np.asarray(m.x)[0, 0] > np.asarray(m.x)[29, 0]
    with pytest.raises(ValueError, match="start="):
        jm.mesh_from_mask(mni0, n_medial=30, start="genu")
    with pytest.raises(ValueError, match="start="):
        jm.mesh_from_mask(mni0, n_medial=30, start=(1.0, np.nan))


# ---------------------------------------------------------------------------------------------
# sampling methods
# ---------------------------------------------------------------------------------------------
def thick_v(shape=(70, 100), half_angle=0.61, arm=45.0, width=8.0):
    """A thick V (two arms 35 degrees off vertical meeting at the apex (20, 50)): one sharp medial corner."""
    apex = np.array([20.0, 50.0])
    rr, cc = np.mgrid[: shape[0], : shape[1]].astype(float)
    p = np.stack([rr, cc], -1) - apex
    m = np.zeros(shape, bool)
    for sgn in (-1, 1):
        d = np.array([np.cos(half_angle), sgn * np.sin(half_angle)])  # pointing down and out
        t = np.clip(p @ d, 0, arm)
        m |= np.linalg.norm(p - t[..., None] * d, axis=-1) <= width / 2
    return m, apex


def test_uniform_sampling_has_equal_arc_spacing(mni0):
    _, info = jm.mesh_from_mask(mni0, n_medial=30, return_info=True)
    np.testing.assert_allclose(np.diff(info.arc), info.geometry.length / 29, rtol=1e-9)


def test_critical_and_douglas_peucker_pin_the_corner():
    mask, apex = thick_v()
    dists = {}
    for sampling in meshing.SAMPLING_METHODS:
        mesh, info = jm.mesh_from_mask(mask, n_medial=10, sampling=sampling, return_info=True, dtype="float64")
        path = info.geometry.medial_path
        # by symmetry the medial axis turns where it crosses the V's bisector, col = apex col
        corner = path[np.argmin(np.abs(path[:, 1] - apex[1]))]
        assert abs(corner[0] - apex[0]) < 6.0  # (the corner of the axis sits just below the V's apex)
        med = np.asarray(mesh.x)[:10]
        dists[sampling] = np.linalg.norm(med - corner, axis=1).min()
    spacing = 2 * 45.0 / 9
    assert dists["critical"] < 1.5 and dists["douglas_peucker"] < 1.5
    assert dists["uniform"] > 0.3 * spacing  # with an even n_medial, uniform sampling straddles the corner


def test_curvature_sampling_is_denser_where_the_axis_bends(mni0):
    _, info = jm.mesh_from_mask(mni0, n_medial=30, sampling="curvature", return_info=True)
    path = info.geometry.medial_path
    # independent turning-angle estimate per sample interval, from the sampled nodes' chords
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    pts = np.stack([np.interp(info.arc, s, path[:, j]) for j in (0, 1)], 1)
    chord = np.diff(pts, axis=0)
    ang = np.unwrap(np.arctan2(chord[:, 0], chord[:, 1]))
    turn = np.abs(np.diff(ang)) / (0.5 * (np.linalg.norm(chord[1:], axis=1) + np.linalg.norm(chord[:-1], axis=1)))
    spacing = 0.5 * (np.diff(info.arc)[1:] + np.diff(info.arc)[:-1])
    hi, lo = turn > np.quantile(turn, 0.75), turn < np.quantile(turn, 0.25)
    assert np.median(spacing[hi]) < 0.7 * np.median(spacing[lo])


def test_pinned_points_are_samples():
    mask, _ = thick_v()
    for sampling in meshing.SAMPLING_METHODS:
        _, info = jm.mesh_from_mask(mask, n_medial=12, sampling=sampling, return_info=True)
        assert np.all(np.min(np.abs(info.pinned[:, None] - info.arc[None, :]), axis=1) < 1e-9)
        assert np.all(np.diff(info.arc) > 0)
        assert info.arc[0] == 0.0 and info.arc[-1] == pytest.approx(info.geometry.length)


# ---------------------------------------------------------------------------------------------
# bad and awkward input
# ---------------------------------------------------------------------------------------------
def test_empty_all_true_and_too_small_raise():
    with pytest.raises(ValueError, match="empty"):
        jm.mesh_from_mask(np.zeros((20, 20), bool), n_medial=5)
    with pytest.raises(ValueError, match="all True"):
        jm.mesh_from_mask(np.ones((20, 20), bool), n_medial=5)
    blob = np.zeros((20, 20), bool)
    blob[8:12, 8:13] = True
    with pytest.raises(ValueError, match="too small for n_medial=30"):
        jm.mesh_from_mask(blob, n_medial=30)
    # the limit is a medial axis of n_medial - 1 px: a 3 x 40 px bar meshes at 30 but not at 45
    bar = np.zeros((12, 50), bool)
    bar[5:8, 5:45] = True
    _, info = jm.mesh_from_mask(bar, n_medial=30, return_info=True)
    assert info.geometry.length == pytest.approx(40.0, abs=1.0)
    with pytest.raises(ValueError, match="too small"):
        jm.mesh_from_mask(bar, n_medial=45)


def test_bad_arguments_raise():
    m = ellipse()
    for n in (2, 2.5, True, "30"):
        with pytest.raises(ValueError, match="n_medial"):
            jm.mesh_from_mask(m, n_medial=n)
    with pytest.raises(ValueError, match="sampling="):
        jm.mesh_from_mask(m, n_medial=10, sampling="random")
    with pytest.raises(ValueError, match="2D"):
        jm.mesh_from_mask(np.stack([m, m]), n_medial=10)
    with pytest.raises(ValueError, match="NaN"):
        bad = m.astype(float)
        bad[0, 0] = np.nan
        jm.mesh_from_mask(bad, n_medial=10)
    with pytest.raises(ValueError, match="dtype"):
        jm.mesh_from_mask(np.full((10, 10), "a"), n_medial=10)


def test_several_components_keep_the_largest_and_warn():
    big = ellipse()
    extra = big.copy()
    extra[2:6, 2:6] = True
    extra[55:60, 85:95] = True
    with pytest.warns(UserWarning, match="3 connected components; keeping the largest"):
        got = jm.mesh_from_mask(extra, n_medial=20, dtype="float64")
    ref = jm.mesh_from_mask(big, n_medial=20, dtype="float64")
    np.testing.assert_array_equal(np.asarray(got.x), np.asarray(ref.x))


def test_a_mask_with_no_elongated_part_warns_that_its_axis_is_straight():
    """A disc's skeleton is a point: the medial axis falls back to the principal axis, and says so."""
    import warnings

    rr, cc = np.mgrid[:60, :60]
    disc = (rr - 30) ** 2 + (cc - 30) ** 2 <= 15 ** 2
    with pytest.warns(UserWarning, match="no elongated part .* principal axis"):
        mesh, info = jm.mesh_from_mask(disc, n_medial=10, return_info=True)
    assert info.geometry.fallback
    med = np.asarray(mesh.x)[np.asarray(mesh.medial)]
    assert np.abs(np.cross(med[-1] - med[0], med - med[0])).max() < 1e-6 * 30 ** 2  # a straight line
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an elongated object meshes without it
        _, info = jm.mesh_from_mask(ellipse(), n_medial=20, return_info=True)
    assert not info.geometry.fallback


def test_holes_are_filled(mni0):
    holey = mni0.copy()
    inner = np.argwhere(ndi.binary_erosion(mni0, iterations=2))
    for r, c in inner[np.random.default_rng(1).choice(len(inner), 8, replace=False)]:
        holey[r, c] = False
    holey[100:102, 120:123] = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # holes are documented behaviour, not a warning
        got = jm.mesh_from_mask(holey, n_medial=30, dtype="float64")
    ref = jm.mesh_from_mask(ndi.binary_fill_holes(holey), n_medial=30, dtype="float64")
    np.testing.assert_array_equal(np.asarray(got.x), np.asarray(ref.x))


def test_rough_boundary_and_small_holes(mni0):
    """Boundary noise and pin holes: the mesh's error on the clean CC is at most its clean round-trip error
    plus the noise's own (in 1 - Dice), and the nodes barely move."""
    clean = jm.mesh_from_mask(mni0, n_medial=30, dtype="float64")
    clean_err = 1.0 - np_dice(jm.rasterize(clean, mni0.shape), mni0)
    grow = ndi.binary_dilation(mni0)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        ring_out = grow & ~mni0
        ring_in = mni0 & ~ndi.binary_erosion(mni0)
        noisy = (mni0 | (ring_out & (rng.random(mni0.shape) < 0.2))) & ~(ring_in & (rng.random(mni0.shape) < 0.2))
        inner = np.argwhere(ndi.binary_erosion(mni0, iterations=2))
        for r, c in inner[rng.choice(len(inner), 6, replace=False)]:
            noisy[r, c] = False
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # noise may split off single pixels (a documented warning)
            mesh = jm.mesh_from_mask(noisy, n_medial=30, dtype="float64")
        err = 1.0 - np_dice(jm.rasterize(mesh, mni0.shape), mni0)
        assert err <= clean_err + (1.0 - np_dice(noisy, mni0))
        shift = np.linalg.norm(np.asarray(mesh.x) - np.asarray(clean.x), axis=1)
        assert shift.mean() < 2.0  # a third of the CC's mean thickness (about 6 px)
        assert ndi.binary_dilation(mni0)[tuple(np.round(np.asarray(mesh.x)[1:29]).astype(int).T)].all()


def test_object_touching_the_border():
    m = ellipse(shape=(40, 80), center=(20.0, 0.0), axes=(10.0, 60.0))  # cut by the left and right edges
    mesh = jm.mesh_from_mask(m, n_medial=25, dtype="float64")
    x = np.asarray(mesh.x)
    assert np.isfinite(x).all()
    assert x[:, 1].min() == pytest.approx(-0.5) and x[:, 1].max() <= 79.5  # closed along the outer pixel edge
    assert np_dice(jm.rasterize(mesh, m.shape), m) >= 0.95


def test_skeleton_with_loops():
    """The path search cuts loops: on a looped skeleton graph it returns a simple tail-to-tail path."""
    skel = np.zeros((30, 50), bool)
    rr, cc = np.mgrid[:30, :50]
    skel |= np.abs(np.hypot(rr - 15, cc - 25) - 8) < 0.5  # a one-pixel ring ...
    skel[15, 2:17] = True  # ... with a tail on each side
    skel[15, 33:48] = True
    dist = np.full(skel.shape, 3.0)
    pts, nbrs, wts = medial._skeleton_graph(skel)
    alive = medial._prune_spurs(pts, nbrs, wts, dist)
    path = pts[medial._longest_path(pts, nbrs, wts, alive)]
    assert {tuple(path[0]), tuple(path[-1])} == {(15, 2), (15, 47)}
    assert len({tuple(p) for p in path}) == len(path)  # simple: no pixel twice
    steps = np.abs(np.diff(path, axis=0)).max(1)
    assert steps.max() == 1  # 8-connected walk
    # a mask with a hole (its skeleton would loop around it) is meshed after filling the hole
    outer = ((rr - 15) / 12.0) ** 2 + ((cc - 25) / 22.0) ** 2 <= 1
    ring = outer & ~(((rr - 15) / 5.0) ** 2 + ((cc - 25) / 12.0) ** 2 <= 1)
    mesh, info = jm.mesh_from_mask(ring, n_medial=15, return_info=True, dtype="float64")
    np.testing.assert_array_equal(info.geometry.mask, outer)
    assert ndi.label(~info.geometry.skeleton)[1] == 1  # no loop left
    assert np.isfinite(np.asarray(mesh.x)).all() and spring_lengths(mesh).min() > 0.1


def test_non_binary_input():
    m = ellipse()
    ref = jm.mesh_from_mask(m, n_medial=20, dtype="float64")
    for arr in (m.astype(np.uint8), m.astype(np.uint8) * 255, m.astype(np.float32), m.astype(np.int64)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # {0, 1} and {0, 255} are binary: no warning
            got = jm.mesh_from_mask(arr, n_medial=20, dtype="float64")
        np.testing.assert_array_equal(np.asarray(got.x), np.asarray(ref.x))
    prob = ndi.gaussian_filter(m.astype(float), 2.0)
    with pytest.warns(UserWarning, match="not binary.*thresholding it at 0.5"):
        got = jm.mesh_from_mask(prob, n_medial=20, dtype="float64")
    np.testing.assert_array_equal(np.asarray(got.x), np.asarray(jm.mesh_from_mask(prob > 0.5, n_medial=20,
                                                                                      dtype="float64").x))
    gray = (prob * 200).astype(np.uint8)
    with pytest.warns(UserWarning, match="thresholding it at"):
        jm.mesh_from_mask(gray, n_medial=20)
    got = jm.mesh_from_mask(prob, n_medial=20, threshold=0.3, dtype="float64")  # explicit: no warning
    assert np.isfinite(np.asarray(got.x)).all()


def test_inputs_are_not_modified(mni0):
    for arr in (mni0.copy(), mni0.astype(np.uint8) * 255, ndi.gaussian_filter(mni0.astype(float), 1.0)):
        before = arr.copy()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            jm.mesh_from_mask(arr, n_medial=30)
        np.testing.assert_array_equal(arr, before)


# ---------------------------------------------------------------------------------------------
# property-based: random blobs either mesh validly or raise the documented ValueError
# ---------------------------------------------------------------------------------------------
DOCUMENTED = ("too small", "empty", "all True", "degenerate spring")


def random_blob(seed, kind):
    rng = np.random.default_rng(seed)
    h, w = (int(v) for v in rng.integers(6, 48, size=2))
    if kind == "smooth":
        return ndi.gaussian_filter(rng.normal(size=(h, w)), rng.uniform(0.5, 4.0)) > rng.uniform(-0.05, 0.05)
    if kind == "salt":
        return rng.random((h, w)) < rng.uniform(0.05, 0.95)
    rr, cc = np.mgrid[:h, :w]
    m = np.zeros((h, w), bool)
    for _ in range(int(rng.integers(1, 4))):
        c = rng.uniform(0, [h, w])
        a = rng.uniform(1.0, 15.0, 2)
        th = rng.uniform(0, np.pi)
        u = (rr - c[0]) * np.cos(th) + (cc - c[1]) * np.sin(th)
        v = -(rr - c[0]) * np.sin(th) + (cc - c[1]) * np.cos(th)
        m |= (u / a[0]) ** 2 + (v / a[1]) ** 2 <= 1
    return m


@settings(max_examples=50, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), kind=st.sampled_from(["smooth", "salt", "ellipses"]),
       n_medial=st.integers(3, 16), sampling=st.sampled_from(meshing.SAMPLING_METHODS))
def test_random_blobs_mesh_or_raise_documented_error(seed, kind, n_medial, sampling):
    mask = random_blob(seed, kind)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # several components: documented warning
            mesh, info = jm.mesh_from_mask(mask, n_medial=n_medial, sampling=sampling, return_info=True,
                                           dtype="float64")
    except ValueError as e:
        assert any(k in str(e) for k in DOCUMENTED), str(e)
        return
    x = np.asarray(mesh.x)
    assert x.shape == (3 * n_medial, 2) and np.isfinite(x).all()
    assert spring_lengths(mesh).min() > 1e-3
    assert np.all(np.isfinite(np.asarray(mesh.rest))) and np.asarray(mesh.rest).min() > 1e-3
    contours = iso_contour(info.geometry.mask)
    on = np.concatenate([np.asarray(mesh.left), np.asarray(mesh.right), np.asarray(mesh.medial)[[0, -1]]])
    assert dist_to_polylines(x[on], contours).max() <= 1e-6


# ---------------------------------------------------------------------------------------------
# CLI and figure script
# ---------------------------------------------------------------------------------------------
def test_cli_mesh_writes_mesh_json_and_overlay(tmp_path, mni0):
    path = tmp_path / "cc.png"
    cv2.imwrite(str(path), mni0.astype(np.uint8) * 255)
    out = tmp_path / "out"
    assert cli_main(["mesh", "--mask", str(path), "--n-medial", "30", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["mesh.json", "overlay.png"]
    obj = json.loads((out / "mesh.json").read_text())
    assert obj["format"] == "jaxmesh.mesh" and obj["version"] == 1
    assert obj["meta"]["n_medial"] == 30 and obj["meta"]["dice"] >= 0.95
    loaded = jm.load_mesh(out / "mesh.json", dtype="float64")
    direct = jm.mesh_from_mask(mni0, n_medial=30)
    np.testing.assert_allclose(np.asarray(loaded.x), np.asarray(direct.x), atol=1e-5)
    assert loaded.layout == direct.layout
    # .npy masks work too, and so does a sampling choice
    np.save(tmp_path / "cc.npy", mni0)
    assert cli_main(["mesh", "--mask", str(tmp_path / "cc.npy"), "--n-medial", "20", "--sampling", "critical",
                     "--out", str(tmp_path / "o2")]) == 0


def test_cli_mesh_errors_write_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli_main(["mesh", "--mask", str(tmp_path / "missing.png"), "--n-medial", "30", "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.zeros((20, 20), np.uint8))
    assert cli_main(["mesh", "--mask", str(empty), "--n-medial", "30", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "empty" in err and len(err.strip().splitlines()) == 1
    color = tmp_path / "color.png"
    img = np.zeros((20, 20, 3), np.uint8)
    img[5:15, 5:15, 2] = 255
    cv2.imwrite(str(color), img)
    assert cli_main(["mesh", "--mask", str(color), "--n-medial", "5", "--out", str(out)]) == 2
    assert "colour" in capsys.readouterr().err
    assert not out.exists()


def test_figures_script_quick(tmp_path):
    env = dict(os.environ)  # run the script against the jaxmesh these tests import
    env["PYTHONPATH"] = os.pathsep.join([str(Path(jm.__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    res = subprocess.run([sys.executable, str(ROOT / "experiments" / "figures_meshing.py"), "--quick", "--out",
                          str(tmp_path)], capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "fig16_mni.png").stat().st_size > 10_000
    rows = json.loads((tmp_path / "roundtrip.json").read_text())["rows"]
    assert all(r[m] >= 0.95 for r in rows for m in meshing.SAMPLING_METHODS)


def test_geometry_on_the_crop_equals_the_whole_image_pass(mni0):
    """The pixel steps run on the object's bounding box; the skeleton, cleaned mask and contour equal a
    direct pass over the whole image (skeletonize and the zero-padded iso-contour), for a mask in the middle
    of the image and for one cut by the image's edges."""
    from skimage.morphology import skeletonize

    cut = ellipse(shape=(40, 90), center=(3.0, 40.0), axes=(14.0, 38.0))  # cut by the top edge
    for mask in (mni0, cut):
        geom = medial.mask_geometry(mask)
        binary = ndi.binary_fill_holes(mask)
        np.testing.assert_array_equal(geom.mask, binary)
        np.testing.assert_array_equal(geom.skeleton, skeletonize(binary))
        ref = max(iso_contour(binary), key=len)
        got = geom.contour
        assert {tuple(p) for p in got} == {tuple(p) for p in ref}  # the same points (oriented and deduplicated)


def test_mesh_from_mask_moves_with_the_mask():
    """A mask shifted inside a larger image meshes to the same mesh shifted by the same whole pixels."""
    small = ellipse(shape=(40, 90), center=(19.0, 44.0), axes=(10.0, 33.0), angle=0.2)
    big = np.zeros((150, 220), bool)
    big[57:97, 101:191] = small
    a = np.asarray(jm.mesh_from_mask(small, n_medial=20, dtype="float64").x)
    b = np.asarray(jm.mesh_from_mask(big, n_medial=20, dtype="float64").x)
    np.testing.assert_allclose(b - a, np.broadcast_to([57.0, 101.0], a.shape), atol=1e-9)


def test_ray_segment_hits_equal_a_loop_over_rays_and_segments():
    """Every ray against every segment at once, against a plain loop of 2x2 solves."""
    from jaxmesh.geometry import ray_segment_hits

    rng = np.random.default_rng(3)
    a, b = rng.uniform(-5, 5, (30, 2)), rng.uniform(-5, 5, (30, 2))
    o, d = rng.uniform(-3, 3, (7, 2)), rng.normal(size=(7, 2))
    s, u, hit, exits = ray_segment_hits(o, d, a, b)
    for r in range(len(o)):
        for k in range(len(a)):
            m = np.array([d[r], a[k] - b[k]]).T  # o + s d = a + u (b - a)
            if abs(np.linalg.det(m)) < 1e-12:
                assert not hit[r, k]
                continue
            ss, uu = np.linalg.solve(m, a[k] - o[r])
            expect = ss > 1e-9 and 0.0 <= uu <= 1.0
            assert hit[r, k] == expect
            if expect:
                np.testing.assert_allclose([s[r, k], u[r, k]], [ss, uu], rtol=1e-9, atol=1e-12)
                e = b[k] - a[k]
                assert exits[r, k] == np.sign(e[0] * d[r, 1] - e[1] * d[r, 0])


@pytest.mark.parametrize("r0, c0, h, w", [(2, 3, 4, 5), (-3, -2, 6, 7), (5, 6, 8, 9), (-4, -4, 20, 20),
                                          (12, 0, 3, 3), (-9, 2, 4, 4)])
def test_crop_and_paste_window_equal_a_zero_padded_slice(r0, c0, h, w):
    """crop_window against slicing the array zero-padded on every side; paste_window puts the overlap back."""
    from jaxmesh.geometry import crop_window, paste_window

    a = np.arange(1, 10 * 12 + 1).reshape(10, 12)
    p = 30
    padded = np.pad(a, p)
    expect = padded[r0 + p : r0 + p + h, c0 + p : c0 + p + w]
    got = crop_window(a, r0, c0, h, w)
    np.testing.assert_array_equal(got, expect)
    back = paste_window(got, a.shape, r0, c0)
    inside = np.zeros(a.shape, bool)
    inside[max(r0, 0) : max(r0 + h, 0), max(c0, 0) : max(c0 + w, 0)] = True
    np.testing.assert_array_equal(back, np.where(inside, a, 0))
