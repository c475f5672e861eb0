"""Affine transforms: by forces (paper sec. 3.3, Figs. 10-11) and direct, differentiable pose transforms."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import perturbed

import jaxmesh as jm
from jaxmesh.geometry import transform_points
from jaxmesh.pose import lowest_mode
from jaxmesh.simulate import internal_forces

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64

# one compiled program for every rotation below (the step count and recording are static)
ROT = dict(duration=40.0, settle=40.0, dt=0.05, record_every=40, return_info=True)


@pytest.fixture(scope="module")
def rib():
    return jm.ribbon(n_medial=7, length=60.0, width=16.0, center=(50.0, 50.0), dtype="float64")


def np_area(poly):
    p = np.asarray(poly)
    return 0.5 * abs(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - p[:, 1] * np.roll(p[:, 0], -1)))


def np_rotation_angle(x0, x1, m=None):
    """Least-squares rotation from x0 to x1 about their (mass-weighted) centroids, CCW as displayed > 0."""
    m = np.ones(len(x0)) if m is None else m
    a = x0 - (m[:, None] * x0).sum(0) / m.sum()
    b = x1 - (m[:, None] * x1).sum(0) / m.sum()
    # display coordinates (x = col, y = -row): the usual counterclockwise cross product
    ax, ay, bx, by = a[:, 1], -a[:, 0], b[:, 1], -b[:, 0]
    return float(np.arctan2(np.sum(m * (ax * by - ay * bx)), np.sum(m * (ax * bx + ay * by))))


# ---------------------------------------------------------------------------------------------
# Through forces
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("angle", [np.pi / 2, -np.pi / 3])
def test_rotation_by_forces_reaches_angle_and_keeps_lengths(rib, angle):
    out, info = jm.pose.rotate_by_forces(rib, angle, **ROT)
    x0, x1 = np.asarray(rib.x), np.asarray(out.x)
    assert np_rotation_angle(x0, x1) == pytest.approx(angle, abs=0.01)
    strain = np.abs(np.asarray(out.lengths()) / np.asarray(rib.rest) - 1)
    assert strain.max() < 0.02
    np.testing.assert_allclose(x1.mean(0), x0.mean(0), atol=1e-6)  # about the centre of mass
    # every frame on the way: the angle moves in the requested sense only, and lengths hold within 2 %
    traj = np.asarray(info.trajectory)
    angles = np.unwrap([np_rotation_angle(x0, f) for f in traj])
    assert np.all(np.sign(angle) * np.diff(angles) > -1e-3)
    d = traj[:, np.asarray(rib.springs[:, 0])] - traj[:, np.asarray(rib.springs[:, 1])]
    assert np.max(np.abs(np.linalg.norm(d, axis=-1) / np.asarray(rib.rest) - 1)) < 0.02


def test_rotation_past_pi_keeps_its_sense(rib):
    out, info = jm.pose.rotate_by_forces(rib, 1.25 * np.pi, **ROT)
    x0 = np.asarray(rib.x)
    angles = np.unwrap([np_rotation_angle(x0, f) for f in np.asarray(info.trajectory)])
    assert angles[-1] == pytest.approx(1.25 * np.pi, abs=0.01)  # not the short way round (-0.75 pi)
    assert np.all(np.diff(angles) > -1e-3)


def test_translation_by_forces_moves_centroid_by_the_vector(rib):
    offset = np.array([12.5, -20.0])
    out, info = jm.pose.translate_by_forces(rib, offset, duration=10.0, settle=2.0, return_info=True)
    np.testing.assert_allclose(np.asarray(out.x).mean(0) - np.asarray(rib.x).mean(0), offset, atol=1e-8)
    np.testing.assert_allclose(np.asarray(out.x), np.asarray(rib.x) + offset, atol=1e-8)  # rigid
    assert float(info.max_speed) < 1e-8  # and it stopped there


@pytest.mark.parametrize("s", [1.5, 0.6])
def test_scale_multiplies_equilibrium_area_by_s_squared(rib, s):
    out = jm.actuate(rib, jm.scale(rib, factor=s), steps=2000)
    ratio = np_area(out.boundary_polygon()) / np_area(rib.boundary_polygon())
    assert ratio == pytest.approx(s * s, rel=0.02)
    np.testing.assert_allclose(np.asarray(out.lengths()), s * np.asarray(rib.rest), rtol=1e-4)


def test_rotation_with_scaling_by_forces(rib):
    out, _ = jm.pose.transform_by_forces(rib, angle=np.pi / 3, scale=1.4, **ROT)
    assert np_rotation_angle(np.asarray(rib.x), np.asarray(out.x)) == pytest.approx(np.pi / 3, abs=0.01)
    ratio = np_area(out.boundary_polygon()) / np_area(rib.boundary_polygon())
    assert ratio == pytest.approx(1.4**2, rel=0.02)
    np.testing.assert_allclose(np.asarray(out.rest), 1.4 * np.asarray(rib.rest), rtol=1e-12)


def test_force_fields_of_fig10(rib):
    x = perturbed(rib, 1.0, 2).x.T
    m = rib.mass
    c = np.asarray(jm.forces.center_of_mass(x, m))
    ref = x - c
    drive = jm.pose.RotationDrive(ref, jnp.asarray(1.0), jnp.asarray(10.0), jnp.asarray(0.5))
    f = np.asarray(drive(x, jnp.zeros_like(x), 2.0, rib))  # mid spin-up: alpha > 0
    r = np.asarray(ref)
    # normal to the line to the centre of mass, one (counterclockwise) sense, magnitude ~ |r|
    np.testing.assert_allclose(np.sum(f * r, axis=0), 0.0, atol=1e-10)
    ccw = r[1] * (-f[0]) - (-r[0]) * f[1]  # display-coordinate cross product r x f
    assert np.all(ccw > 0)
    np.testing.assert_allclose(np.linalg.norm(f, axis=0) / np.linalg.norm(r, axis=0),
                               np.linalg.norm(f[:, 0]) / np.linalg.norm(r[:, 0]), rtol=1e-10)
    push = jm.pose.TranslationPulse(jnp.array([3.0, 4.0]), jnp.asarray(10.0), jnp.asarray(9.9))
    g = np.asarray(push(x, jnp.zeros_like(x), 2.5, rib))
    np.testing.assert_allclose(g, np.array([[3.0], [4.0]]) * np.ones((1, rib.n_nodes)), atol=1e-12)  # sin(pi/2)
    assert np.all(np.asarray(push(x, jnp.zeros_like(x), 10.0, rib)) == 0)  # off after the pulse


def test_bad_transform_options(rib):
    with pytest.raises(ValueError, match=r"kv= is not allowed"):
        jm.pose.rotate_by_forces(rib, 1.0, kv=0.5)
    with pytest.raises(ValueError, match=r"fixed= is not allowed"):
        jm.pose.translate_by_forces(rib, (1.0, 0.0), fixed=[0])
    with pytest.raises(ValueError, match=r"duration=0.1 is only 2 steps"):
        jm.pose.rotate_by_forces(rib, 1.0, duration=0.1)
    with pytest.raises(ValueError, match=r"scale=-1.0 must be > 0"):
        jm.pose.transform_by_forces(rib, scale=-1.0)
    with pytest.raises(ValueError, match=r"angle=nan must be a finite scalar"):
        jm.pose.rotate_by_forces(rib, float("nan"))
    with pytest.raises(ValueError, match=r"translation must be a \(row, col\) offset of shape \(2,\)"):
        jm.pose.translate_by_forces(rib, (1.0, 2.0, 3.0))


# ---------------------------------------------------------------------------------------------
# Direct pose transforms
# ---------------------------------------------------------------------------------------------
def np_similarity(p, angle, scale, t, c):
    """The same similarity, written in display coordinates (x = col, y = -row), counterclockwise."""
    x, y = p[:, 1] - c[1], -(p[:, 0] - c[0])
    xr = scale * (np.cos(angle) * x - np.sin(angle) * y)
    yr = scale * (np.sin(angle) * x + np.cos(angle) * y)
    return np.stack([c[0] - yr + t[0], c[1] + xr + t[1]], axis=1)


def test_transform_points_matches_numpy_and_conventions(rib, rng):
    p = np.asarray(perturbed(rib, 2.0, 1).x)
    for angle, s, t, c in [(0.3, 1.2, (5.0, -3.0), None), (-2.0, 0.7, (0.0, 1.0), (10.0, 20.0))]:
        got = transform_points(p, angle=angle, scale=s, translation=t, center=c)
        cc = p.mean(0) if c is None else np.asarray(c)
        np.testing.assert_allclose(np.asarray(got), np_similarity(p, angle, s, np.asarray(t), cc), atol=1e-12)
    # +col turned by a small positive angle goes toward -row (counterclockwise as displayed)
    q = transform_points(np.array([[0.0, 1.0]]), angle=0.1, center=(0.0, 0.0))
    assert float(q[0, 0]) < 0 and float(q[0, 1]) > 0
    # composition and inverse
    a = transform_points(transform_points(p, angle=0.4, center=(3.0, 4.0)), angle=0.5, center=(3.0, 4.0))
    np.testing.assert_allclose(np.asarray(a), np.asarray(transform_points(p, angle=0.9, center=(3.0, 4.0))),
                               atol=1e-12)
    fwd = transform_points(p, angle=0.7, scale=1.3, translation=(2.0, 1.0), center=(0.0, 0.0))
    back = transform_points(fwd - jnp.array([[2.0, 1.0]]), angle=-0.7, scale=1 / 1.3, center=(0.0, 0.0))
    np.testing.assert_allclose(np.asarray(back), p, atol=1e-10)
    # batched points, jit and vmap
    batch = jnp.stack([p, p + 1.0])
    np.testing.assert_allclose(np.asarray(transform_points(batch, angle=0.2, center=(0.0, 0.0))[1]),
                               np.asarray(transform_points(p + 1.0, angle=0.2, center=(0.0, 0.0))), atol=1e-12)
    vm = jax.vmap(lambda a: transform_points(p, angle=a))(jnp.array([0.1, 0.2]))
    np.testing.assert_allclose(np.asarray(vm[1]), np.asarray(jax.jit(lambda a: transform_points(p, angle=a))(0.2)),
                               atol=1e-12)


def test_transform_points_gradients_match_finite_differences(rib):
    p = jnp.asarray(perturbed(rib, 2.0, 1).x)
    w = jnp.asarray(np.random.default_rng(3).normal(size=p.shape))

    def loss(angle, scale, t, c):
        return jnp.sum(w * transform_points(p, angle=angle, scale=scale, translation=t, center=c) ** 2)

    args = (jnp.asarray(0.4), jnp.asarray(1.3), jnp.array([2.0, -1.0]), jnp.array([40.0, 55.0]))
    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
    rng = np.random.default_rng(4)
    for a, g in enumerate(grads):
        d = rng.normal(size=np.shape(args[a]))
        plus, minus = list(args), list(args)
        plus[a] = args[a] + 1e-6 * d
        minus[a] = args[a] - 1e-6 * d
        fd = (loss(*plus) - loss(*minus)) / 2e-6
        np.testing.assert_allclose(float(np.sum(np.asarray(g) * d)), float(fd), rtol=1e-6)


def test_transform_mesh_keeps_a_mesh_at_rest(rib):
    v = jnp.asarray(np.random.default_rng(5).normal(size=rib.v.shape))
    moving = dataclasses.replace(rib, v=v)
    out = jm.transforms.transform_mesh(moving, angle=0.8, scale=1.5, translation=(3.0, 4.0))
    np.testing.assert_allclose(np.asarray(out.lengths()), np.asarray(out.rest), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(out.rest), 1.5 * np.asarray(rib.rest), rtol=1e-12)
    f = internal_forces(out, out.x.T, jnp.zeros_like(out.x.T))
    assert float(jnp.max(jnp.abs(f))) < 1e-9
    com0 = np.asarray(jm.forces.center_of_mass(rib.x.T, rib.mass))[:, 0]
    com1 = np.asarray(jm.forces.center_of_mass(out.x.T, out.mass))[:, 0]
    np.testing.assert_allclose(com1, com0 + np.array([3.0, 4.0]), atol=1e-10)
    assert np_rotation_angle(np.asarray(rib.x), np.asarray(out.x)) == pytest.approx(0.8, abs=1e-12)
    # velocities turn with the mesh: speeds scale by S
    np.testing.assert_allclose(np.linalg.norm(np.asarray(out.v), axis=1), 1.5 * np.linalg.norm(np.asarray(v), axis=1),
                               rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(moving.x), np.asarray(rib.x))  # input untouched
    with pytest.raises(ValueError, match=r"points has shape \(3,\)"):
        transform_points(np.zeros(3))


def test_lowest_mode_dense_and_sparse_match_numpy(rib):
    mesh = perturbed(jm.templates.arch(n_medial=9, dtype="float64"), 0.5, 6)
    x, sp, ks, m = (np.asarray(a) for a in (mesh.x, mesh.springs, mesh.ks, mesh.mass))
    n = len(x)
    kmat = np.zeros((2 * n, 2 * n))
    for (i, j), k in zip(sp, ks):
        u = (x[i] - x[j]) / np.linalg.norm(x[i] - x[j])
        for a, b, sign in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            kmat[2 * a:2 * a + 2, 2 * b:2 * b + 2] += sign * k * np.outer(u, u)
    minv = np.repeat(1 / np.sqrt(m), 2)
    ev = np.linalg.eigvalsh(minv[:, None] * kmat * minv[None, :])
    assert np.all(np.abs(ev[:3]) < 1e-8 * ev[-1])  # three rigid motions
    want = np.sqrt(ev[3])
    assert lowest_mode(mesh) == pytest.approx(want, rel=1e-8)
    assert lowest_mode(mesh, dense_max=0) == pytest.approx(want, rel=1e-6)  # sparse shift-invert


def test_default_duration_rotation(rib):
    out = jm.pose.rotate_by_forces(rib, -np.pi / 2)
    assert np_rotation_angle(np.asarray(rib.x), np.asarray(out.x)) == pytest.approx(-np.pi / 2, abs=0.01)
    assert np.max(np.abs(np.asarray(out.lengths()) / np.asarray(rib.rest) - 1)) < 0.02
