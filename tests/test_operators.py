"""Deformation operators (paper eq. 5-10, scale of sec. 3.3) and actuation (sec. 3.2)."""

import dataclasses
import itertools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import perturbed

import jaxmesh as jm
from jaxmesh.simulate import internal_forces
from jaxmesh.templates import arch

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64

C = (50.0, 50.0)
STEPS = 2000  # one compiled actuation program for every geometry test below


@pytest.fixture(scope="module")
def rib():
    return jm.ribbon(n_medial=13, length=80.0, width=24.0, center=C, dtype="float64")


def random_mesh(seed=0, n=24, s=70):
    """Random nodes in a 60 x 60 px box joined by random distinct springs, with random rest lengths."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(20.0, 80.0, size=(n, 2))
    pairs = np.array(list(itertools.combinations(range(n), 2)))
    springs = pairs[rng.choice(len(pairs), size=s, replace=False)]
    rest = rng.uniform(2.0, 30.0, size=s)
    return jm.mesh.make_mesh(x, springs, kind=0, rest=rest, medial=np.arange(n), dtype="float64")


# ---------------------------------------------------------------------------------------------
# Independent plain-numpy implementations of the formulas (loops, arccos, brute-force geometry)
# ---------------------------------------------------------------------------------------------
def np_angle(a, b):
    """Angle in [0, pi/2] between the lines of a and b, by arccos."""
    cosine = abs(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.arccos(min(1.0, cosine)))


def np_in_region(xi, xj, c, r):
    return np.linalg.norm(xi - c) <= r or np.linalg.norm(xj - c) <= r


def np_eq5(mesh, c, r, k, direction=None):
    x, sp, rest = np.asarray(mesh.x), np.asarray(mesh.springs), np.asarray(mesh.rest)
    c = np.asarray(c, float)
    out = rest.copy()
    for s, (i, j) in enumerate(sp):
        if not np_in_region(x[i], x[j], c, r):
            continue
        mid = 0.5 * (x[i] + x[j])
        line = c - mid
        d = np.linalg.norm(line)
        theta = np_angle(x[j] - x[i], line if direction is None else np.asarray(direction, float))
        out[s] = (max(0.0, 1.0 - d / r) * (1.0 - 2.0 * theta / np.pi) * (k - 1.0) + 1.0) * rest[s]  # eq. 5
    return out


def np_eq6(mesh, c, r, k):
    x, sp, rest = np.asarray(mesh.x), np.asarray(mesh.springs), np.asarray(mesh.rest)
    c = np.asarray(c, float)
    out = rest.copy()
    for s, (i, j) in enumerate(sp):
        if np_in_region(x[i], x[j], c, r):
            d = np.linalg.norm(c - 0.5 * (x[i] + x[j]))
            out[s] = (max(0.0, 1.0 - d / r) * (k - 1.0) + 1.0) * rest[s]  # eq. 6
    return out


def np_closest_on_polyline(p, med):
    best = None
    for k in range(len(med) - 1):
        a, e = med[k], med[k + 1] - med[k]
        u = min(1.0, max(0.0, (p - a) @ e / (e @ e)))
        foot = a + u * e
        dist = np.linalg.norm(p - foot)
        if best is None or dist < best[0]:
            best = (dist, k, u, foot, e / np.linalg.norm(e))
    return best


def np_eq7_8(mesh, c, r, k):
    x, sp, rest = np.asarray(mesh.x), np.asarray(mesh.springs), np.asarray(mesh.rest)
    med, lef, rig = (x[np.asarray(getattr(mesh, n))] for n in ("medial", "left", "right"))
    hl, hr = np.linalg.norm(lef - med, axis=1), np.linalg.norm(rig - med, axis=1)
    out = rest.copy()
    for s, (i, j) in enumerate(sp):
        if not np_in_region(x[i], x[j], np.asarray(c, float), r):
            continue
        mid = 0.5 * (x[i] + x[j])
        _, seg, u, foot, t = np_closest_on_polyline(mid, med)
        normal = np.array([-t[1], t[0]])
        off = normal @ (mid - foot)
        theta = np_angle(x[j] - x[i], t)
        if off > 0:  # left side: eq. 7
            ratio = min(1.0, abs(off) / ((1 - u) * hl[seg] + u * hl[seg + 1]))
            out[s] = (ratio * (1 - 2 * theta / np.pi) * (k - 1) + 1) * rest[s]
        elif off < 0:  # right side: eq. 8
            ratio = min(1.0, abs(off) / ((1 - u) * hr[seg] + u * hr[seg + 1]))
            out[s] = (ratio * (1 - 2 * theta / np.pi) * (1 / k - 1) + 1) * rest[s]
    return out


def np_eq9_10(mesh, c, r, k, direction):
    x, sp, rest = np.asarray(mesh.x), np.asarray(mesh.springs), np.asarray(mesh.rest)
    c = np.asarray(c, float)
    dhat = np.asarray(direction, float) / np.linalg.norm(direction)
    out = rest.copy()
    for s, (i, j) in enumerate(sp):
        if not np_in_region(x[i], x[j], c, r):
            continue
        along = (0.5 * (x[i] + x[j]) - c) @ dhat
        w = min(abs(along), r) / r
        if along > 0:
            out[s] = (w * (k - 1) + 1) * rest[s]  # eq. 9
        else:
            out[s] = (w * (1 / k - 1) + 1) * rest[s]  # eq. 10
    return out


# ---------------------------------------------------------------------------------------------
# Formulas against numpy
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_eq5_bulge_and_stretch_match_numpy_on_random_springs(seed):
    mesh = random_mesh(seed)
    rng = np.random.default_rng(100 + seed)
    c, r, k = rng.uniform(35, 65, 2), rng.uniform(15, 35), rng.uniform(0.3, 3.0)
    direction = rng.normal(size=2)
    got = jm.bulge(mesh, center=c, radius=r, amplitude=k).rest
    want = np_eq5(mesh, c, r, k)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12)
    assert np.sum(want != np.asarray(mesh.rest)) > 5  # the region holds springs
    got = jm.stretch(mesh, center=c, radius=r, amplitude=k, direction=direction).rest
    np.testing.assert_allclose(np.asarray(got), np_eq5(mesh, c, r, k, direction), rtol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_eq6_local_scale_and_scale_match_numpy(seed):
    mesh = random_mesh(seed)
    rng = np.random.default_rng(200 + seed)
    c, r, k = rng.uniform(35, 65, 2), rng.uniform(15, 35), rng.uniform(0.3, 3.0)
    got = jm.local_scale(mesh, center=c, radius=r, amplitude=k).rest
    np.testing.assert_allclose(np.asarray(got), np_eq6(mesh, c, r, k), rtol=1e-12)
    s = rng.uniform(0.5, 2.0)
    np.testing.assert_allclose(np.asarray(jm.scale(mesh, factor=s).rest), s * np.asarray(mesh.rest), rtol=1e-14)


@pytest.mark.parametrize("k", [0.6, 1.7])
def test_eq7_8_bend_matches_numpy(k):
    # a curved, jittered ladder: no ties in the closest medial segment, both sides populated
    mesh = perturbed(arch(n_medial=9, length=90.0, width=20.0, bend=1.0, center=C, dtype="float64"), 0.7, 3)
    c = np.asarray(mesh.x[4]) + np.array([3.0, -2.0])
    got = jm.bend(mesh, center=c, radius=30.0, amplitude=k).rest
    want = np_eq7_8(mesh, c, 30.0, k)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12)
    rest = np.asarray(mesh.rest)
    assert np.any(want > rest * 1.01) and np.any(want < rest * 0.99)  # both sides changed


def test_eq9_10_taper_matches_numpy():
    mesh = perturbed(arch(n_medial=9, length=90.0, width=20.0, bend=0.8, center=C, dtype="float64"), 0.7, 4)
    c, d = np.array([49.0, 52.0]), np.array([0.3, 1.0])
    got = jm.taper(mesh, center=c, radius=35.0, amplitude=1.8, direction=d).rest
    np.testing.assert_allclose(np.asarray(got), np_eq9_10(mesh, c, 35.0, 1.8, d), rtol=1e-12)
    # default direction: the local medial tangent at C (closest segment, from medial[0] to medial[-1])
    med = np.asarray(mesh.x[mesh.medial])
    _, _, _, _, t = np_closest_on_polyline(c, med)
    got = jm.taper(mesh, center=c, radius=35.0, amplitude=1.8).rest
    np.testing.assert_allclose(np.asarray(got), np_eq9_10(mesh, c, 35.0, 1.8, t), rtol=1e-12)


def _ops(c, r=20.0):
    return {
        "bulge": lambda m, k: jm.bulge(m, center=c, radius=r, amplitude=k),
        "stretch": lambda m, k: jm.stretch(m, center=c, radius=r, amplitude=k, direction=(0.2, 1.0)),
        "local_scale": lambda m, k: jm.local_scale(m, center=c, radius=r, amplitude=k),
        "bend": lambda m, k: jm.bend(m, center=c, radius=r, amplitude=k),
        "taper": lambda m, k: jm.taper(m, center=c, radius=r, amplitude=k),
    }


@pytest.mark.parametrize("name", list(_ops(C)))
def test_springs_outside_every_region_are_untouched(rib, name):
    c = np.asarray(rib.x[rib.medial[2]])
    out = _ops(c, 12.0)[name](rib, 1.7)
    inside = np.asarray(jm.operators.region_mask(rib, c, 12.0))
    assert 0 < inside.sum() < len(inside)
    np.testing.assert_array_equal(np.asarray(out.rest)[~inside], np.asarray(rib.rest)[~inside])  # bit for bit
    assert np.any(np.asarray(out.rest)[inside] != np.asarray(rib.rest)[inside])
    # pure: the input is not modified, and nothing but the rest lengths changes
    np.testing.assert_array_equal(np.asarray(out.x), np.asarray(rib.x))
    assert out.layout == rib.layout and out.springs is rib.springs


def test_region_rule_one_endpoint_inside_and_clamp_beyond_r():
    # spring 0: node 0 inside the region, midpoint outside R -> affected, but (1 - d/R) clamps to 0;
    # spring 1: both nodes outside -> untouched; spring 2: midpoint inside -> changed.
    x = [[0.0, 9.0], [0.0, 30.0], [0.0, 40.0], [0.0, 60.0], [0.0, -3.0], [0.0, 5.0]]
    mesh = jm.mesh.make_mesh(x, [[0, 1], [2, 3], [4, 5]], kind=0, medial=range(6), dtype="float64")
    out = jm.bulge(mesh, center=(0.0, 0.0), radius=10.0, amplitude=2.0)
    assert np.asarray(jm.operators.region_mask(mesh, (0.0, 0.0), 10.0)).tolist() == [True, False, True]
    np.testing.assert_array_equal(np.asarray(out.rest)[:2], np.asarray(mesh.rest)[:2])
    # spring 2: midpoint at d = 1, pointing radially (theta = 0): factor (1 - 1/10)(2 - 1) + 1
    np.testing.assert_allclose(float(out.rest[2]), 1.9 * 8.0, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# Differentiability
# ---------------------------------------------------------------------------------------------
def _fd_check(fun, args, rng, eps=1e-6, rtol=1e-5):
    grads = jax.grad(fun, argnums=tuple(range(len(args))))(*args)
    for a, (arg, g) in enumerate(zip(args, grads)):
        assert bool(jnp.all(jnp.isfinite(g))), a
        d = rng.normal(size=np.shape(arg))
        plus, minus = list(args), list(args)
        plus[a] = arg + eps * d
        minus[a] = arg - eps * d
        fd = (fun(*plus) - fun(*minus)) / (2 * eps)
        np.testing.assert_allclose(float(np.sum(np.asarray(g) * d)), float(fd), rtol=rtol, atol=1e-9)


def test_grad_matches_finite_differences():
    mesh = perturbed(jm.ribbon(n_medial=9, length=80.0, width=16.0, center=C, dtype="float64"), 0.8, 5)
    w = jnp.asarray(np.random.default_rng(6).normal(size=mesh.rest.shape))
    rng = np.random.default_rng(7)
    c0, r0 = jnp.array([51.3, 47.9]), jnp.asarray(21.7)
    d0 = jnp.array([0.4, 1.0])

    def loss(op):
        return lambda *a: jnp.sum(w * op(*a).rest)

    _fd_check(loss(lambda c, r, k: jm.bulge(mesh, center=c, radius=r, amplitude=k)), (c0, r0, 1.6), rng)
    _fd_check(loss(lambda c, r, k: jm.local_scale(mesh, center=c, radius=r, amplitude=k)), (c0, r0, 0.7), rng)
    _fd_check(loss(lambda c, r, k, d: jm.stretch(mesh, center=c, radius=r, amplitude=k, direction=d)),
              (c0, r0, 1.6, d0), rng)
    _fd_check(loss(lambda c, r, k, d: jm.taper(mesh, center=c, radius=r, amplitude=k, direction=d)),
              (c0, 34.1, 1.6, d0), rng)
    _fd_check(loss(lambda c, r, k: jm.taper(mesh, center=c, radius=r, amplitude=k)), (c0, 34.1, 0.6), rng)
    _fd_check(loss(lambda c, r, k: jm.bend(mesh, center=c, radius=r, amplitude=k)), (c0, r0, 1.6), rng)


def test_grad_finite_for_exactly_parallel_springs(rib):
    # a straight ribbon with C on its axis: stretch and boundary springs are exactly parallel to L and D
    def loss(c, r, k, d):
        out = jm.stretch(jm.bulge(rib, center=c, radius=r, amplitude=k), center=c, radius=r, amplitude=k,
                         direction=d)
        out = jm.bend(jm.taper(out, center=c, radius=r, amplitude=k), center=c, radius=r, amplitude=k)
        return jnp.sum(out.rest**2)

    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(jnp.asarray(C), 25.0, 1.5, jnp.array([0.0, 1.0]))
    for g in grads:
        assert bool(jnp.all(jnp.isfinite(g)))
    assert float(jnp.abs(grads[2])) > 0


def test_jit_vmap_and_dtype(rib):
    amps = jnp.array([0.5, 1.0, 1.5, 2.0])
    batch = jax.vmap(lambda k: jm.bulge(rib, center=C, radius=20.0, amplitude=k).rest)(amps)
    for a, row in zip(amps, batch):
        np.testing.assert_allclose(np.asarray(row), np.asarray(jm.bulge(rib, center=C, radius=20.0,
                                                                        amplitude=float(a)).rest), rtol=1e-14)
    np.testing.assert_array_equal(np.asarray(batch[1]), np.asarray(rib.rest))  # K = 1 is the identity
    jitted = jax.jit(lambda m, c: jm.bend(m, center=c, radius=20.0, amplitude=1.4))
    np.testing.assert_allclose(np.asarray(jitted(rib, jnp.asarray(C)).rest),
                               np.asarray(jm.bend(rib, center=C, radius=20.0, amplitude=1.4).rest), rtol=1e-14)
    r32 = jm.ribbon(n_medial=9, length=80.0, width=16.0, center=C, dtype="float32")
    for name, op in _ops(C).items():
        assert op(r32, 1.5).rest.dtype == jnp.float32, name


def test_operators_compose_as_functions(rib):
    c2 = np.asarray(rib.x[rib.medial[6]])
    t = jm.taper(rib, center=C, radius=45.0, amplitude=1.4)
    tb = jm.bulge(t, center=c2, radius=15.0, amplitude=1.5)
    tbb = jm.bend(tb, center=C, radius=20.0, amplitude=1.3)
    # each operator multiplies the rest lengths left by the previous one, on the same geometry
    f = [np.asarray(op(rib).rest) / np.asarray(rib.rest) for op in (
        lambda m: jm.taper(m, center=C, radius=45.0, amplitude=1.4),
        lambda m: jm.bulge(m, center=c2, radius=15.0, amplitude=1.5),
        lambda m: jm.bend(m, center=C, radius=20.0, amplitude=1.3))]
    np.testing.assert_allclose(np.asarray(tbb.rest), np.asarray(rib.rest) * f[0] * f[1] * f[2], rtol=1e-12)
    assert len({tuple(np.round(fi, 9)) for fi in f}) == 3


# ---------------------------------------------------------------------------------------------
# Bad input and extreme amplitudes
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(radius=0.0), r"radius=0.0 must be > 0"),
        (dict(radius=-3.0), r"radius=-3.0 must be > 0"),
        (dict(amplitude=0.0), r"amplitude=0.0 must be > 0"),
        (dict(amplitude=-1.0), r"amplitude=-1.0 must be > 0"),
        (dict(amplitude=float("nan")), r"amplitude=nan must be finite"),
        (dict(radius=float("inf")), r"radius=inf must be finite"),
        (dict(center=(float("nan"), 1.0)), r"center=\[nan, 1.0\] must be finite"),
        (dict(center=(1.0, 2.0, 3.0)), r"center must be a \(row, col\) point of shape \(2,\)"),
    ],
)
@pytest.mark.parametrize("name", ["bulge", "stretch", "local_scale", "bend", "taper"])
def test_bad_input_raises(rib, name, kw, match):
    args = dict(center=C, radius=10.0, amplitude=1.5)
    if name == "stretch":
        args["direction"] = (0.0, 1.0)
    args.update(kw)
    with pytest.raises(ValueError, match=f"{name}: {match}"):
        getattr(jm, name)(rib, **args)


def test_bad_direction_scale_and_mesh(rib):
    with pytest.raises(ValueError, match=r"stretch: direction=\[0.0, 0.0\] is a zero vector"):
        jm.stretch(rib, center=C, radius=10.0, amplitude=1.5, direction=(0.0, 0.0))
    with pytest.raises(ValueError, match=r"taper: direction=\[0.0, 0.0\] is a zero vector"):
        jm.taper(rib, center=C, radius=10.0, amplitude=1.5, direction=(0.0, 0.0))
    with pytest.raises(ValueError, match=r"taper: direction=\[nan, 1.0\] must be finite"):
        jm.taper(rib, center=C, radius=10.0, amplitude=1.5, direction=(float("nan"), 1.0))
    for bad in (0.0, -2.0, float("nan")):
        with pytest.raises(ValueError, match=r"scale: factor=.* must be"):
            jm.scale(rib, factor=bad)
    nan_mesh = dataclasses.replace(rib, x=rib.x.at[0, 0].set(jnp.nan))
    with pytest.raises(ValueError, match=r"bulge: mesh.x contains NaN"):
        jm.bulge(nan_mesh, center=C, radius=10.0, amplitude=1.5)
    with pytest.raises(ValueError, match=r"bulge expects a jm.Mesh"):
        jm.bulge(np.zeros((3, 2)), center=C, radius=10.0, amplitude=1.5)
    with pytest.raises(TypeError):
        jm.bulge(rib, C, 10.0, 1.5)  # keyword-only


@pytest.mark.parametrize("k", [0.01, 0.05, 20.0, 100.0])
def test_extreme_amplitudes_keep_rest_lengths_finite_and_positive(rib, k):
    lo, hi = min(k, 1 / k), max(k, 1 / k)
    for name, op in _ops(C, 30.0).items():
        ratio = np.asarray(op(rib, k).rest) / np.asarray(rib.rest)
        assert np.all(np.isfinite(ratio)) and ratio.min() > 0, name
        assert ratio.min() >= lo * (1 - 1e-12) and ratio.max() <= hi * (1 + 1e-12), name
        assert not np.allclose(ratio, 1.0), name
    s = jm.scale(rib, factor=k).rest
    assert np.all(np.isfinite(np.asarray(s))) and float(s.min()) > 0


def _equilibrium(mesh, target, **kw):
    out, info = jm.actuate(mesh, target, dt=0.05, steps=STEPS, kv=0.5, return_info=True, **kw)
    assert float(info.max_speed) < 1e-3
    return out


@pytest.mark.parametrize("k", [0.01, 100.0])
@pytest.mark.parametrize("name", ["bend", "taper"])
def test_extreme_bend_and_taper_reach_finite_equilibrium(rib, name, k):
    target = _ops(C, 30.0)[name](rib, k)
    out = _equilibrium(rib, target)
    assert np.all(np.isfinite(np.asarray(out.x)))
    # an equilibrium: the internal forces (eq. 2) nearly vanish
    f = internal_forces(out, out.x.T, jnp.zeros_like(out.x.T))
    assert float(jnp.max(jnp.abs(f))) < 1e-2
    assert np.max(np.abs(np.asarray(out.x) - np.asarray(rib.x))) > 1.0  # it did deform


# ---------------------------------------------------------------------------------------------
# Geometry of the equilibrium after actuation
# ---------------------------------------------------------------------------------------------
def _widths(mesh):
    return np.linalg.norm(np.asarray(mesh.x[mesh.left]) - np.asarray(mesh.x[mesh.right]), axis=1)


def _turning(mesh):
    """Total signed turning of the medial tangent, radians (counterclockwise as displayed > 0)."""
    med = np.asarray(mesh.x[mesh.medial])
    t = np.diff(med, axis=0)
    cross = t[:-1, 0] * t[1:, 1] - t[:-1, 1] * t[1:, 0]
    return float(np.sum(np.arctan2(cross, np.sum(t[:-1] * t[1:], axis=1))))


def test_bulge_widens_for_k_above_one_and_narrows_below(rib):
    mid = rib.layout.n_medial // 2  # the medial node at C
    w0 = _widths(rib)[mid]
    fat = _equilibrium(rib, jm.bulge(rib, center=C, radius=24.0, amplitude=1.6))
    thin = _equilibrium(rib, jm.bulge(rib, center=C, radius=24.0, amplitude=0.6))
    assert _widths(fat)[mid] > 1.1 * w0
    assert _widths(thin)[mid] < 0.9 * w0
    # localized: the ends barely change width
    assert abs(_widths(fat)[0] - w0) < 0.1 * (_widths(fat)[mid] - w0) + 0.5


def test_bend_curves_toward_shortened_side_and_inverse_amplitude_mirrors(rib):
    up = _equilibrium(rib, jm.bend(rib, center=C, radius=25.0, amplitude=1.5))
    down = _equilibrium(rib, jm.bend(rib, center=C, radius=25.0, amplitude=1 / 1.5))
    assert abs(_turning(rib)) < 1e-9
    # K > 1 lengthens the left (-row) side and shortens the right: the tangent turns toward the right,
    # i.e. clockwise as displayed, and the centre of curvature is on the right (+row) side
    assert _turning(up) < -0.3
    med = np.asarray(up.x[up.medial])
    chord_mid = 0.5 * (med[0] + med[-1])
    assert med[len(med) // 2, 0] < chord_mid[0] - 2.0  # the middle bows to the left (away from the centre)
    # 1/K: the mirror image about the original medial axis (row = C[0])
    mirror = np.asarray(down.x).copy()
    mirror[:, 0] = 2 * C[0] - mirror[:, 0]
    swap = np.concatenate([np.asarray(rib.medial), np.asarray(rib.right), np.asarray(rib.left)])
    np.testing.assert_allclose(mirror[swap], np.asarray(up.x), atol=1e-6)
    assert _turning(down) == pytest.approx(-_turning(up), abs=1e-6)


@pytest.mark.parametrize("k", [1.6, 0.6])
def test_taper_width_profile_is_monotone_across_the_region(rib, k):
    out = _equilibrium(rib, jm.taper(rib, center=C, radius=45.0, amplitude=k))
    w = _widths(out)
    step = np.diff(w)  # along the medial axis = +D, the default direction
    assert np.all(step > 0.05) if k > 1 else np.all(step < -0.05), w
    assert (w[-1] / w[0] > 1.5) if k > 1 else (w[0] / w[-1] > 1.5)


# ---------------------------------------------------------------------------------------------
# Actuation
# ---------------------------------------------------------------------------------------------
def test_actuate_targets_ramp_and_trajectory(rib):
    op = lambda m: jm.local_scale(m, center=C, radius=20.0, amplitude=1.4)  # noqa: E731
    target = op(rib)
    a = jm.actuate(rib, target, steps=STEPS)
    b = jm.actuate(rib, op, steps=STEPS)
    c = jm.actuate(rib, target.rest, steps=STEPS)
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(c.x))
    np.testing.assert_array_equal(np.asarray(a.rest), np.asarray(target.rest))
    # a ramp spreads the change: same equilibrium, gentler motion, nothing moves before it starts
    ramped, info = jm.actuate(rib, target, steps=STEPS, ramp=20.0, start=5.0, record_every=20, return_info=True)
    _, step_info = jm.actuate(rib, target, steps=STEPS, record_every=20, return_info=True)
    np.testing.assert_allclose(np.asarray(ramped.x), np.asarray(a.x), atol=1e-5)
    traj, times = np.asarray(info.trajectory), np.asarray(info.times)
    assert traj.shape == (STEPS // 20 + 1, rib.n_nodes, 2)
    np.testing.assert_array_equal(traj[times <= 5.0], np.broadcast_to(np.asarray(rib.x), traj[times <= 5.0].shape))

    def peak_speed(tr):
        return np.max(np.linalg.norm(np.diff(tr, axis=0), axis=-1)) / (20 * 0.05)

    assert peak_speed(traj) < 0.5 * peak_speed(np.asarray(step_info.trajectory))


def test_actuate_warns_when_not_at_equilibrium_and_checks_input(rib):
    target = jm.bend(rib, center=C, radius=25.0, amplitude=1.5)
    with pytest.warns(RuntimeWarning, match=r"not at equilibrium after 50 steps"):
        jm.actuate(rib, target, steps=50)
    with pytest.warns(RuntimeWarning, match=r"the ramp ends at t=50"):
        jm.actuate(rib, target, steps=50, ramp=50.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jm.actuate(rib, target, steps=50, tol=None)  # the check is off
    with pytest.raises(ValueError, match=r"target rest lengths have shape \(3,\)"):
        jm.actuate(rib, jnp.ones(3))
    with pytest.raises(ValueError, match=r"ramp=-1.0 must be finite and >= 0"):
        jm.actuate(rib, target, ramp=-1.0)
    with pytest.raises(ValueError, match=r"operator returned ndarray"):
        jm.actuate(rib, lambda m: np.ones(3))


# ---------------------------------------------------------------------------------------------
# Command line and figure script
# ---------------------------------------------------------------------------------------------
def test_deform_cli_writes_mesh_and_figure(tmp_path, capsys, rib):
    from jaxmesh.cli import main

    shape = ["--n-medial", "13", "--length", "80", "--width", "24", "--steps", str(STEPS)]
    ops = ["--op", "bulge at=0.5 radius=24 amplitude=1.6", "--op", "bend center=128,128 radius=25 amplitude=1.3"]
    assert main(["deform", *shape, *ops, "--compose", "--out", str(tmp_path / "c")]) == 0
    assert "wrote" in capsys.readouterr().out
    got = jm.load_mesh(tmp_path / "c" / "mesh.json")
    base = jm.ribbon(n_medial=13, length=80.0, width=24.0)
    target = jm.bend(jm.bulge(base, center=(128.0, 128.0), radius=24.0, amplitude=1.6), center=(128.0, 128.0),
                     radius=25.0, amplitude=1.3)
    want = jm.actuate(base, target, steps=STEPS, ramp=20.0)
    np.testing.assert_allclose(np.asarray(got.x), np.asarray(want.x), atol=1e-9)
    np.testing.assert_allclose(np.asarray(got.rest), np.asarray(target.rest), rtol=1e-12)
    assert (tmp_path / "c" / "deform.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # sequential (default): the second operator acts on the first one's equilibrium
    assert main(["deform", *shape, *ops, "--out", str(tmp_path / "s")]) == 0
    seq = jm.load_mesh(tmp_path / "s" / "mesh.json")
    assert np.max(np.abs(np.asarray(seq.x) - np.asarray(got.x))) > 0.1
    # from a mesh.json, and bad input: one line, exit status 2, nothing written
    assert main(["deform", "--mesh", str(tmp_path / "s" / "mesh.json"), "--steps", str(STEPS), "--op",
                 "scale factor=0.8", "--out", str(tmp_path / "m")]) == 0
    assert jm.load_mesh(tmp_path / "m" / "mesh.json").rest[0] == pytest.approx(0.8 * float(seq.rest[0]))
    capsys.readouterr()
    for bad, msg in [("bulge radius=4 amplitude=2", "missing center (or at)"),
                     ("bulge at=0.5 radius=-4 amplitude=2", "bulge: radius=-4.0 must be > 0"),
                     ("twist at=0.5", "unknown operator 'twist'"),
                     ("stretch at=0.5 radius=4 amplitude=2 direction=1", "direction takes 2 numbers")]:
        assert main(["deform", *shape, "--op", bad, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1, err
    assert not (tmp_path / "bad").exists()


def test_figure_script_quick(tmp_path):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "figures_operators.py"
    spec = importlib.util.spec_from_file_location("figures_operators", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    for name in ["fig8_operators.png", "fig8_more_operators.png", "bend_curvature.png", "fig5_coefficient_map.png",
                 "fig10_force_fields.png", "fig11_affine.png"]:
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG", name
    assert "| bend (R=50) |" in (tmp_path / "safe_range.md").read_text()
