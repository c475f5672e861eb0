"""Hierarchical regional PCA of rest lengths (paper sec. 3.4, eq. 11-20), statistical actuation, model files,
the model-driven dynamic fit, and `jaxmesh train` / `segment --model / --training-masks`."""

import dataclasses
import json
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh import data
from jaxmesh import shape as sm
from jaxmesh.cli import main
from jaxmesh.io import read_mask, write_mask, write_png
from jaxmesh.metrics import dice

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64

M = 30  # the CLI default, shared by train and segment
DEF_KIND = {"S": 0, "B": 1, "TL": 2, "TR": 3}


# ---------------------------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mni_meshes():
    return [jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=M, dtype="float64") for x in range(1, 7)]


@pytest.fixture(scope="module")
def mni_model(mni_meshes):
    return jm.ShapeModel.fit(mni_meshes, meshing=dict(sampling="uniform", start="max_col"))


def np_normalised(mesh, m):
    """Plain numpy eq. 11-13 plus the scale alignment: S, TL, TR / total stretch length; B_k / (S_k + S_k+1)."""
    rest, kind = np.asarray(mesh.rest, np.float64), np.asarray(mesh.kind)
    s, b, tl, tr = [rest[kind == k] for k in (0, 1, 2, 3)]  # canonical ladder order is along the medial axis
    sp = np.asarray(mesh.springs)
    assert np.all(sp[kind == 1][:, 1] - sp[kind == 1][:, 0] == 2)  # one bend spring per (k, k+2), ordered by k
    assert np.all(np.diff(sp[kind == 1][:, 0]) == 1)
    ratio = np.array([b[k] / (s[k] + s[k + 1]) for k in range(m - 2)])
    return np.concatenate([s / s.sum(), ratio, tl / s.sum(), tr / s.sum()])


def np_unit_lengths(r, m):
    """Plain numpy inverse of the alignment at unit scale: bend = ratio * (S_k + S_k+1)."""
    s = r[:m - 1]
    return np.concatenate([s, r[m - 1:2 * m - 3] * (s[:-1] + s[1:]), r[2 * m - 3:]])


def ribbon_population(n, coeffs, patterns, m=17):
    """Meshes of one straight ribbon whose rest lengths carry known variations, ``c_j * pattern`` added to
    ``S``, ``TL`` or ``TR`` lengths (px) or subtracted from the bend ratios ``B_k / (S_k + S_k+1)`` (1 when
    straight); bend lengths are then ``ratio * (S_k + S_k+1)``, so a stretched straight hinge stays straight."""
    base = jm.ribbon(n_medial=m, length=160.0, width=30.0, center=(100.0, 100.0), dtype="float64")
    sl = sm.def_slices(m)
    out = []
    for j in range(n):
        r = np.asarray(base.rest, np.float64).copy()
        ratio = np.ones(m - 2)
        for (d, start, pat), c in zip(patterns, coeffs[j]):
            if d == "B":
                ratio[start:start + len(pat)] -= c * np.asarray(pat)
            else:
                r[sl[d].start + start: sl[d].start + start + len(pat)] += c * np.asarray(pat)
        st = r[sl["S"]]
        r[sl["B"]] = ratio * (st[:-1] + st[1:])
        out.append(dataclasses.replace(base, rest=jnp.asarray(r)))
    return base, out


def orthogonal_coeffs(n, scales, seed=0):
    """(n, k) zero-mean, mutually orthogonal coefficient columns with norms ``scales``."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, len(scales)))
    a -= a.mean(axis=0)
    q, _ = np.linalg.qr(a)
    return q * np.asarray(scales)[None, :]


# ---------------------------------------------------------------------------------------------
# regions and statistics (eq. 15-20)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [4, 17, 28, 29, 30])
def test_hierarchy_regions_are_0_based_cover_and_halve(n):
    levels = sm.hierarchy(n)
    assert levels[0] == [(0, n)]
    for lvl, regions in enumerate(levels):
        scl = regions[0][1]
        assert all(s == scl for _, s in regions) and scl == -(-n // 2 ** lvl) and scl >= min(4, n)
        locs = [loc for loc, _ in regions]
        assert locs[0] == 0 and locs[-1] + scl == n  # loc is 0-based; loc + scl - 1 <= n - 1 (eq. 16)
        covered = np.zeros(n, int)
        for loc, s in regions:
            covered[loc:loc + s] += 1
        assert covered.min() >= 1
        if len(regions) > 1:
            assert max(np.diff(locs)) <= -(-scl // 2)  # neighbours overlap by about half a region


def test_eigendecomposition_matches_svd_of_centred_data(mni_meshes, mni_model):
    data_ = np.stack([np_normalised(mh, M) for mh in mni_meshes])
    n = len(mni_meshes)
    np.testing.assert_allclose(mni_model.mean_lengths, data_.mean(axis=0), rtol=1e-12)  # eq. 18
    sl = sm.def_slices(M)
    for d in sm.DEFS:
        x = data_[:, sl[d]]
        # level 0, (def, 0, N_def): SVD of the centred data, lambda = s^2 / (N - 1)  (eq. 19-20)
        u, s, vt = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)
        mdl = mni_model[mni_model.whole(d)]
        lam = s ** 2 / (n - 1)
        k = mdl.n_modes
        assert k == n - 1 and mdl.level == 0 and (mdl.loc, mdl.scl) == (0, x.shape[1])
        np.testing.assert_allclose(mdl.eigenvalues, lam[:k], rtol=1e-9)
        np.testing.assert_allclose(np.abs(np.sum(mdl.modes * vt[:k].T, axis=0)), 1.0, atol=1e-8)
        np.testing.assert_allclose(mdl.modes.T @ mdl.modes, np.eye(k), atol=1e-12)
        np.testing.assert_allclose(mdl.explained, lam[:k] / np.sum(lam), rtol=1e-9)
        np.testing.assert_allclose(mdl.mean, x.mean(axis=0), rtol=1e-12)
        # level 1 models the residual of level 0 with its n_keep modes (averaged over covering regions = 1 here)
        w = (x - x.mean(axis=0)) @ vt[:mdl.n_keep].T
        resid = (x - x.mean(axis=0)) - w @ vt[:mdl.n_keep]
        for key in mni_model.keys(d, level=1):
            sub = resid[:, key[1]:key[1] + key[2]]
            sv = np.linalg.svd(sub - sub.mean(axis=0), compute_uv=False)
            ref = sv ** 2 / (n - 1)
            ref = ref[ref > 1e-6 * ref[0]]
            np.testing.assert_allclose(mni_model[key].eigenvalues, ref, rtol=1e-7, atol=1e-16)
            np.testing.assert_allclose(mni_model[key].mean, x[:, key[1]:key[1] + key[2]].mean(axis=0), rtol=1e-12)


def test_reconstruction_with_all_modes_is_exact_float64(mni_meshes, mni_model):
    for mh in mni_meshes:
        r = np_normalised(mh, M)
        level0 = mni_model.encode(mh.rest, modes="all")
        assert set(level0) == {mni_model.whole(d) for d in sm.DEFS}
        np.testing.assert_allclose(mni_model.decode(level0), r, rtol=0, atol=1e-13)
        # the hierarchy: coarse levels with their kept modes, the finest with all: still exact (no double counting)
        hier = mni_model.encode(mh.rest, modes="kept")
        np.testing.assert_allclose(mni_model.decode(hier), r, rtol=0, atol=1e-13)
        # and the JAX path: eq. 15 with the level-0 basis
        b = mni_model.basis([mni_model.whole(d) for d in sm.DEFS], modes="all", dtype="float64")
        w, log_s = sm.project(b, mh.rest)
        np.testing.assert_allclose(np.asarray(sm.modelled_lengths(b, w)), r, atol=1e-13)
        np.testing.assert_allclose(float(jnp.exp(log_s)), np.asarray(mh.rest)[:M - 1].sum(), rtol=1e-13)


def test_known_regional_variations_land_in_the_right_models():
    m, n = 17, 10
    tl_a, tl_b = (2, [1.0, 2.0, 2.0, 1.0]), (10, [0.5, 1.0, 1.5, 1.0])
    bend = (4, [0.03, 0.06, 0.09, 0.06, 0.03])  # hinge ratios
    stretch0 = (8, [0.5, 0.5, 0.5, -0.5, -0.5, -0.5])  # zero sum: the medial length (the scale) is unchanged
    patterns = [("TL",) + tl_a, ("TL",) + tl_b, ("B",) + bend, ("S",) + stretch0]
    scales = [3.0, 2.0, 1.5, 1.0]
    coeffs = orthogonal_coeffs(n, scales)
    base, meshes = ribbon_population(n, coeffs, patterns, m)
    length = float(np.asarray(base.rest)[: m - 1].sum())
    varied = {"TL": [range(2, 6), range(10, 14)], "B": [range(4, 9)], "S": [range(8, 14)], "TR": []}
    for keep in (0.9, 0.5):
        model = jm.ShapeModel.fit(meshes, keep=keep)
        # level 0: one mode per independent variation, each supported on its region,
        # lambda = |c|^2 |p|^2 / (N - 1) / L^2 (the bend ratios are not divided by L)
        for d, (pats, scl) in {"TL": ([tl_a, tl_b], scales[:2]), "B": ([bend], scales[2:3]),
                               "S": ([stretch0], scales[3:]), "TR": ([], [])}.items():
            mdl = model[model.whole(d)]
            assert mdl.n_modes == len(pats), (d, mdl.eigenvalues)
            for (start, pat), c, k in zip(pats, scl, range(len(pats))):
                want = c ** 2 * np.sum(np.square(pat)) / (n - 1) / (1.0 if d == "B" else length ** 2)
                np.testing.assert_allclose(mdl.eigenvalues[k], want, rtol=1e-9)
                mode = mdl.modes[:, k]
                inside = np.zeros(mode.shape, bool)
                inside[start:start + len(pat)] = True
                assert np.max(np.abs(mode[~inside])) < 1e-10
        # every regional model: raw variance > 0 exactly when its region overlaps a varied range of its def
        for (d, loc, scl), mdl in model.models.items():
            overlaps = any(set(range(loc, loc + scl)) & set(r) for r in varied[d])
            assert (mdl.region_variance > 1e-14) == overlaps, (d, loc, scl, mdl.region_variance)
        fine_tl = {k: model[k].n_modes for k in model.keys("TL", level=1)}
        if keep == 0.9:  # level 0 explains everything: nothing is left for finer levels (no double counting)
            assert all(model[k].n_modes == 0 for k in model.keys() if model[k].level > 0)
        else:  # level 0 keeps the larger TL mode; the residual (springs 10..13) goes to the level-1 models covering it
            assert model[model.whole("TL")].n_keep == 1
            for (d, loc, scl), k in fine_tl.items():
                assert (k > 0) == bool(set(range(loc, loc + scl)) & set(range(10, 14))), (loc, scl, k)
                for j in range(k):
                    mode = model[(d, loc, scl)].modes[:, j]
                    outside = [i for i in range(scl) if loc + i not in range(10, 14)]
                    assert np.max(np.abs(mode[outside]), initial=0.0) < 1e-8
        for mh in meshes:  # the hierarchy reproduces every sample
            np.testing.assert_allclose(model.decode(model.encode(mh.rest)), np_normalised(mh, m), atol=1e-13)


def test_scale_alignment_removes_a_pure_global_scaling(mni_meshes):
    one = mni_meshes[0]
    scaled = [jm.transforms.transform_mesh(one, scale=s, translation=(3.0 * s, -2.0)) for s in (0.5, 0.8, 1.0, 1.7)]
    model = jm.ShapeModel.fit(scaled)
    assert all(mdl.n_modes == 0 for mdl in model.models.values())  # no variance at all
    np.testing.assert_allclose(model.mean_lengths, np_normalised(one, M), rtol=1e-12)
    # and a population with random per-sample scales gives the model of the unscaled population
    rng = np.random.default_rng(3)
    a = jm.ShapeModel.fit(mni_meshes)
    b = jm.ShapeModel.fit([jm.transforms.transform_mesh(mh, scale=float(rng.uniform(0.5, 2.0))) for mh in mni_meshes])
    np.testing.assert_allclose(b.mean_lengths, a.mean_lengths, rtol=1e-10)
    np.testing.assert_allclose(b.mean_shape, a.mean_shape, atol=1e-10)
    for key in a.models:
        np.testing.assert_allclose(b[key].eigenvalues, a[key].eigenvalues, rtol=1e-6, atol=1e-18)


def test_model_unchanged_by_rigid_motions_of_meshes_exactly(mni_meshes):
    a = jm.ShapeModel.fit(mni_meshes)
    ang = np.deg2rad(25.0)
    b = jm.ShapeModel.fit([jm.transforms.transform_mesh(mh, angle=ang, translation=(7.0, -4.0)) for mh in mni_meshes])
    np.testing.assert_allclose(b.mean_lengths, a.mean_lengths, rtol=1e-10)
    for key in a.models:
        np.testing.assert_allclose(b[key].eigenvalues, a[key].eigenvalues, rtol=1e-6, atol=1e-18)
    rot = np.asarray(jm.geometry.rotation_matrix(ang))
    np.testing.assert_allclose(b.mean_shape, a.mean_shape @ rot.T, atol=1e-9)  # the mean follows the rotation


@pytest.mark.parametrize("angle, shift", [(15.0, (6.0, -5.0)), (-20.0, (3.0, 4.0))])
def test_model_unchanged_when_the_masks_are_rotated_and_translated(angle, shift):
    """Meshing is part of this test, so equality holds to meshing tolerance only.

    Measured meshing tolerance on these phantoms (2 px per mm, n_medial = 20, rotations of 8-20 degrees):
    stretch and bend mean lengths change by <= 0.6 % RMS, thickness mean lengths by 4-7 % RMS (up to ~15 % at
    single high-curvature genu nodes, where the normal ray lands elsewhere on the rotated pixels).
    """
    masks = [data.cc_phantom(s, scale=2.0).mask for s in range(4)]  # 4 training masks: the smallest set asked for

    def fit(ms):
        return jm.ShapeModel.fit([jm.mesh_from_mask(mk, n_medial=20, dtype="float64") for mk in ms])

    a = fit(masks)
    b = fit([jm.transform_mask(mk, angle=np.deg2rad(angle), translation=shift) for mk in masks])
    sl = sm.def_slices(20)
    for d, tol in (("S", 0.01), ("B", 0.01), ("TL", 0.1), ("TR", 0.1)):
        ra, rb = a.mean_lengths[sl[d]], b.mean_lengths[sl[d]]
        assert np.sqrt(np.mean(((ra - rb) / ra) ** 2)) < tol, d
    for d in ("TL", "TR"):  # the thickness variation dominates this population: its statistics are stable
        ka, kb = a[a.whole(d)], b[b.whole(d)]
        assert abs(kb.total_variance / ka.total_variance - 1) < 0.2
        assert abs(ka.modes[:, 0] @ kb.modes[:, 0]) > 0.95
    s, _, _, ang = sm.similarity_fit(a.mean_shape, b.mean_shape)  # the mean shape turns with the masks
    assert abs(np.rad2deg(ang) - angle) < 1.0 and abs(s - 1) < 0.01
    x = s * a.mean_shape @ np.asarray(jm.geometry.rotation_matrix(ang)).T
    assert np.sqrt(np.mean(np.sum((x - b.mean_shape) ** 2, axis=1))) < 0.01  # of the unit medial length


def test_degenerate_modes_dropped_and_prior_never_divides_by_zero():
    # 4 samples whose TR lengths vary along one direction only, plus a tiny second direction
    coeffs = orthogonal_coeffs(4, [1.0, 1e-4, 1.0])  # TR, TR (1e-8 of the variance), TL
    _, meshes = ribbon_population(4, coeffs, [("TR", 3, [1.0, 1.0, 1.0]), ("TR", 9, [1.0, 1.0]),
                                              ("TL", 5, [1.0, 1.0])])
    model = jm.ShapeModel.fit(meshes)
    tr = model[model.whole("TR")]
    assert tr.n_modes == 1  # lambda_2 / lambda_1 ~ 1e-8 / 1.5 <= 1e-6: dropped
    assert all(np.all(mdl.eigenvalues > 0) for mdl in model.models.values())
    assert all(mdl.n_modes <= 3 for mdl in model.models.values())  # at most N - 1
    b = model.basis([model.whole(d) for d in sm.DEFS], modes="all", dtype="float64")
    w = jnp.arange(1.0, b.n_weights + 1.0)
    lam = np.concatenate([model[model.whole(d)].eigenvalues for d in sm.DEFS])
    np.testing.assert_allclose(float(sm.mahalanobis(b, w)), np.sum(np.asarray(w) ** 2 / lam), rtol=1e-12)
    empty = model.basis([model.whole("S")], dtype="float64")  # stretch never varies here: no modes
    assert empty.n_weights == 0 and float(sm.mahalanobis(empty, empty.zeros())) == 0.0
    g = jax.grad(lambda w: sm.mahalanobis(b, w))(w)
    assert np.all(np.isfinite(np.asarray(g)))


# ---------------------------------------------------------------------------------------------
# statistical actuation (eq. 15) and its JAX functions
# ---------------------------------------------------------------------------------------------
def test_implied_geometry_matches_a_plain_numpy_construction(mni_model):
    sign, phl, phr = mni_model.reference_angles
    ms = mni_model.mean_shape
    sp = np.asarray(jm.templates.from_medial(ms[:M], ms[M:2 * M], ms[2 * M:]).springs)
    r = np.linalg.norm(ms[sp[:, 0]] - ms[sp[:, 1]], axis=1)[: 4 * M - 3]  # lengths (not aligned)
    x = np.asarray(sm.implied_positions(jnp.asarray(r), jnp.asarray(sign), jnp.asarray(phl), jnp.asarray(phr)))
    # plain numpy, node by node: the law of cosines gives each turn (tau = pi - alpha = 2 arcsin sqrt(h),
    # h = (1 + cos alpha) / 2, with the square root replaced below h0 by the C1 quadratic of
    # sm.hinge_sqrt), complex numbers place the nodes
    s, b, tl, tr = r[:M - 1], r[M - 1:2 * M - 3], r[2 * M - 3:3 * M - 3], r[3 * M - 3:]
    z = [0j, complex(s[0], 0.0)]
    heading = [0.0]
    h0 = sm.HINGE_H0
    for k in range(M - 2):
        cos_alpha = (s[k] ** 2 + s[k + 1] ** 2 - b[k] ** 2) / (2 * s[k] * s[k + 1])
        h = float(np.clip(0.5 * (1 + cos_alpha), 0.0, 1 - 1e-12))
        q = np.sqrt(h) if h >= h0 else h / np.sqrt(h0) * (1.5 - h / (2 * h0))
        heading.append(heading[-1] + sign[k] * 2 * np.arcsin(q))
        z.append(z[-1] + s[k + 1] * np.exp(1j * heading[-1]))
    tang = [heading[0]] + [0.5 * (heading[k - 1] + heading[k]) for k in range(1, M - 1)] + [heading[-1]]
    left = [z[k] + tl[k] * np.exp(1j * (tang[k] + phl[k])) for k in range(M)]
    right = [z[k] + tr[k] * np.exp(1j * (tang[k] + phr[k])) for k in range(M)]
    allz = np.array(z + left + right)
    want = np.stack([-allz.imag, allz.real], axis=1)  # display (X, Y) -> (row, col)
    np.testing.assert_allclose(x, want, atol=1e-9)
    # the mean shape is its own implied geometry (up to a rigid motion), exactly where every hinge turns by more
    # than the C1 band (about 1.15 degrees) and to within its 0.2 degree turn error where one does not
    _, rot, t, _ = sm.similarity_fit(x, ms, scale=False)
    np.testing.assert_allclose(x @ rot.T + t, ms, atol=5e-3)


@pytest.mark.parametrize("kind, level", [("S", 1), ("B", 1), ("TL", 1), ("S", 0), ("TL", 0)])
def test_mode_one_at_plus_two_sigma_changes_only_that_models_springs(mni_model, kind, level):
    key = mni_model.find(kind, level, 1.0)  # the model at the splenium end (level 0: the whole axis)
    b = mni_model.basis([key], dtype="float64")
    mdl = mni_model[key]
    amp = 2.0 * np.sqrt(mdl.eigenvalues[0])
    w = b.flatten({key: [amp]})
    n_mod = 4 * M - 3
    own = np.zeros(n_mod, bool)
    start = sm.def_slices(M)[kind].start + key[1]
    own[start:start + key[2]] = True
    # eq. 15 in plain numpy: r = rbar + M w on the model's springs, every other modelled spring untouched
    want = mni_model.mean_lengths.copy()
    want[own] += mdl.modes[:, 0] * amp
    want[M - 1:2 * M - 3] = np.minimum(want[M - 1:2 * M - 3], 1.0)  # a hinge is at most straight
    r_norm = np.asarray(sm.modelled_lengths(b, w))
    np.testing.assert_allclose(r_norm, want, rtol=1e-12)
    np.testing.assert_array_equal(r_norm[~own], mni_model.mean_lengths[~own])
    # in px: scale undone, bend springs at their hinge ratio times the stretch lengths they span
    log_s = np.log(95.0)
    r0 = np.asarray(sm.rest_lengths(b, b.zeros(), log_s))
    r1 = np.asarray(sm.rest_lengths(b, w, log_s))
    np.testing.assert_allclose(r1[:n_mod], 95.0 * np_unit_lengths(want, M), rtol=1e-12)
    moved = own.copy()
    if kind == "S":  # hinges k spanning a changed stretch spring (k or k + 1 in the region) follow it
        k = np.arange(M - 2)
        moved[M - 1:2 * M - 3] = ((k >= key[1] - 1) & (k < key[1] + key[2]))
    np.testing.assert_array_equal(r1[:n_mod][~moved], r0[:n_mod][~moved])
    expected = np.abs(np_unit_lengths(want, M) - np_unit_lengths(mni_model.mean_lengths, M)) > 1e-14
    np.testing.assert_array_equal(np.abs(r1[:n_mod] - r0[:n_mod]) > 1e-12, expected)  # (a clamped hinge stays)
    assert expected[own].mean() > 0.9
    # boundary and shear springs are re-derived from the implied geometry: changed only next to the region
    kind_all, sp = np.asarray(mni_model.template_mesh(mni_model.mean_shape, r0).kind), _springs()
    other = np.arange(n_mod, len(r0))
    changed = other[np.abs(r1[n_mod:] - r0[n_mod:]) > 1e-12]
    along = sp[changed] % M  # position along the medial axis of each end node
    assert changed.size and np.all(kind_all[changed] >= 4)
    lo, hi = (key[1] - 1, key[1] + key[2] + 1) if kind in ("S", "B") else (key[1] - 1, key[1] + key[2])
    assert along.min() >= lo and along.max() <= hi
    if (kind, level) == ("TL", 0):
        # so nothing fights the mode: actuation reaches a zero-energy equilibrium with exactly these rest lengths,
        # while keeping the mean's boundary and shear rest lengths would leave the springs strained
        sign, phl, phr = (jnp.asarray(a) for a in mni_model.reference_angles)
        x0 = np.asarray(sm.implied_positions(jnp.asarray(r0[:n_mod]), sign, phl, phr))  # the w = 0 equilibrium
        mesh = mni_model.template_mesh(x0, r0, dtype="float64")
        # (a hinge within the C1 band of sm.hinge_sqrt turns a hair less than its bend length says)
        assert float(jnp.max(jnp.abs(mesh.lengths() - mesh.rest))) < 1e-5
        strain = {}
        for name, rest in (("implied", r1), ("kept", np.concatenate([r1[:n_mod], r0[n_mod:]]))):
            out = jm.actuate(mesh, jnp.asarray(rest), dt=0.1, steps=3000, kv=1.0, tol=None)
            strain[name] = float(jnp.max(jnp.abs(out.lengths() - out.rest)))
        assert strain["implied"] < 5e-3 and strain["kept"] > 20 * strain["implied"], strain


def _springs():
    return np.asarray(jm.templates.from_medial(np.zeros((M, 2)) + np.arange(M)[:, None], np.zeros((M, 2)),
                                     np.ones((M, 2))).springs)


def test_bounds_are_enforced(mni_model):
    b = mni_model.basis(0, dtype="float64")
    sig = np.sqrt(np.asarray(b.lam))
    w = jnp.asarray(np.linspace(-8, 8, b.n_weights) * sig)
    for bound in (sm.DEFAULT_BOUND, 1.0):
        c = np.asarray(sm.clip_weights(b, w, bound))
        np.testing.assert_allclose(c, np.clip(np.asarray(w), -bound * sig, bound * sig), rtol=1e-12)
        assert np.all(np.abs(c) <= bound * sig * (1 + 1e-12))
    # lengths far along mode 1 of S project past the bound and are clipped to +3 sqrt(lambda)
    key = mni_model.whole("S")
    far = mni_model.mean_lengths.copy()
    far[: M - 1] += 10 * np.sqrt(mni_model[key].eigenvalues[0]) * mni_model[key].modes[:, 0]
    full = np.concatenate([np_unit_lengths(far, M), np.ones(len(_springs()) - len(far))]) * 90.0
    proj, _ = sm.project(b, full)
    c = np.asarray(sm.clip_weights(b, proj))
    assert np.isclose(np.asarray(proj)[0], 10 * sig[0], rtol=1e-9) and np.isclose(c[0], 3 * sig[0], rtol=1e-12)
    with pytest.raises(ValueError, match="bound=-1"):
        sm.clip_weights(b, w, -1.0)
    with pytest.raises(ValueError, match="weights have shape"):
        sm.clip_weights(b, jnp.zeros(3))


def test_rest_lengths_is_pure_jittable_and_differentiable(mni_model):
    # arches of different curvature and thickness: every hinge turns, so the turn is a smooth function of the
    # bend ratio (at an exactly straight hinge it is not differentiable: the guarded sqrt gives gradient 0)
    rng = np.random.default_rng(5)
    sl = sm.def_slices(M)
    arches = []
    for t, wd in ((3.0, 20.0), (3.3, 22.0), (2.7, 19.0), (3.1, 18.0), (2.9, 23.0), (3.2, 21.0)):
        a = jm.templates.arch(n_medial=M, length=120.0, width=wd, bend=t, dtype="float64")
        r = np.asarray(a.rest).copy()
        ratio = r[sl["B"]] / (r[sl["S"]][:-1] + r[sl["S"]][1:])
        for d in ("S", "TL", "TR"):
            r[sl[d]] *= 1 + 0.01 * rng.normal(size=r[sl[d]].shape)
        ratio *= 1 - 1e-4 * np.abs(rng.normal(size=ratio.shape))  # every hinge keeps turning
        r[sl["B"]] = ratio * (r[sl["S"]][:-1] + r[sl["S"]][1:])
        arches.append(dataclasses.replace(a, rest=jnp.asarray(r)))
    model = jm.ShapeModel.fit(arches)
    b = model.basis(0, modes="all", dtype="float64")
    assert set(b.keys) == {model.whole(d) for d in sm.DEFS} and b.n_weights > 8
    w0 = 0.5 * b.sigma()

    @jax.jit
    def f(w, log_s):
        return jnp.sum(sm.rest_lengths(b, w, log_s) ** 2) + sm.mahalanobis(b, w)

    g_w, g_s = jax.grad(f, argnums=(0, 1))(w0, 4.5)
    assert np.all(np.isfinite(np.asarray(g_w))) and np.isfinite(float(g_s))
    # central differences (step 1e-4 sigma) on every weight and on the log scale
    for k in range(b.n_weights):
        h = 1e-4 * float(b.sigma()[k])
        e = jnp.zeros(b.n_weights).at[k].set(h)
        fd = (f(w0 + e, 4.5) - f(w0 - e, 4.5)) / (2 * h)
        np.testing.assert_allclose(float(g_w[k]), float(fd), rtol=1e-4)
    np.testing.assert_allclose(float(g_s), float((f(w0, 4.5 + 1e-6) - f(w0, 4.5 - 1e-6)) / 2e-6), rtol=1e-6)
    # at a straight hinge (the MNI tips) the gradient stays finite
    bm = mni_model.basis(0, dtype="float64")
    g = jax.grad(lambda w: jnp.sum(sm.rest_lengths(bm, w, 4.5) ** 2))(bm.zeros())
    assert np.all(np.isfinite(np.asarray(g)))
    # the basis is a pytree of constants: jit takes it as an argument and does not recompile for new values
    jf = jax.jit(sm.rest_lengths)
    r1 = jf(b, w0, 4.5)
    jf(dataclasses.replace(b, offset=b.offset * 1.01), w0, 4.6)
    assert jf._cache_size() == 1
    np.testing.assert_allclose(np.asarray(r1), np.asarray(sm.rest_lengths(b, w0, 4.5)), rtol=1e-12)
    # vmap over weights
    ws = jnp.stack([w0, -w0])
    rs = jax.vmap(lambda w: sm.rest_lengths(b, w, 4.5))(ws)
    assert rs.shape == (2, len(_springs()))
    # float32 stays float32
    b32 = model.basis(0, dtype="float32")
    assert sm.rest_lengths(b32, b32.zeros(), 4.5).dtype == jnp.float32


def test_several_models_share_springs_by_the_mean_rule(mni_model):
    k1, k2 = mni_model.keys("TL", level=1)[:2]  # overlapping regions at the same level
    both = mni_model.basis([k1, k2], modes="all", dtype="float64")
    w = {k1: np.sqrt(mni_model[k1].eigenvalues), k2: -np.sqrt(mni_model[k2].eigenvalues)}
    r = np.asarray(sm.modelled_lengths(both, both.flatten(w)))
    sl = sm.def_slices(M)["TL"]
    d1 = np.zeros(M)
    d2 = np.zeros(M)
    d1[k1[1]:k1[1] + k1[2]] = mni_model[k1].modes @ w[k1]
    d2[k2[1]:k2[1] + k2[2]] = mni_model[k2].modes @ w[k2]
    cover = np.zeros(M)
    cover[k1[1]:k1[1] + k1[2]] += 1
    cover[k2[1]:k2[1] + k2[2]] += 1
    want = mni_model.mean_lengths[sl] + (d1 + d2) / np.maximum(cover, 1)
    np.testing.assert_allclose(r[sl], want, rtol=1e-12)
    np.testing.assert_allclose(r, mni_model.decode(w), rtol=1e-12)
    # models of different levels add
    k0 = mni_model.whole("TL")
    w0 = np.sqrt(mni_model[k0].eigenvalues[:1])
    mixed = mni_model.basis([k0, k1], modes="all", dtype="float64")
    r2 = np.asarray(sm.modelled_lengths(mixed, mixed.flatten({k0: w0, k1: w[k1]})))
    dev0 = np.zeros(M)
    dev0[:] = mni_model[k0].modes[:, :1] @ w0
    np.testing.assert_allclose(r2[sl], mni_model.mean_lengths[sl] + dev0 + d1, rtol=1e-12)


def test_projected_training_sample_actuates_to_that_sample(mni_meshes, mni_model):
    b = mni_model.basis([mni_model.whole(d) for d in sm.DEFS], modes="all", dtype="float64")
    for mh in (mni_meshes[0], mni_meshes[4]):
        placed = mni_model.place(mh).mesh  # the mean shape at the sample's pose
        w, log_s = sm.project(b, mh.rest)
        rest = sm.rest_lengths(b, w, log_s, sm.turn_signs(mh.x, M))
        out = jm.actuate(placed, rest, dt=0.1, steps=3000, kv=1.0)
        x, y = np.asarray(out.x), np.asarray(mh.x)
        _, rot, t, _ = sm.similarity_fit(x, y, scale=False)  # rigid alignment
        rms = np.sqrt(np.mean(np.sum((x @ rot.T + t - y) ** 2, axis=1)))
        assert rms < 0.5, rms


def test_placement_scales_rest_lengths_with_the_pixel_size(mni_model):
    _, ref1, _ = data.load_mni_slice(0)
    _, ref2, _ = data.load_mni_slice(0, resolution=2)
    p1 = mni_model.place(ref1)  # a mask: meshed with the model's template
    p2 = mni_model.place(ref2)
    ratio = np.asarray(p2.mesh.rest) / np.asarray(p1.mesh.rest)
    np.testing.assert_allclose(ratio, p2.scale / p1.scale, rtol=1e-5)  # rest px = normalised rest x s
    assert abs(p2.scale / p1.scale - 0.5) < 0.03
    # rest lengths are the normalised mean (implied geometry) times s; the mesh is the mean shape at the pose
    np.testing.assert_allclose(np.asarray(p1.mesh.rest)[: 4 * M - 3],
                               p1.scale * np_unit_lengths(mni_model.mean_lengths, M), rtol=1e-5)
    assert p1.rms / p1.scale < 0.01 and p2.rms / p2.scale < 0.03  # the 2 mm mesh is coarser
    x = np.asarray(mni_model.place(ref1, at_rest=True).mesh.x)
    assert np.isclose(np.sum(np.linalg.norm(np.diff(x[:M], axis=0), axis=1)), p1.scale, rtol=1e-5)
    _, rot, t, _ = sm.similarity_fit(mni_model.mean_shape, np.asarray(jm.mesh_from_mask(ref1, n_medial=M).x))
    np.testing.assert_allclose(np.asarray(p1.mesh.x), p1.scale * mni_model.mean_shape @ rot.T + t, atol=1e-6)


def test_four_training_masks_are_enough(tmp_path):
    masks = [data.load_mni_slice(x)[1] for x in (1, 3, 5, 6)]
    model = jm.ShapeModel.fit([jm.mesh_from_mask(mk, n_medial=M) for mk in masks])
    assert all(mdl.n_modes <= 3 for mdl in model.models.values())
    b = model.basis(0)
    placed = model.place(masks[0], at_rest=True)
    assert float(jnp.max(jnp.abs(placed.mesh.lengths() - placed.mesh.rest))) < 1e-3
    w = sm.clip_weights(b, 2.0 * b.sigma())
    out = jm.actuate(placed.mesh, sm.rest_lengths(b, w, placed.log_scale), dt=0.1, steps=3000, kv=1.0)
    assert np.all(np.isfinite(np.asarray(out.x)))
    model.save(tmp_path / "m4")
    assert jm.load_model(tmp_path / "m4").training["n"] == 4


# ---------------------------------------------------------------------------------------------
# model files
# ---------------------------------------------------------------------------------------------
def test_save_and_load_give_an_identical_model(tmp_path, mni_model):
    path = tmp_path / "cc.model"  # exactly this path: no suffix is added
    mni_model.save(path)
    assert path.is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["cc.model"]
    back = jm.load_model(path)
    a, b = mni_model.to_arrays(), back.to_arrays()
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
        assert a[name].dtype == b[name].dtype
    head = json.loads(str(b["header"]))
    assert head["version"] == sm.MODEL_FORMAT_VERSION and head["template"]["n_medial"] == M
    assert head["template"]["meshing"] == {"sampling": "uniform", "start": "max_col"}
    assert back.keys() == mni_model.keys()
    np.testing.assert_array_equal(back.reference_angles[0], mni_model.reference_angles[0])


def test_model_file_errors(tmp_path, mni_model):
    path = tmp_path / "m.npz"
    mni_model.save(path)
    arrays = dict(np.load(path))
    head = json.loads(str(arrays["header"]))
    head["version"] = 99
    arrays["header"] = np.array(json.dumps(head))
    with open(tmp_path / "v99.npz", "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ValueError, match="has version 99; this jaxmesh reads version 1"):
        jm.load_model(tmp_path / "v99.npz")
    (tmp_path / "junk.npz").write_text("not a model")
    with pytest.raises(ValueError, match="not a jaxmesh shape model"):
        jm.load_model(tmp_path / "junk.npz")
    with zipfile.ZipFile(tmp_path / "other.npz", "w") as z:
        z.writestr("x.npy", b"")
    with pytest.raises(ValueError, match="not a jaxmesh shape model"):
        jm.load_model(tmp_path / "other.npz")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        jm.load_model(tmp_path / "missing.npz")
    # a mesh of another template
    small = jm.mesh_from_mask(data.load_mni_slice(0)[1], n_medial=20)
    with pytest.raises(ValueError, match="n_medial=30, the mesh has n_medial=20"):
        mni_model.place(small)
    with pytest.raises(ValueError, match="does not match the shape model"):
        segment(data.load_mni_slice(0)[0], data.load_mni_slice(6)[1], model=mni_model, n_medial=20)
    bad = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=8) for x in (1, 2, 3)])
    bad.mean_lengths = bad.mean_lengths * np.nan
    with pytest.raises(ValueError, match="NaN"):
        bad.save(tmp_path / "nan.npz")
    assert not (tmp_path / "nan.npz").exists()  # written whole or not at all


def test_fit_input_errors(mni_meshes):
    with pytest.raises(ValueError, match="at least 2 training meshes"):
        jm.ShapeModel.fit(mni_meshes[:1])
    with pytest.raises(ValueError, match="n_medial=20 but mesh 0 has 30"):
        jm.ShapeModel.fit([mni_meshes[0], jm.mesh_from_mask(data.load_mni_slice(2)[1], n_medial=20)])
    with pytest.raises(ValueError, match="full spring structure"):
        jm.ShapeModel.fit([jm.ribbon(n_medial=9, structure="shear")] * 2)
    with pytest.raises(ValueError, match="not a jm.Mesh"):
        jm.ShapeModel.fit([mni_meshes[0], np.zeros((3, 2))])
    with pytest.raises(ValueError, match="keep=0"):
        jm.ShapeModel.fit(mni_meshes, keep=0)
    before = [np.asarray(mh.rest).copy() for mh in mni_meshes]
    jm.ShapeModel.fit(mni_meshes)
    for mh, r in zip(mni_meshes, before):
        np.testing.assert_array_equal(np.asarray(mh.rest), r)  # inputs are never modified


# ---------------------------------------------------------------------------------------------
# the model-driven dynamic fit and the CLI
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mni0():
    img, ref, _ = data.load_mni_slice(0)
    return img, ref


def segment(*args, **kwargs):
    """jm.segment with rank promotion allowed: fit.py's pose stages broadcast (N, 2) - (2,), which this suite's
    rank-promotion guard rejects (tests/test_segment.py fails the same way on main). The shape-model code that the
    model-driven stage adds is exercised under the guard by the tests above."""
    with jax.numpy_rank_promotion("allow"):
        return jm.segment(*args, **kwargs)


def cli(argv):
    with jax.numpy_rank_promotion("allow"):
        return main(argv)


def far_init(model, ref):
    """The model's mean shape placed on the x = 6 reference (the bundled slices share a frame: a rule blind to
    x = 0's answer), shifted ~10 px and rotated 6 degrees."""
    mean_mask = jm.rasterize(model.place(data.load_mni_slice(6)[1]).mesh, ref.shape)
    return jm.transform_mask(mean_mask, translation=(-3.0, -9.5), angle=np.deg2rad(6.0))


def test_segment_with_model_far_and_near_starts(mni0, mni_model):
    img, ref = mni0
    init = far_init(mni_model, ref)
    assert 0.3 < dice(init, ref) < 0.5  # about 0.40
    mask, mesh, info = segment(img, init, model=mni_model)
    assert dice(mask, ref) >= 0.90, (dice(mask, ref), info.stages)
    assert info.method == "dynamic+model"
    names = [st.name for st in info.stages]
    assert names[:3] == ["place model", "pose grid", "pose dynamics"] and "model level 0" in names
    fit = [n for n in names if not n.startswith("splenium")]  # the fit, then its splenium refit
    assert "relax (model rest lengths)" in fit and fit[-1] == "relax"  # then the bounded creep rounds
    assert names[-1] == "splenium" and "splenium model level 0" in names
    np.testing.assert_array_equal(mask, jm.rasterize(mesh, img.shape))
    for st in info.stages:
        if st.name.startswith("model level") and st.details.get("modes"):
            assert np.isfinite(st.details["mahalanobis"])
    near = jm.transform_mask(data.load_mni_slice(6)[1], translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95)
    mask, _, _ = segment(img, near, model=mni_model)
    assert dice(mask, ref) >= 0.93


def test_projected_dynamics_projects_clips_and_sets_rest_lengths(mni_model):
    """Paper sec. 3.4 schedule, step 2: every k steps project the lengths, clip the weights, set the rest lengths."""
    from jaxmesh.fitting.model_dynamic import projected_dynamics

    placed = mni_model.place(mni_model.template_mesh(95.0 * mni_model.mean_shape, np.ones(len(_springs())),
                                                     dtype="float64"))
    tip = np.asarray(placed.mesh.x)[M - 1]
    pull = jm.forces.user_force(M - 1, [tip + np.array([0.0, -25.0])], stiffness=2.0,
                                dtype="float64")  # stretch it hard
    # level 1 active, level 0's deviation (of the placed shape) frozen in the offset, as the fit does
    w0 = mni_model.encode(np.asarray(placed.mesh.lengths()))
    offset = mni_model.decode({k: v for k, v in w0.items() if mni_model[k].level == 0})
    b = mni_model.basis(1, offset=offset, dtype="float64")
    out, ws, log_s, status = projected_dynamics(placed.mesh, pull, b, jnp.asarray(0.1), jnp.asarray(1.0),
                                                jnp.asarray(3.0), project_every=10, rounds=5)
    assert ws.shape == (5, b.n_weights) and np.all(np.asarray(status) <= 1)
    lim = 3.0 * np.asarray(b.sigma())
    assert np.all(np.abs(np.asarray(ws)) <= lim * (1 + 1e-12))
    assert np.any(np.isclose(np.abs(np.asarray(ws[-1])), lim, rtol=1e-12))  # the pull drives weights to the bound
    w, ls = sm.project(b, out.lengths())
    want = sm.rest_lengths(b, sm.clip_weights(b, w), ls, sm.turn_signs(out.x, M))
    # (1e-7: the straight end hinge's turn ~ sqrt(1 - ratio) amplifies round-off between the jitted and eager paths)
    np.testing.assert_allclose(np.asarray(out.rest), np.asarray(want), rtol=1e-7)
    np.testing.assert_allclose(float(log_s[-1]), np.log(np.asarray(out.lengths())[:M - 1].sum()), rtol=1e-12)


def test_model_schedule_errors(mni0, mni_model):
    with pytest.raises(ValueError, match="project_every=0"):
        jm.fitting.ModelSchedule(project_every=0)
    with pytest.raises(ValueError, match="relax='soft'"):
        jm.fitting.ModelSchedule(relax="soft")
    with pytest.raises(ValueError, match="model=3"):
        segment(mni0[0], mni0[1], model=3)


def test_cli_train_reports_bad_masks_and_segment_uses_the_model(tmp_path, capsys, mni0):
    img, ref = mni0
    masks = tmp_path / "masks"
    for x in range(1, 7):
        write_mask(masks / f"x{x}.png", data.load_mni_slice(x)[1])
    np.save(masks / "empty.npy", np.zeros((40, 40)))
    tiny = np.zeros((40, 40), bool)
    tiny[10:14, 10:16] = True
    write_mask(masks / "tiny.png", tiny)
    model_path = tmp_path / "cc_model"
    # the default: the bad masks are reported by name and the others go on
    assert cli(["train", "--masks", str(masks), "--out", str(model_path)]) == 0
    err = capsys.readouterr().err
    assert "skipped training mask empty.npy" in err and "skipped training mask tiny.png" in err
    assert "too small" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cc_model", "masks"]  # exactly one file at MODEL
    model = jm.load_model(model_path)
    assert model.training["n"] == 6 and [s[0] for s in model.training["skipped"]] == ["empty.npy", "tiny.png"]
    assert model.training["names"] == [f"x{x}.png" for x in range(1, 7)]
    # --strict stops at the first bad mask, naming it, and writes nothing
    assert cli(["train", "--masks", str(masks), "--out", str(tmp_path / "strict"), "--strict"]) == 2
    assert "empty.npy" in capsys.readouterr().err and not (tmp_path / "strict").exists()
    # too few good masks: an error listing the failures
    few = tmp_path / "few"
    write_mask(few / "a.png", data.load_mni_slice(1)[1])
    write_mask(few / "b.png", tiny)
    assert cli(["train", "--masks", str(few), "--out", str(tmp_path / "few.model")]) == 2
    assert "b.png" in capsys.readouterr().err
    # segment with --model and with --training-masks: same default method, same result
    write_png(tmp_path / "img.png", np.round(img * 255).astype(np.uint8))
    write_mask(tmp_path / "ref.png", ref)
    write_mask(tmp_path / "init.png", far_init(model, ref))
    common = ["segment", "--image", str(tmp_path / "img.png"), "--init-mask", str(tmp_path / "init.png"),
              "--reference", str(tmp_path / "ref.png")]
    assert cli(common + ["--model", str(model_path), "--out", str(tmp_path / "s1")]) == 0
    out1 = capsys.readouterr().out
    assert cli(common + ["--training-masks", str(masks), "--out", str(tmp_path / "s2")]) == 0
    cap = capsys.readouterr()
    assert "skipped training mask empty.npy" in cap.err
    m1, m2 = read_mask(tmp_path / "s1" / "mask.png"), read_mask(tmp_path / "s2" / "mask.png")
    np.testing.assert_array_equal(m1, m2)
    assert dice(m1, ref) >= 0.90 and "Dice" in out1
    meta = json.loads((tmp_path / "s1" / "mesh.json").read_text())["meta"]
    assert meta["model"] == "cc_model"
    # a mismatched --n-medial is a clear error
    assert cli(common + ["--model", str(model_path), "--n-medial", "20", "--out", str(tmp_path / "s3")]) == 2
    assert "--n-medial 20 does not match the model" in capsys.readouterr().err
    assert cli(["train", "--masks", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_figures_script_quick(tmp_path):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "figures_pca.py"
    spec = importlib.util.spec_from_file_location("figures_pca", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with jax.numpy_rank_promotion("allow"):  # jm.segment's pose stages (see segment() above)
        assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    for name in ("fig12_pc1.png", "fig13_pc2.png", "fig14_splenium_stretch.png", "fig15_genu_bend.png",
                 "mni_pcs.png", "segment_mni.png", "variance.md", "segment.md"):
        assert (tmp_path / name).stat().st_size > 0
    rows = json.loads((tmp_path / "segment.json").read_text())["rows"]
    assert all(r["dice"] >= 0.90 for r in rows if r["method"] == "model (default)")
    var = json.loads((tmp_path / "variance.json").read_text())
    assert var["support"]["S_pc1_mass_in_last_third"] > 0.8  # the stretch mode lives in the splenium


def test_bend_rest_length_gradient_is_finite_and_correct_at_straight_hinges():
    """Straight hinges (the CC tips): the turn, hence every implied length, has a finite gradient w.r.t. the bend
    length there and just off it, and it matches finite differences (a guarded sqrt gave 0, then ~1/sqrt(h))."""
    from jaxmesh.shape.modes import HINGE_H0, hinge_sqrt, implied_positions

    # the regularised root against its definition in numpy: sqrt above h0, the C1 quadratic below
    h = np.array([0.0, 1e-8, 0.3 * HINGE_H0, HINGE_H0, 4 * HINGE_H0, 0.5])
    r0 = np.sqrt(HINGE_H0)
    ref = np.where(h >= HINGE_H0, np.sqrt(h), h / r0 * (1.5 - h / (2 * HINGE_H0)))
    np.testing.assert_allclose(np.asarray(hinge_sqrt(jnp.asarray(h))), ref, rtol=1e-12, atol=1e-15)
    slope = jax.vmap(jax.grad(hinge_sqrt))(jnp.asarray([HINGE_H0 * (1 - 1e-9), HINGE_H0 * (1 + 1e-9)]))
    np.testing.assert_allclose(np.asarray(slope), 0.5 / r0, rtol=1e-6)  # C1 at h0
    assert float(jax.grad(hinge_sqrt)(0.0)) == pytest.approx(1.5 / r0)  # finite at a straight hinge

    m = 7
    s = jnp.full((m - 1,), 10.0, jnp.float64)
    b = s[:-1] + s[1:]  # every hinge exactly straight ...
    b = b.at[3].set(19.0)  # ... but one, bent
    b = b.at[1].set(20.0 - 1e-9)  # and one a hair off straight (h ~ 1e-11, inside the band)
    t = jnp.full((m,), 3.0, jnp.float64)
    r = jnp.concatenate([s, b, t, t])
    sign = jnp.ones((m - 2,), jnp.float64)
    phl, phr = jnp.full((m,), np.pi / 2), jnp.full((m,), -np.pi / 2)
    w = jnp.asarray(np.random.default_rng(0).normal(size=(3 * m, 2)))

    @jax.jit
    def f(rr):
        return jnp.sum(w * implied_positions(rr, sign, phl, phr))

    g = np.asarray(jax.jit(jax.grad(f))(r))
    assert np.all(np.isfinite(g)) and np.abs(g).max() < 1e4
    k0 = m - 1  # the first bend length: an exactly straight hinge; a shorter B bends it (one-sided FD, feasible side)
    for k, e, one_sided in ((k0, 1e-9, True), (k0 + 1, 1e-12, False), (k0 + 3, 1e-6, False)):
        d = jnp.zeros_like(r).at[k].set(1.0)
        if one_sided:
            fd = (float(f(r)) - float(f(r - e * d))) / e
        else:
            fd = (float(f(r + e * d)) - float(f(r - e * d))) / (2 * e)
        np.testing.assert_allclose(g[k], fd, rtol=2e-3, atol=1e-6)
    assert abs(g[k0]) > 1.0  # a straight hinge still responds to its bend length (the guarded sqrt gave 0)
