"""Image potential and forces (paper eq. 3): C1 sampling, normalisation, polarity."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from skimage.filters import gaussian

import jaxmesh as jm
from jaxmesh.image import (
    EdgeForce,
    ImageField,
    PolarityEdgeForce,
    PolygonEdgeForce,
    estimate_polarity,
    image_potential,
    intensity_field,
    normalize_image,
)

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64


def _keys_np(x):
    """Keys cubic convolution kernel (a = -1/2) and its derivative, plain numpy."""
    ax = np.abs(x)
    k = np.where(ax <= 1, 1.5 * ax**3 - 2.5 * ax**2 + 1, np.where(ax < 2, -0.5 * ax**3 + 2.5 * ax**2 - 4 * ax + 2, 0))
    dk = np.where(ax <= 1, 4.5 * ax**2 - 5 * ax, np.where(ax < 2, -1.5 * ax**2 + 5 * ax - 4, 0)) * np.sign(x)
    return k, dk


def _np_interp_grad(img, p):
    """Value and gradient of the Keys interpolant of img at (row, col) p, plain numpy (interior points)."""
    r, c = p
    r0, c0 = int(np.floor(r)), int(np.floor(c))
    val, gr, gc = 0.0, 0.0, 0.0
    for a in range(r0 - 1, r0 + 3):
        kr, dkr = _keys_np(r - a)
        for b in range(c0 - 1, c0 + 3):
            kc, dkc = _keys_np(c - b)
            val += img[a, b] * kr * kc
            gr += img[a, b] * dkr * kc
            gc += img[a, b] * kr * dkc
    return val, np.array([gr, gc])


@pytest.fixture
def blob():
    rr, cc = np.mgrid[:64, :80]
    img = ((rr - 30) ** 2 / 15**2 + (cc - 40) ** 2 / 22**2 < 1).astype(float)
    return img + 0.05 * np.random.default_rng(0).normal(size=img.shape)


def test_interpolation_exact_on_grid_and_for_quadratics():
    rr, cc = np.mgrid[:20, :24].astype(float)
    f = 0.3 * rr**2 - 0.2 * rr * cc + 0.1 * cc**2 + rr - 2 * cc + 3
    field = ImageField.from_arrays(f, dtype="float64")
    grid = np.stack([rr.ravel(), cc.ravel()], 1)
    np.testing.assert_allclose(np.asarray(field.value(grid)), f.ravel(), atol=1e-10)
    pts = np.random.default_rng(1).uniform(2, 17, size=(50, 2))
    exact = 0.3 * pts[:, 0] ** 2 - 0.2 * pts[:, 0] * pts[:, 1] + 0.1 * pts[:, 1] ** 2 + pts[:, 0] - 2 * pts[:, 1] + 3
    np.testing.assert_allclose(np.asarray(field.value(pts)), exact, atol=1e-9)  # Keys reproduces quadratics


def test_sampling_a_channel_slice_interpolates_each_channel_on_its_own():
    rng = np.random.default_rng(3)
    chans = [rng.normal(size=(18, 21)) for _ in range(3)]
    field = ImageField.from_arrays(*chans, dtype="float64")
    pts = rng.uniform(1.5, 15.5, size=(30, 2))  # interior: the numpy interpolant reads a 4 x 4 patch
    every = np.asarray(field.sample(pts))
    for sl in (slice(1, 3), slice(0, 1), slice(2, 3)):
        np.testing.assert_allclose(np.asarray(field.sample(pts, sl)), every[sl], rtol=1e-12, atol=1e-12)
    for k in range(3):  # against the plain-numpy Keys interpolant of that channel alone
        ref = np.array([_np_interp_grad(chans[k], p)[0] for p in pts])
        np.testing.assert_allclose(np.asarray(field.value(pts, k)), ref, rtol=1e-9, atol=1e-9)

def test_interpolant_is_c1_and_autodiff_matches_fd(blob):
    field = image_potential(blob, sigma=1.5, dtype="float64")
    for k in (20.0, 33.0):
        p_lo, p_hi = np.array([k - 1e-9, 41.3]), np.array([k + 1e-9, 41.3])
        g_lo, g_hi = np.asarray(field.gradient(p_lo)), np.asarray(field.gradient(p_hi))
        np.testing.assert_allclose(g_lo, g_hi, atol=1e-6)  # continuous derivative across the pixel edge
    pts = np.random.default_rng(2).uniform(5, 55, size=(20, 2))
    g = np.asarray(field.gradient(pts))
    eps = 1e-6
    for d in range(2):
        e = np.zeros(2)
        e[d] = eps
        fd = (np.asarray(field.value(pts + e)) - np.asarray(field.value(pts - e))) / (2 * eps)
        np.testing.assert_allclose(g[:, d], fd, rtol=1e-5, atol=1e-7)


def test_edge_force_is_eq3_against_numpy(blob):
    sigma, k_ext = 2.0, 3.0
    mesh = jm.ribbon(n_medial=6, length=40.0, width=20.0, center=(30.0, 40.0), dtype="float64")
    field = image_potential(blob, sigma=sigma, dtype="float64")
    term = EdgeForce.create(field, mesh, k_ext=k_ext)
    f = np.asarray(term(mesh.x.T, mesh.v.T, 0.0, mesh)).T
    # independent numpy: normalise, smooth, |grad|, divide by the 99th percentile, Keys-interpolate grad P
    lo, hi = np.percentile(blob, [0.5, 99.5])
    a = np.clip((blob - lo) / (hi - lo), 0, 1)
    s = gaussian(a, sigma=sigma, mode="nearest", preserve_range=True)
    gr, gc = np.gradient(s)
    p = np.hypot(gr, gc)
    p /= np.percentile(p, 99.0)
    nodes = set(np.asarray(mesh.left).tolist() + np.asarray(mesh.right).tolist() +
                [int(mesh.medial[0]), int(mesh.medial[-1])])
    for i in range(mesh.n_nodes):
        if i in nodes:
            _, g = _np_interp_grad(p, np.asarray(mesh.x[i]))
            np.testing.assert_allclose(f[i], k_ext * g, rtol=1e-7, atol=1e-9)
        else:
            np.testing.assert_array_equal(f[i], 0.0)  # only boundary nodes and the tips feel the image


def test_normalisation_contrast_and_bit_depth(blob):
    base = image_potential(blob, sigma=2.0, dtype="float64")
    u16 = np.round((blob - blob.min()) / np.ptp(blob) * 60000 + 1000).astype(np.uint16)
    other = image_potential(u16, sigma=2.0, dtype="float64")
    pts = np.random.default_rng(3).uniform(5, 55, size=(30, 2))
    np.testing.assert_allclose(np.asarray(other.value(pts)), np.asarray(base.value(pts)), atol=2e-3)
    inv = image_potential(-3.0 * blob + 7, sigma=2.0, dtype="float64")  # contrast inversion keeps |grad|
    np.testing.assert_allclose(np.asarray(inv.value(pts)), np.asarray(base.value(pts)), atol=2e-3)


def test_constant_image_gives_zero_force_no_nan():
    field = image_potential(np.full((32, 32), 7.0), sigma=2.0)
    mesh = jm.ribbon(n_medial=5, length=20.0, width=8.0, center=(16.0, 16.0))
    for term in (EdgeForce.create(field, mesh), PolygonEdgeForce.create(field, mesh),
                 PolarityEdgeForce.create(intensity_field(np.full((32, 32), 7.0)), mesh)):
        f = term(mesh.x.T, mesh.v.T, 0.0, mesh)
        assert bool(jnp.all(f == 0.0))


def test_polygon_force_is_gradient_of_energy(blob):
    mesh = jm.ribbon(n_medial=6, length=40.0, width=20.0, center=(30.0, 40.0), dtype="float64")
    term = PolygonEdgeForce.create(image_potential(blob, sigma=2.0, dtype="float64"), mesh, k_ext=2.0)
    assert int(term.samples.a.shape[0]) >= 0.9 * float(np.sum(np.linalg.norm(np.diff(
        np.asarray(mesh.boundary_polygon()), axis=0, append=np.asarray(mesh.boundary_polygon())[:1]), axis=1)))
    x = mesh.x.T
    f = np.asarray(term(x, mesh.v.T, 0.0, mesh))
    d = np.random.default_rng(4).normal(size=x.shape)
    eps = 1e-6
    fd = (float(term.energy(x + eps * d)) - float(term.energy(x - eps * d))) / (2 * eps)
    np.testing.assert_allclose(-np.sum(f * d), fd, rtol=1e-5)


def _band(invert=False):
    rr, _ = np.mgrid[:80, :120]
    img = (np.abs(rr - 40) <= 6).astype(float)  # bright band, half-width 6 px (edges at 33.5 / 46.5)
    return 1.0 - img if invert else img


@pytest.mark.parametrize("invert", [False, True])
def test_polarity_energy_is_lowest_at_the_true_edge(invert):
    img = _band(invert)
    field = intensity_field(img, sigma=1.5, dtype="float64")
    pol = estimate_polarity(img, _band(False) > 0.5)
    assert pol == (-1.0 if invert else 1.0)
    widths = np.arange(2.0, 26.0, 1.0)

    def ribbon(w):
        return jm.ribbon(n_medial=9, length=80.0, width=w, center=(40.0, 60.0), dtype="float64")

    # one fixed (parametric) sampling, moved with the nodes, as during a simulation
    right = PolarityEdgeForce.create(field, ribbon(13.0), polarity=pol)
    wrong = PolarityEdgeForce.create(field, ribbon(13.0), polarity=-pol)
    e_right = [float(right.energy(ribbon(w).x.T)) for w in widths]
    e_wrong = [float(wrong.energy(ribbon(w).x.T)) for w in widths]
    assert abs(widths[int(np.argmin(e_right))] - 13.0) <= 1.0, e_right  # the band is 13 px wide (rows 34..46)
    assert abs(widths[int(np.argmax(e_wrong))] - 13.0) <= 1.0  # the wrong polarity makes the edge a maximum


def test_image_forces_pull_a_ribbon_onto_a_band():
    img = _band()
    mesh = jm.ribbon(n_medial=9, length=80.0, width=8.0, center=(40.0, 60.0), dtype="float64")
    term = PolarityEdgeForce.create(intensity_field(img, sigma=1.5, dtype="float64"), mesh, polarity=1.0,
                                    k_ext=20.0)
    soft = dataclasses.replace(mesh, ks=mesh.ks * 0.2)
    out = jm.simulate(soft, dt=0.05, steps=3000, kv=1.0, forces=(term,))
    w = np.abs(np.asarray(out.x[out.left, 0]) - np.asarray(out.x[out.right, 0]))[2:-2]
    assert np.all(np.abs(w - 13.0) < 1.5), w


@pytest.mark.parametrize(
    "img, match",
    [
        (np.full((10, 10), np.nan), "NaN/inf pixels"),
        (np.zeros((3, 3)), "at least 4 x 4"),
        (np.zeros((4, 4, 4, 4)), "expected a 2-D"),
        (np.array([["a"] * 5] * 5), "dtype"),
    ],
)
def test_bad_images(img, match):
    with pytest.raises(ValueError, match=match):
        image_potential(img)


def test_bad_sigma_and_mask():
    with pytest.raises(ValueError, match="sigma=-1"):
        image_potential(np.zeros((8, 8)), sigma=-1)
    with pytest.raises(ValueError, match="empty"):
        estimate_polarity(np.zeros((8, 8)), np.zeros((8, 8), bool))
    assert float(normalize_image(np.full((8, 8), 3.0)).max()) == 0.0


def test_field_is_a_pytree_usable_under_jit_and_grad(blob):
    field = image_potential(blob, sigma=2.0, dtype="float64")
    f = jax.jit(lambda fld, p: jnp.sum(fld.value(p)))
    pts = jnp.asarray([[30.0, 40.0], [10.0, 10.0]])
    assert np.isfinite(float(f(field, pts)))
    g = jax.grad(lambda p: jnp.sum(field.value(p)))(pts)
    assert g.shape == pts.shape


def test_bucket_ladder_holds_every_size_with_at_most_half_again_of_padding():
    """The default buckets: the smallest of 32 * {1, 1.5, 2, 3, 4, 6, ...} that holds n, so 1 mm and 2 mm
    slices of one head share a few programs; an integer bucket rounds up to its multiples."""
    from jaxmesh.image.field import bucket_size

    sizes = np.arange(1, 2000)
    got = np.array([bucket_size(n) for n in sizes])
    assert np.all(got >= sizes) and np.all(np.diff(got) >= 0)
    assert np.all(got[31:] <= 1.5 * sizes[31:])  # above the smallest bucket, at most 50 % padding
    ladder = sorted(set(got.tolist()))
    assert ladder[:8] == [32, 48, 64, 96, 128, 192, 256, 384]
    assert bucket_size(176) == bucket_size(189) == 192 and bucket_size(224) == bucket_size(233) == 256
    assert [bucket_size(n, 1) for n in (1, 45, 70)] == [1, 45, 70] and bucket_size(45, 32) == 64
    with pytest.raises(ValueError, match="bucket=0"):
        bucket_size(10, 0)


def test_bucketed_field_equals_the_unpadded_one():
    """Padding a field to its bucket size changes no value, gradient or stiffness bound, and two images of one
    bucket share the compiled sampler."""
    import jax

    from jaxmesh.image.field import ImageField

    rng = np.random.default_rng(3)
    img = rng.normal(size=(45, 70))
    exact = ImageField.from_arrays(img, bucket=1, dtype="float64")
    padded = ImageField.from_arrays(img, dtype="float64")
    assert padded.data.shape == (1, 48 + 4, 96 + 4) and exact.data.shape == (1, 49, 74)
    assert padded.shape == exact.shape == (45, 70)
    pts = jnp.asarray(rng.uniform([-3.0, -3.0], [48.0, 73.0], size=(200, 2)))  # inside, on and past the border
    np.testing.assert_allclose(np.asarray(padded.value(pts)), np.asarray(exact.value(pts)), atol=1e-12)
    np.testing.assert_allclose(np.asarray(padded.gradient(pts)), np.asarray(exact.gradient(pts)), atol=1e-12)
    for a, b in zip(padded.derivative_bounds(), exact.derivative_bounds()):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    f = jax.jit(lambda field, p: field.value(p))
    f(padded, pts)
    other = ImageField.from_arrays(rng.normal(size=(40, 81)), dtype="float64")  # the same 48 x 96 bucket
    n = f._cache_size()
    f(other, pts)
    assert f._cache_size() == n
