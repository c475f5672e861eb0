"""Forces (paper eq. 1-2, sec. 3.3), integrators (eq. 4 and others) and simulate()."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import perturbed

import jaxmesh as jm
from jaxmesh.simulate import RestRamp, _simulate_core, internal_forces

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64


# ---------------------------------------------------------------------------------------------
# Independent plain-numpy implementation of eq. 2 (Hooke + damping) and eq. 4, for reference.
# ---------------------------------------------------------------------------------------------
def np_forces(x, v, springs, rest, ks, kd, kv):
    f = np.zeros_like(x)
    for s, (i, j) in enumerate(springs):
        d = x[i] - x[j]
        L = np.sqrt(d @ d)
        u = d / L
        fi = -ks[s] * (L - rest[s]) * u - (kd[s] * ((v[i] - v[j]) @ u)) * u
        f[i] += fi
        f[j] -= fi
    return f - kv * v


def np_euler_eq4(mesh, dt, steps, kv):
    x, v = np.array(mesh.x, np.float64), np.array(mesh.v, np.float64)
    m = np.asarray(mesh.mass)[:, None]
    args = [np.asarray(a) for a in (mesh.springs, mesh.rest, mesh.ks, mesh.kd)]
    for _ in range(steps):
        a = np_forces(x, v, *args, kv) / m
        v = v + a * dt  # eq. 4: new velocity ...
        x = x + v * dt  # ... used in the position update
    return x, v


def test_euler_matches_numpy_eq2_eq4(small_ribbon):
    mesh = perturbed(small_ribbon, 1.5)
    mesh = dataclasses.replace(mesh, v=jnp.asarray(np.random.default_rng(3).normal(size=mesh.v.shape)))
    out = jm.simulate(mesh, dt=0.02, steps=1000, integrator="euler", kv=0.3)
    xr, vr = np_euler_eq4(mesh, 0.02, 1000, 0.3)
    err = np.max(np.abs(np.asarray(out.x) - xr)) / np.max(np.abs(xr))
    assert err <= 1e-9
    assert np.max(np.abs(np.asarray(out.v) - vr)) <= 1e-9 * max(1.0, np.max(np.abs(vr)))


def test_spring_forces_match_numpy_and_sum_to_zero(small_ribbon):
    mesh = perturbed(small_ribbon, 2.0)
    v = np.random.default_rng(1).normal(size=mesh.v.shape)
    f = jm.forces.spring_forces(mesh.x.T, jnp.asarray(v).T, mesh.springs, mesh.rest, mesh.ks, mesh.kd).T
    ref = np_forces(np.asarray(mesh.x), v, np.asarray(mesh.springs), np.asarray(mesh.rest),
                    np.asarray(mesh.ks), np.asarray(mesh.kd), 0.0)
    np.testing.assert_allclose(np.asarray(f), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(f).sum(0), 0.0, atol=1e-10)  # momentum conservation
    # angular momentum: internal central forces exert no net torque
    xx, ff = np.asarray(mesh.x), np.asarray(f)
    torque = np.sum(xx[:, 0] * ff[:, 1] - xx[:, 1] * ff[:, 0])
    assert abs(torque) < 1e-8


def test_mesh_at_rest_stays_at_rest():
    mesh = jm.templates.arch(n_medial=9, dtype="float64")
    out = jm.simulate(mesh, dt=0.05, steps=500, kv=0.1)
    np.testing.assert_allclose(np.asarray(out.x), np.asarray(mesh.x), atol=1e-10)


@pytest.mark.parametrize("structured", [True, False])
def test_ladder_path_equals_scatter_path(structured):
    mesh = perturbed(jm.templates.arch(n_medial=11, dtype="float64"), 1.0)
    v = jnp.asarray(np.random.default_rng(2).normal(size=mesh.v.shape))
    f_lad = internal_forces(mesh, mesh.x.T, v.T, structured=True)
    f_gen = internal_forces(mesh, mesh.x.T, v.T, structured=False)
    np.testing.assert_allclose(np.asarray(f_lad), np.asarray(f_gen), rtol=0, atol=1e-12)
    a = jm.simulate(mesh, dt=0.05, steps=300, kv=0.2, structured=structured)
    b = jm.simulate(mesh, dt=0.05, steps=300, kv=0.2, structured=not structured)
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), rtol=0, atol=1e-12)


def _energy(mesh, x, v):
    m = dataclasses.replace(mesh, x=x, v=v)
    return float(jm.forces.spring_energy(m) + jm.forces.kinetic_energy(m))


def test_verlet_energy_bounded_without_damping_and_decreasing_with_damping(small_ribbon):
    undamped = perturbed(dataclasses.replace(small_ribbon, kd=jnp.zeros_like(small_ribbon.kd)), 1.0)
    e0 = _energy(undamped, undamped.x, undamped.v)
    energies = []
    state = undamped
    for _ in range(40):
        state = jm.simulate(state, dt=0.02, steps=1000, integrator="verlet")
        energies.append(_energy(undamped, state.x, state.v))
    dev = (np.array(energies) - e0) / e0
    # symplectic: O((w dt)^2) oscillation (w dt = 0.18 here), and no secular growth over 40000 steps
    assert np.max(np.abs(dev)) < 1e-2, dev
    assert abs(dev[-10:].mean() - dev[:10].mean()) < 2e-3, dev

    damped = perturbed(small_ribbon, 1.0)
    es, state = [_energy(damped, damped.x, damped.v)], damped
    for _ in range(10):
        state = jm.simulate(state, dt=0.02, steps=100, integrator="verlet", kv=0.05)
        es.append(_energy(damped, state.x, state.v))
    assert np.all(np.diff(es) < 0)


def test_translation_force_moves_mesh_rigidly(small_ribbon):
    a = jnp.array([0.3, -0.2])
    n, dt = 400, 0.05
    out = jm.simulate(small_ribbon, dt=dt, steps=n, forces=(jm.TranslationForce(a),))
    # eq. 4 under a uniform acceleration: x_n = x_0 + a dt^2 n (n + 1) / 2 exactly
    expect = np.asarray(small_ribbon.x) + np.asarray(a) * dt * dt * n * (n + 1) / 2
    np.testing.assert_allclose(np.asarray(out.x), expect, atol=1e-8)
    np.testing.assert_allclose(np.asarray(out.lengths()), np.asarray(small_ribbon.rest), atol=1e-8)


def _rotation_angle(x0, x1):
    a, b = x0 - x0.mean(0), x1 - x1.mean(0)
    # (row, col) with rows down: +col turned CCW as displayed by t is (-sin t, cos t), so
    # the (row, col) cross product a_r b_c - a_c b_r is +sin t for a CCW turn.
    cross = np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    dot = np.sum(a * b)
    return np.arctan2(cross, dot)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rotation_force_rotates_preserving_lengths(sign):
    mesh = jm.ribbon(n_medial=11, length=100.0, width=20.0, dtype="float64")
    alpha, steps, dt = sign * 0.01, 1000, 0.01  # T = 10, rigid angle = alpha T^2 / 2 = 0.5 rad
    out = jm.simulate(mesh, dt=dt, steps=steps, forces=(jm.RotationForce(alpha),))
    angle = _rotation_angle(np.asarray(mesh.x), np.asarray(out.x))
    assert np.sign(angle) == sign  # alpha > 0 turns counterclockwise as displayed
    np.testing.assert_allclose(abs(angle), 0.5, rtol=0.02)
    strain = np.abs(np.asarray(out.lengths()) / np.asarray(mesh.rest) - 1)
    assert strain.max() < 0.01  # stated tolerance: 1% (springs supply the centripetal force)
    np.testing.assert_allclose(np.asarray(out.x).mean(0), np.asarray(mesh.x).mean(0), atol=1e-6)


def test_user_force_two_springs_in_series():
    # one spring, node 0 fixed; a mouse spring of stiffness ku pulls node 1 toward p.
    ks, ku, r = 4.0, 1.0, 10.0
    mesh = jm.mesh.make_mesh([[0.0, 0.0], [0.0, r]], [[0, 1]], kind=jm.SpringKind.STRETCH, ks=ks, kd=0.5,
                        medial=[0, 1], dtype="float64")
    p = np.array([0.0, 30.0])
    drag = jm.forces.user_force(1, p, stiffness=ku, dtype="float64")
    out = jm.simulate(mesh, dt=0.05, steps=4000, kv=0.5, fixed=[0], forces=(drag,))
    # series springs: ks (x - r) = ku (p - x)  ->  x = (ks r + ku p) / (ks + ku)
    expect = (ks * r + ku * p[1]) / (ks + ku)
    np.testing.assert_allclose(np.asarray(out.x), [[0.0, 0.0], [0.0, expect]], atol=1e-6)


def test_user_force_follows_trajectory():
    drag = jm.forces.user_force(0, [[0.0, 0.0], [10.0, 20.0]], times=[0.0, 2.0], stiffness=1.0, dtype="float64")
    np.testing.assert_allclose(np.asarray(drag.target(1.0)), [5.0, 10.0])
    np.testing.assert_allclose(np.asarray(drag.target(5.0)), [10.0, 20.0])  # held at the end


# ---------------------------------------------------------------------------------------------
# Convergence order: log-log slope of the error against dt.
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "name, order, dts",
    [
        ("euler", 1, [0.02, 0.01, 0.005, 0.0025]),
        ("forward_euler", 1, [0.02, 0.01, 0.005, 0.0025]),
        ("verlet", 2, [0.04, 0.02, 0.01, 0.005]),
        ("rk4", 4, [0.08, 0.04, 0.02, 0.01]),
        (jm.integrators.ImplicitEuler(solver="dense"), 1, [0.02, 0.01, 0.005, 0.0025]),
    ],
)
def test_convergence_order(name, order, dts):
    mesh = perturbed(jm.ribbon(n_medial=4, length=30.0, width=10.0, dtype="float64"), 1.0, seed=5)
    T = 0.8
    ref = jm.simulate(mesh, dt=T / 8000, steps=8000, integrator="rk4", kv=0.2)
    errs = []
    for dt in dts:
        n = int(round(T / dt))
        out = jm.simulate(mesh, dt=dt, steps=n, integrator=name, kv=0.2)
        errs.append(np.sqrt(np.mean((np.asarray(out.x) - np.asarray(ref.x)) ** 2)))
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.25, (slope, errs)


# ---------------------------------------------------------------------------------------------
# Transformations
# ---------------------------------------------------------------------------------------------
def test_grad_matches_finite_differences(small_ribbon):
    mesh = perturbed(small_ribbon, 1.0)
    w = jnp.asarray(np.random.default_rng(4).normal(size=mesh.x.shape))

    def loss(rest, ks, x0):
        m = dataclasses.replace(mesh, rest=rest, ks=ks, x=x0)
        return jnp.sum(jm.simulate(m, dt=0.05, steps=200, kv=0.1).x * w)

    g = jax.grad(loss, argnums=(0, 1, 2))(mesh.rest, mesh.ks, mesh.x)
    rng = np.random.default_rng(7)
    for arg, gk in enumerate(g):
        base = [mesh.rest, mesh.ks, mesh.x]
        d = jnp.asarray(rng.normal(size=base[arg].shape))
        eps = 1e-5
        plus = list(base)
        minus = list(base)
        plus[arg] = base[arg] + eps * d
        minus[arg] = base[arg] - eps * d
        fd = (loss(*plus) - loss(*minus)) / (2 * eps)
        np.testing.assert_allclose(float(jnp.sum(gk * d)), float(fd), rtol=1e-6)


def test_grad_through_rest_lengths_public_recipe():
    mesh = jm.ribbon(n_medial=9)
    g = jax.grad(lambda r: jnp.sum(jm.simulate(dataclasses.replace(mesh, rest=r), dt=0.05, steps=50).x))(
        mesh.rest
    )
    assert g.shape == mesh.rest.shape and bool(jnp.all(jnp.isfinite(g)))


def test_checkpoint_and_tol_keep_gradients(small_ribbon):
    mesh = perturbed(small_ribbon, 1.0)

    def loss(rest, **kw):
        return jnp.sum(jm.simulate(dataclasses.replace(mesh, rest=rest), dt=0.05, steps=300, kv=0.3, **kw).x ** 2)

    g0 = jax.grad(loss)(mesh.rest)
    g1 = jax.grad(lambda r: loss(r, checkpoint=True))(mesh.rest)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), rtol=1e-10, atol=1e-10)
    g2 = jax.grad(lambda r: loss(r, tol=1e-3))(mesh.rest)
    assert bool(jnp.all(jnp.isfinite(g2)))


def test_vmap_over_batch_equals_single_runs():
    base = jm.ribbon(n_medial=7, dtype="float64")
    meshes = [perturbed(base, 1.0, seed=s) for s in range(8)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *meshes)
    out = jax.vmap(lambda m: jm.simulate(m, dt=0.05, steps=200, kv=0.2))(batch)
    for b, m in enumerate(meshes):
        single = jm.simulate(m, dt=0.05, steps=200, kv=0.2)
        np.testing.assert_allclose(np.asarray(out.x[b]), np.asarray(single.x), rtol=0, atol=1e-12)


def test_no_recompile_on_new_values(small_ribbon):
    jm.simulate(small_ribbon, dt=0.05, steps=123, kv=0.1)
    n = _simulate_core._cache_size()
    other = perturbed(dataclasses.replace(small_ribbon, ks=small_ribbon.ks * 1.1), 0.5)
    jm.simulate(other, dt=0.04, steps=123, kv=0.2)
    assert _simulate_core._cache_size() == n
    jm.simulate(other, dt=0.04, steps=123, kv=None)  # no drag term: a different program
    assert _simulate_core._cache_size() == n + 1


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_dtype_is_kept(dtype):
    mesh = perturbed(jm.ribbon(n_medial=5, dtype=dtype), 0.5)
    drag = jm.forces.user_force(0, [[100.0, 100.0]], stiffness=1.0, dtype=dtype)
    for integ in jm.integrators.INTEGRATORS:
        out = jm.simulate(mesh, dt=0.02, steps=20, integrator=integ, kv=0.1, forces=(drag,))
        assert out.x.dtype == out.v.dtype == jnp.dtype(dtype), integ


def test_zero_length_spring_finite_forces_and_gradients():
    x = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 5.0]])
    mesh = jm.mesh.make_mesh(x, [[0, 1], [1, 2], [0, 2]], kind=0, rest=[1.0, 5.0, 5.0], ks=1.0, kd=0.1,
                        medial=[0, 1, 2], dtype="float64")
    f = jm.forces.spring_forces(mesh.x.T, mesh.v.T, mesh.springs, mesh.rest, mesh.ks, mesh.kd)
    assert bool(jnp.all(jnp.isfinite(f)))

    def loss(x0, rest):
        return jnp.sum(jm.simulate(dataclasses.replace(mesh, x=x0, rest=rest), dt=0.05, steps=20).x ** 2)

    gx, gr = jax.grad(loss, argnums=(0, 1))(mesh.x, mesh.rest)
    assert bool(jnp.all(jnp.isfinite(gx))) and bool(jnp.all(jnp.isfinite(gr)))
    w2, g = jm.stability.stiffness_mode(mesh)
    assert np.isfinite(float(w2)) and np.isfinite(float(g))


# ---------------------------------------------------------------------------------------------
# Stability guard
# ---------------------------------------------------------------------------------------------
def test_stability_bound_closed_form_for_eq4(small_ribbon):
    w2, g = jm.stability.stiffness_mode(small_ribbon, kv=0.3)
    bound = float(jm.stability.stability_bound("euler", w2, g))
    w2, g = float(w2), float(g)
    np.testing.assert_allclose(bound, (np.sqrt(g * g + 4 * w2) - g) / w2, rtol=1e-9)
    # forward Euler (underdamped): dt < g / w2; undamped forward Euler is never stable
    np.testing.assert_allclose(float(jm.stability.stability_bound("forward_euler", w2, g)), g / w2, rtol=1e-6)
    assert float(jm.stability.stability_bound("forward_euler", w2, 0.0)) < 1e-5 / np.sqrt(w2)
    assert float(jm.stability.stability_bound("implicit_euler", w2, g)) == np.inf


def test_power_iteration_matches_dense_eigenvalue():
    mesh = perturbed(jm.templates.arch(n_medial=12, dtype="float64"), 0.5)
    mass = np.random.default_rng(0).uniform(0.5, 2.0, mesh.n_nodes)
    mesh = dataclasses.replace(mesh, mass=jnp.asarray(mass))
    x, sp, ks = np.asarray(mesh.x), np.asarray(mesh.springs), np.asarray(mesh.ks)
    n = len(x)
    kmat = np.zeros((2 * n, 2 * n))
    for (i, j), k in zip(sp, ks):
        u = (x[i] - x[j]) / np.linalg.norm(x[i] - x[j])
        blk = k * np.outer(u, u)
        for a, b, s in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            kmat[2 * a:2 * a + 2, 2 * b:2 * b + 2] += s * blk
    minv = np.repeat(1 / np.sqrt(mass), 2)
    top = np.linalg.eigvalsh(minv[:, None] * kmat * minv[None, :]).max()
    w2, _ = jm.stability.stiffness_mode(mesh)
    np.testing.assert_allclose(float(w2), top, rtol=0.02)


def _diverges(base, mesh, integ, dt):
    out, info = jm.simulate(mesh, dt=dt, steps=3000, integrator=integ, check_stability=False,
                            raise_on_nonfinite=False, return_info=True)
    amp0 = np.max(np.abs(np.asarray(mesh.x) - np.asarray(base.x)))
    amp = np.max(np.abs(np.asarray(out.x) - np.asarray(base.x)))
    return int(info.status) == jm.stability.Status.NONFINITE or not amp < 10 * amp0


@pytest.mark.parametrize("integ", ["euler", "verlet", "rk4", "forward_euler"])
def test_measured_bound_follows_linear_theory(integ):
    base = jm.ribbon(n_medial=6, length=50.0, width=12.0, dtype="float64")
    mesh = perturbed(base, 1e-3, seed=1)  # small perturbation: the linear regime
    _, info = jm.simulate(mesh, dt=1e-3, steps=1, integrator=integ, return_info=True)
    bound = float(info.dt_bound)
    assert not _diverges(base, mesh, integ, 0.95 * bound)
    assert _diverges(base, mesh, integ, 1.05 * bound)


def test_dt_past_bound_raises(small_ribbon):
    with pytest.raises(ValueError, match=r"dt=1 exceeds the stability bound .* of integrator 'euler'.*lower dt"):
        jm.simulate(small_ribbon, dt=1.0, steps=10)
    # the explicit override runs it, and the non-finite state is reported with its step
    with pytest.raises(jm.NonFiniteError, match=r"NaN/inf at step \d+ of 5000"):
        jm.simulate(perturbed(small_ribbon, 0.5), dt=1.0, steps=5000, check_stability=False)
    # implicit Euler is stable at the same dt
    out = jm.simulate(perturbed(small_ribbon, 0.5), dt=1.0, steps=50, integrator="implicit_euler")
    assert bool(jnp.all(jnp.isfinite(out.x)))


def test_guard_is_a_status_under_jit(small_ribbon):
    @jax.jit
    def run(m):
        return jm.simulate(m, dt=1.0, steps=10, return_info=True)[1]

    info = run(small_ribbon)
    assert int(info.status) == jm.stability.Status.UNSTABLE_DT
    assert float(info.dt_bound) < 1.0
    ok = jax.jit(lambda m: jm.simulate(m, dt=0.01, steps=10, return_info=True)[1])(small_ribbon)
    assert int(ok.status) == jm.stability.Status.OK


def test_nonfinite_status_under_jit(small_ribbon):
    info = jax.jit(
        lambda m: jm.simulate(m, dt=1.0, steps=3000, check_stability=False, return_info=True)[1]
    )(perturbed(small_ribbon, 0.5))
    assert int(info.status) == jm.stability.Status.NONFINITE and int(info.first_nonfinite_step) > 0


def test_early_stop_on_tolerance(small_ribbon):
    out, info = jm.simulate(perturbed(small_ribbon, 1.0), dt=0.05, steps=5000, kv=0.5, tol=1e-4,
                            return_info=True)
    assert int(info.status) == jm.stability.Status.CONVERGED
    assert 0 < int(info.steps_taken) < 5000
    assert float(info.max_speed) < 1e-4


def test_trajectory_recording(small_ribbon):
    _, info = jm.simulate(perturbed(small_ribbon, 1.0), dt=0.05, steps=95, kv=0.5, record_every=10,
                          return_info=True)
    assert info.trajectory.shape == (11, small_ribbon.n_nodes, 2)
    np.testing.assert_allclose(np.asarray(info.times), np.r_[np.arange(10) * 0.5, 4.75])


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(dt=0.01, steps=0), "steps=0 must be a positive int"),
        (dict(dt=0.0, steps=10), "dt=0.0 must be finite and > 0"),
        (dict(dt=float("nan"), steps=10), "dt=nan"),
        (dict(dt=0.01, steps=10, kv=-1.0), "kv=-1.0 must be finite and >= 0"),
        (dict(dt=0.01, steps=10, integrator="leapfrog"), "integrator='leapfrog' is unknown"),
        (dict(dt=0.01, steps=10, record_every=0), "record_every=0"),
        (dict(dt=0.01, steps=10, forces=(3,)), "not a force term"),
        (dict(dt=0.01, steps=10, fixed=[999]), "fixed node indices"),
        (dict(dt=0.01, steps=10, raise_on_nonfinite=False), "needs return_info=True"),
    ],
)
def test_bad_options(small_ribbon, kw, match):
    with pytest.raises(ValueError, match=match):
        jm.simulate(small_ribbon, **kw)


def test_rest_ramp_actuation_reaches_scaled_equilibrium(small_ribbon):
    ramp = RestRamp(small_ribbon.rest, 1.2 * small_ribbon.rest, t0=0.0, t1=5.0)
    np.testing.assert_allclose(np.asarray(ramp.rest(0.0)), np.asarray(small_ribbon.rest))
    np.testing.assert_allclose(np.asarray(ramp.rest(2.5)), 1.1 * np.asarray(small_ribbon.rest))  # smoothstep(1/2)
    np.testing.assert_allclose(np.asarray(ramp.rest(9.0)), 1.2 * np.asarray(small_ribbon.rest))
    out = jm.simulate(small_ribbon, dt=0.05, steps=2000, kv=0.5, actuation=ramp)
    # scaling every rest length by 1.2 has a stress-free equilibrium: the mesh scaled by 1.2
    np.testing.assert_allclose(np.asarray(out.lengths()), 1.2 * np.asarray(small_ribbon.rest), rtol=1e-4)


def test_finite_divergence_is_caught(small_ribbon):
    # a huge, bounded pull flings one node away: the state stays finite but the mesh is torn
    drag = jm.forces.user_force(0, [[1e7, 1e7]], stiffness=1e3, dtype="float64")
    with pytest.raises(jm.NonFiniteError, match="diverged"):
        jm.simulate(small_ribbon, dt=0.001, steps=2000, forces=(drag,))
    _, info = jm.simulate(small_ribbon, dt=0.001, steps=2000, forces=(drag,), return_info=True,
                          raise_on_nonfinite=False)
    assert int(info.status) == jm.stability.Status.DIVERGED
    _, ok = jm.simulate(perturbed(small_ribbon, 1.0), dt=0.05, steps=200, kv=0.5, return_info=True)
    assert int(ok.status) == jm.stability.Status.OK


def test_integrator_base_class_is_abstract():
    import dataclasses as dc

    from jaxmesh.integrators import State

    with pytest.raises(TypeError, match="abstract"):
        jm.integrators.Integrator()

    @dc.dataclass(frozen=True)
    class NoBound(jm.integrators.Integrator):
        def step(self, accel, state, t, dt):
            return state

    with pytest.raises(TypeError, match="amplification"):
        NoBound()

    @dc.dataclass(frozen=True)
    class MyEuler(jm.integrators.Integrator):  # a user's own integrator: eq. 4 written again
        name = "my_euler"

        def step(self, accel, state, t, dt):
            v = state.v + accel(state.x, state.v, t) * dt
            return State(state.x + v * dt, v)

        def amplification(self, w2, g, dt):
            return jm.integrators.Euler().amplification(w2, g, dt)

    mesh = jm.ribbon(n_medial=5, length=40.0, width=10.0)
    mesh = dataclasses.replace(mesh, rest=mesh.rest * 1.1)
    mine = jm.simulate(mesh, dt=0.05, steps=100, integrator=MyEuler(), kv=0.5)
    ref = jm.simulate(mesh, dt=0.05, steps=100, integrator="euler", kv=0.5)
    np.testing.assert_allclose(np.asarray(mine.x), np.asarray(ref.x), rtol=0, atol=1e-12)
