"""Static equilibrium with implicit gradients, and the gradient-based fit (optax)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh import data
from jaxmesh.equilibrium import equilibrium, spring_hessian, tethered_energy
from jaxmesh.fitting import GradientConfig, OperatorSpec, fit_batch, fit_gradient
from jaxmesh.fitting.gradient import make_energy, make_problem
from jaxmesh.metrics import dice

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64


def _deformed_rest(mesh):
    c = jm.operators.medial_point(mesh, 0.5)
    m = jm.bulge(mesh, center=c, radius=30.0, amplitude=1.4)
    return jm.bend(m, center=jm.operators.medial_point(mesh, 0.3), radius=30.0, amplitude=1.25).rest


@pytest.fixture(scope="module")
def ribbon64():
    return jm.ribbon(n_medial=10, length=100.0, width=24.0, dtype="float64")


def test_spring_hessian_matches_autodiff(ribbon64):
    rest = _deformed_rest(ribbon64)
    x = ribbon64.x + jnp.asarray(np.random.default_rng(0).normal(size=ribbon64.x.shape))
    h = spring_hessian(x, rest, ribbon64)
    ref = jax.hessian(lambda y: tethered_energy(y, rest, ribbon64, ribbon64.x, 0.0))(x).reshape(h.shape)
    np.testing.assert_allclose(np.asarray(h), np.asarray(ref), atol=1e-9)


@pytest.mark.parametrize("structure", ["full", "thickness"])
def test_newton_equilibrium_matches_eq4_reference(structure):
    mesh = jm.ribbon(n_medial=10, length=100.0, width=24.0, structure=structure, dtype="float64")
    rest = mesh.rest * jnp.asarray(np.random.default_rng(1).uniform(0.85, 1.15, mesh.n_springs))
    xn = equilibrium(mesh, rest=rest, method="newton", iters=12)
    xd = equilibrium(mesh, rest=rest, method="dynamics", steps=30000, dt=0.05, kv=1.0)
    # the thickness-only structure is a mechanism: the tether makes its equilibrium unique
    np.testing.assert_allclose(np.asarray(xn), np.asarray(xd), atol=1e-7)
    g = jax.grad(tethered_energy)(xn, rest, mesh, mesh.x, 0.05)
    assert float(jnp.max(jnp.abs(g))) < 1e-8


def test_implicit_gradient_matches_backprop_through_eq4(ribbon64):
    rest = _deformed_rest(ribbon64)
    w = jnp.asarray(np.random.default_rng(2).normal(size=ribbon64.x.shape))

    def loss(r, a, method, **kw):
        return jnp.sum(equilibrium(ribbon64, rest=r, anchor=a, method=method, **kw) * w)

    gn = jax.grad(loss, argnums=(0, 1))(rest, ribbon64.x, "newton", iters=12)
    gd = jax.grad(loss, argnums=(0, 1))(rest, ribbon64.x, "dynamics", steps=30000, dt=0.05, kv=1.0)
    for a, b in zip(gn, gd):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-9)
    d = jnp.asarray(np.random.default_rng(3).normal(size=rest.shape))
    e = 1e-6
    fd = (loss(rest + e * d, ribbon64.x, "newton", iters=12) - loss(rest - e * d, ribbon64.x, "newton", iters=12))
    np.testing.assert_allclose(float(gn[0] @ d), float(fd) / (2 * e), rtol=1e-6)


@pytest.fixture(scope="module")
def phantom_problem():
    from jaxmesh.fitting.gradient import prepare

    ph = data.cc_phantom(7, dtype="float64")
    # the implicit gradient is exact at a converged equilibrium: Newton to 1e-10 here (the fit's default
    # tolerance, warm-started from the previous step, is checked against this in the tests below)
    cfg = GradientConfig.of(operators=(OperatorSpec("local_scale", 0.3), OperatorSpec("bend", 0.6, 0.3)),
                         newton_iters=30, newton_tol=1e-10)
    prep = prepare(ph.image, ph.mask, cfg, init_mesh=ph.mesh, dtype="float64")
    return cfg, prep


def test_energy_gradients_match_finite_differences(phantom_problem):
    cfg, prep = phantom_problem
    specs = tuple(cfg.optim.operators)
    prob = make_problem(prep, 1.0)
    energy = make_energy(cfg, specs)
    theta = {"pose": jnp.asarray([1.0, -0.5, 0.02, 0.03]), "modes": jnp.zeros((0,)),
             "ops": jnp.asarray([0.05, -0.04])}
    x_warm = equilibrium(dataclasses.replace(prep.base, x=prep.base.x), iters=12)
    f = lambda th: energy(th, prob, x_warm)[0]  # noqa: E731
    g = jax.grad(f)(theta)
    rng = np.random.default_rng(4)
    for group in ("pose", "ops"):
        d = jnp.asarray(rng.normal(size=theta[group].shape))
        e = 1e-6
        plus = {**theta, group: theta[group] + e * d}
        minus = {**theta, group: theta[group] - e * d}
        fd = (f(plus) - f(minus)) / (2 * e)
        np.testing.assert_allclose(float(jnp.sum(g[group] * d)), float(fd), rtol=2e-4, atol=1e-6)


def test_recovers_known_parameters_on_a_phantom():
    ph = data.cc_phantom(11, vary=False)
    specs = (OperatorSpec("local_scale", 0.5),)
    cfg = GradientConfig.of(operators=specs, stages=(("pose", 60), ("pose+ops", 120)))
    from jaxmesh.fitting.gradient import Problem, posed_shape

    base = ph.mesh
    c0 = jnp.mean(base.x, axis=0)
    theta_true = {"pose": jnp.asarray([3.0, -2.0, 0.06, np.log(1.05)], base.x.dtype), "modes": jnp.zeros((0,)),
                  "ops": jnp.asarray([np.log(1.3)], base.x.dtype)}
    true_shape = posed_shape(theta_true, Problem(base=base, c0=c0, term=None, shape=None, sqrt_lam=jnp.zeros(0)), specs)
    x_true = equilibrium(true_shape, anchor=true_shape.x, iters=12)
    mask_true = jm.rasterize(dataclasses.replace(true_shape, x=x_true), ph.image.shape)
    img = np.where(mask_true, 0.9, 0.3) + 0.02 * np.random.default_rng(0).normal(size=mask_true.shape)
    mask, mesh, info = fit_gradient(img, ph.mask, config=cfg, init_mesh=base)
    pose = info.pose
    assert abs(pose["translation"][0] - 3.0) < 0.7 and abs(pose["translation"][1] + 2.0) < 0.7, pose
    assert abs(pose["angle"] - 0.06) < np.deg2rad(1.5) and abs(pose["scale"] - 1.05) < 0.03, pose
    assert dice(mask, mask_true) >= 0.95
    rms = float(np.sqrt(np.mean(np.sum((np.asarray(mesh.x) - np.asarray(x_true)) ** 2, axis=1))))
    assert rms < 1.0, rms


@pytest.mark.parametrize("how", ["far", "half", "double"])
def test_extreme_starts_never_nan(how):
    img, ref, _ = data.load_mni_slice(0)
    other = data.load_mni_slice(6)[1]  # another slice's shape, never the reference
    if how == "far":
        init = jm.transform_mask(other, translation=(40.0, -45.0))
    else:
        init = jm.transform_mask(other, scale=0.5 if how == "half" else 2.0)
    try:
        mask, mesh, info = fit_gradient(img, init)
    except FloatingPointError as e:  # the documented, clear failure
        assert "non-finite" in str(e)
        return
    assert np.all(np.isfinite(np.asarray(mesh.x)))
    assert all(np.isfinite(s.energy) for s in info.stages)
    assert mask.shape == img.shape


def test_batch_equals_single_fits():
    imgs, inits = [], []
    for x in (0, 2):
        img, ref, _ = data.load_mni_slice(x)
        imgs.append(img)
        inits.append(jm.transform_mask(data.load_mni_slice(6 - x)[1], translation=(2.0, 2.0)))
    cfg = GradientConfig.of(stages=(("pose", 20), ("pose+ops", 20)))
    batch = fit_batch(imgs, inits, config=cfg)
    for (_, bmesh), img, init in zip(batch, imgs, inits):
        m, mesh, _ = fit_gradient(img, init, config=cfg)
        np.testing.assert_allclose(np.asarray(bmesh.x), np.asarray(mesh.x), atol=1e-3)


def test_vmapped_dense_solves_run_one_example_at_a_time():
    """Under vmap the equilibrium's Cholesky and LU solves are a lax.map of unbatched solves (no batched
    LAPACK call, which could deadlock XLA's CPU thread pool), with the same values as numpy's solve."""
    from jaxmesh.equilibrium import _cholesky_solve, _lu_solve

    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 6, 6))
    h = a @ a.transpose(0, 2, 1) + 6 * np.eye(6)
    g = rng.normal(size=(4, 6))
    want = np.linalg.solve(h, g[..., None])[..., 0]
    for solve in (_cholesky_solve, _lu_solve):
        np.testing.assert_allclose(np.asarray(jax.vmap(solve)(h, g)), want, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(np.asarray(jax.vmap(solve, in_axes=(None, 0))(h[0], g)),
                                   np.linalg.solve(h[0], g.T).T, rtol=1e-4, atol=1e-4)
        prims = {e.primitive.name for e in jax.make_jaxpr(jax.vmap(solve))(h, g).jaxpr.eqns}
        assert prims == {"scan"}, prims


def test_batch_vmap_equals_map_over_images_of_several_sizes():
    """Images of different sizes are grouped by field bucket; the vectorised run (whose dense solves run one
    example at a time, so that no two batched LAPACK calls wait on the same thread pool) gives the mapped
    run's fits, in input order.

    The gradient stages (what ``batch_mode`` changes) agree node by node: measured, within 1.1e-4 px in
    float32 and 3e-14 px in float64. The closing relaxation, run per image in both modes, is not settled
    after its 150 steps per round (node speed 0.2-0.9 px per time unit) and amplifies those differences:
    measured, a 1e-13 px change of its start moves a node by 0.05 px, and the float32 meshes end up to
    about 1 px apart at a node. So the relaxed fits are compared as masks."""
    from jaxmesh.fitting.batch import bucket_of

    img0, _, _ = data.load_mni_slice(0)
    img2, _, _ = data.load_mni_slice(2)
    small, _, _ = data.load_mni_slice(3, resolution=2)
    init0 = jm.transform_mask(data.load_mni_slice(6)[1], translation=(2.0, 2.0))
    init_small = jm.transform_mask(data.load_mni_slice(5, resolution=2)[1], translation=(1.0, 1.0))
    imgs = [img0, small, img2[3:, 5:]]
    inits = [init0, init_small, init0[3:, 5:]]
    assert len({bucket_of(i.shape) for i in imgs}) == 2 and imgs[0].shape != imgs[2].shape
    cfg = GradientConfig.of(stages=(("pose", 10), ("pose+ops", 10)))
    staged = {mode: fit_batch(imgs, inits, config=cfg, batch_mode=mode, relax_rounds=0) for mode in ("map", "vmap")}
    for (_, a), (_, b) in zip(staged["map"], staged["vmap"]):
        np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), atol=1e-3)
    mapped = fit_batch(imgs, inits, config=cfg, batch_mode="map")
    vmapped = fit_batch(imgs, inits, config=cfg, batch_mode="vmap")
    for (m1, a), (m2, _), (_, s), img in zip(mapped, vmapped, staged["map"], imgs):
        assert m1.shape == m2.shape == img.shape
        assert np.abs(np.asarray(a.x) - np.asarray(s.x)).max() > 0.05  # the relaxation ran
        assert dice(m1, m2) >= 0.97
    with pytest.raises(ValueError, match="init mask"):
        fit_batch([img0], [init_small], config=cfg)


def test_lbfgs_option_runs():
    img, ref, _ = data.load_mni_slice(0)
    init = jm.transform_mask(data.load_mni_slice(6)[1], translation=(2.0, 2.0))
    mask, mesh, info = fit_gradient(img, init, optimizer="lbfgs", stages=(("pose", 15), ("pose+ops", 15)))
    assert dice(mask, ref) > 0.85 and np.all(np.isfinite(np.asarray(mesh.x)))


def test_bad_gradient_options():
    with pytest.raises(ValueError, match="equilibrium='euler' is unknown"):
        GradientConfig.of(equilibrium="euler")
    with pytest.raises(ValueError, match="must name pose/modes/ops"):
        GradientConfig.of(stages=(("form", 10),))
    with pytest.raises(ValueError, match="OperatorSpec kind='twist'"):
        OperatorSpec("twist", 0.5)
    # the image-energy options shared with the dynamic fit are checked the same way
    with pytest.raises(ValueError, match="k_ext=-1.0 must be a positive finite number"):
        GradientConfig.of(k_ext=-1.0)
    with pytest.raises(ValueError, match="image_term='edges' is unknown"):
        GradientConfig.of(image_term="edges")
    img, ref, _ = data.load_mni_slice(0)
    with pytest.raises(ValueError, match=r"unknown gradient option\(s\) \['k_extt'\]; see jm.GradientConfig"):
        fit_batch([img], [ref], k_extt=3.0)


@pytest.fixture(scope="module")
def mni_loo():
    """MNI x = 0, a model of the other six slices' references (never x = 0's own), and the model's mean
    shape placed on the x = 6 reference (a rule blind to x = 0's answer: the slices share a frame)."""
    img, ref, _ = data.load_mni_slice(0)
    model = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=30) for x in range(1, 7)])
    mean = jm.rasterize(model.place(data.load_mni_slice(6)[1]).mesh, ref.shape)
    return img, ref, model, mean


@pytest.mark.parametrize("preset, start, target", [
    # the target for the gradient fit with a model: 0.93 (mean of near and far, every case >= 0.80)
    ("default", dict(translation=(-4.0, -8.0), angle=np.deg2rad(6.0), scale=0.9), 0.93),
    ("default", dict(translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95), 0.93),
    ("fast", dict(translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95), 0.90),
    ("with_operators", dict(translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95), 0.93),
])
def test_gradient_fit_with_a_model_on_mni(mni_loo, preset, start, target):
    img, ref, model, mean = mni_loo
    init = jm.transform_mask(mean, **start)
    cfg = GradientConfig() if preset == "default" else getattr(GradientConfig, preset)()
    mask, mesh, info = jm.segment(img, init, method="gradient", model=model, config=cfg, dtype="float32")
    assert dice(mask, ref) >= target, (dice(init, ref), dice(mask, ref), info.stages)
    from jaxmesh.fitting.gradient import gradient_stages

    fitted = [g for g, _, _ in gradient_stages(cfg, len(info.pose["modes"]), len(info.pose["ops"]))]
    assert "modes" in fitted[-1]  # with a model the shape stage fits the modes
    # the pose stage, the gradient stages, the closing bounded relaxation
    assert [s.name for s in info.stages] == ["pose grid", "pose dynamics"] + fitted + ["relax"] * cfg.relax.rounds
    grad = [s for s in info.stages if "equilibrium_converged" in s.details]
    assert len(grad) == len(fitted) and not info.warnings and all(s.details["equilibrium_converged"] for s in grad)


# ---------------------------------------------------------------------------------------------
# issue 13: the gradient path deforms the shape; converged, checked implicit gradients
# ---------------------------------------------------------------------------------------------
def _similarity_residual(a, b):
    """RMS distance (px) between b and the least-squares similarity image of a."""
    from jaxmesh.geometry import similarity_fit

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    s, rot, t, _ = similarity_fit(a, b)
    return float(np.sqrt(np.mean(np.sum((s * a @ rot.T + t - b) ** 2, axis=1))))


@pytest.fixture(scope="module")
def mni0_near():
    img, ref, _ = data.load_mni_slice(0)
    init = jm.transform_mask(data.load_mni_slice(6)[1], translation=(2.0, 2.0), angle=np.deg2rad(3.0), scale=0.95)
    return img, ref, init


def test_gradient_fit_without_a_model_changes_the_shape(mni0_near):
    """Without a model the fit is more than a similarity of the init: a rigid-only fit fails this test."""
    from jaxmesh.fitting.gradient import gradient_stages

    img, ref, init = mni0_near
    mask, mesh, info = fit_gradient(img, init)
    rigid_mask, rigid, rinfo = fit_gradient(img, init, relax_ks=None, stages=(("pose", 20),))  # the pose only
    assert _similarity_residual(rinfo.init_mesh.x, rigid.x) < 0.05  # only the pose moved
    assert _similarity_residual(info.init_mesh.x, mesh.x) > 0.5  # the shape changed
    assert dice(mask, ref) >= 0.90 and dice(mask, ref) > dice(rigid_mask, ref) + 0.01
    # no model: the shape stage fits the operator amplitudes along the axis, and says so
    cfg = GradientConfig()
    fitted = [g for g, _, _ in gradient_stages(cfg, 0)]
    assert any("ops" in g for g in fitted)
    fit = fitted + ["relax"] * cfg.relax.rounds
    # the splenium refit reruns the deformation and relaxation from the enlarged start, then decides
    assert [s.name for s in info.stages] == (["pose grid", "pose dynamics"] + fit
                                             + [f"splenium {n}" for n in fit] + ["splenium"])
    assert info.stages[-1].status.startswith(("KEPT", "NOT KEPT"))
    assert info.pose["modes"] == [] and len(info.pose["ops"]) == len(cfg.optim.operators)
    assert max(abs(k) for k in info.pose["ops"]) > 1e-3  # the operators moved


def test_stages_that_cannot_change_anything_are_skipped():
    from jaxmesh.fitting.gradient import gradient_stages

    cfg = GradientConfig.of(stages=(("pose", 10), ("modes", 5), ("ops", 5), ("pose+modes+ops", 7), ("pose", 0)))
    assert gradient_stages(cfg, 0, 0) == [("pose", 10, 2.0), ("pose", 7, 1.0)]
    assert gradient_stages(cfg, 3, 0) == [("pose", 10, 2.0), ("modes", 5, 1.0), ("pose+modes", 7, 1.0)]
    assert [g for g, _, _ in gradient_stages(cfg, 3, 2)] == ["pose", "modes", "ops", "pose+modes+ops"]
    # "shape": the modes with a model, the operators without one
    shape = GradientConfig.of(stages=(("pose+shape", 10),))
    assert [g for g, _, _ in gradient_stages(shape, 3)] == ["pose+modes"] and shape.active_operators(3) == ()
    assert [g for g, _, _ in gradient_stages(shape, 0)] == ["pose+ops"]
    assert len(shape.active_operators(0)) == len(shape.optim.operators)
    modes = GradientConfig.of(stages=(("pose", 10), ("pose+modes", 10)))
    assert modes.active_operators(0) == ()  # no stage fits an operator: none is evaluated
    assert len(GradientConfig.with_operators().active_operators(3)) == len(GradientConfig().optim.operators)


def test_operators_not_in_the_scene_are_not_evaluated(mni0_near, monkeypatch):
    from jaxmesh.fitting import energy

    def boom(*a, **k):
        raise AssertionError("an operator was evaluated although no stage fits one")

    monkeypatch.setattr(energy, "apply_operators", boom)
    img, ref, init = mni0_near
    # no stage fits an operator (and "modes" has nothing to fit without a model); a configuration of its own,
    # so that its energy is traced (not taken from a compiled cache) with the patch on; no splenium refit,
    # whose enlargement is an operator of its own (jaxmesh.fitting.splenium)
    _, _, info = fit_gradient(img, init, energy_rtol=1.2345e-3, relax_ks=None, splenium_scale=None,
                              stages=(("pose", 10), ("pose+modes", 5)))
    assert info.pose["ops"] == [] and [s.name for s in info.stages] == ["pose grid", "pose dynamics", "pose", "pose"]


@pytest.fixture(scope="module")
def mni_model64():
    model = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=30) for x in range(1, 7)])
    img, ref, _ = data.load_mni_slice(0)
    init = jm.transform_mask(data.load_mni_slice(6)[1], translation=(2.0, 2.0), angle=np.deg2rad(3.0))
    return model, img, ref, init


def _fd_check(cfg, prep, theta, x_warm, groups, rtol):
    """The implicit gradient of the full energy (at cfg's Newton tolerance, warm-started) against central
    differences of the energy solved to 1e-11 (the exact equilibrium), along random directions."""
    from jaxmesh.fitting.gradient import make_energy, make_problem

    specs = tuple(cfg.optim.operators)
    prob = make_problem(prep, 1.0)
    exact = make_energy(cfg.replace(newton_tol=1e-11, newton_iters=60), specs)
    g = jax.grad(lambda th: make_energy(cfg, specs)(th, prob, x_warm)[0])(theta)
    f = jax.jit(lambda th: exact(th, prob, x_warm)[0])
    rng = np.random.default_rng(5)
    for group in groups:
        d = jnp.asarray(rng.normal(size=theta[group].shape))
        e = 1e-5
        fd = (f({**theta, group: theta[group] + e * d}) - f({**theta, group: theta[group] - e * d})) / (2 * e)
        np.testing.assert_allclose(float(jnp.sum(g[group] * d)), float(fd), rtol=rtol, atol=1e-6, err_msg=group)


def test_energy_gradient_matches_finite_differences_at_nonzero_modes(mni_model64):
    """The full energy's gradient w.r.t. mode weights and operator log-amplitudes, at modes of 1 sigma."""
    from jaxmesh.fitting.gradient import prepare, solve_shape

    model, img, ref, init = mni_model64
    cfg = GradientConfig.of(operators=(OperatorSpec("local_scale", 0.3), OperatorSpec("bend", 0.6, 0.3)),
                         stages=(("pose+modes+ops", 10),))
    prep = prepare(img, init, cfg, model=model, dtype="float64")
    n = prep.shape.n_modes
    theta = {"pose": jnp.asarray(prep.pose0), "modes": jnp.asarray(np.random.default_rng(1).choice([-1.0, 1.0], n)),
             "ops": jnp.asarray([0.08, -0.05])}
    from jaxmesh.fitting.gradient import make_problem, posed_shape

    mesh = posed_shape(theta, make_problem(prep, 1.0), tuple(cfg.optim.operators))
    # warm start: the equilibrium of the mean shape, as the first step of a stage sees it
    x_warm = solve_shape(cfg, posed_shape({**theta, "modes": theta["modes"] * 0}, make_problem(prep, 1.0),
                                          tuple(cfg.optim.operators)), mesh.x)[0]
    x, res = solve_shape(cfg, mesh, x_warm)
    assert float(res) <= cfg.equilibrium.newton_tol  # Newton ran to its tolerance from the warm start
    _fd_check(cfg, prep, theta, x_warm, ("modes", "ops", "pose"), rtol=2e-3)


def test_energy_gradient_matches_finite_differences_at_the_fits_working_point(mni_model64):
    from jaxmesh.fitting.gradient import prepare

    model, img, ref, init = mni_model64
    cfg = GradientConfig.with_operators(relax_ks=None)
    _, mesh, info = jm.segment(img, init, method="gradient", model=model, config=cfg, dtype="float64")
    prep = prepare(img, init, cfg, model=model, dtype="float64")
    theta = {"pose": jnp.asarray([info.pose["translation"][0], info.pose["translation"][1], info.pose["angle"],
                                  np.log(info.pose["scale"])]),
             "modes": jnp.asarray(info.pose["modes"]), "ops": jnp.asarray(info.pose["ops"])}
    assert float(jnp.max(jnp.abs(theta["modes"]))) > 0.1  # a working point away from the mean
    _fd_check(cfg, prep, theta, mesh.x, ("modes", "ops"), rtol=2e-3)


def test_newton_residual_is_reported_and_an_unconverged_fit_says_so(mni0_near):
    from jaxmesh.equilibrium import force_residual

    mesh = jm.ribbon(n_medial=10, length=100.0, width=24.0, dtype="float64")
    rest = mesh.rest * jnp.asarray(np.random.default_rng(1).uniform(0.85, 1.15, mesh.n_springs))
    x = equilibrium(mesh, rest=rest, iters=30, tol=1e-6)
    r = float(force_residual(x, mesh, rest=rest))
    assert r <= 1e-6 and r > 0.0
    # a fixed single iteration leaves a residual the tolerance reports
    assert float(force_residual(equilibrium(mesh, rest=rest, iters=1), mesh, rest=rest)) > 1e-3
    img, ref, init = mni0_near
    _, _, info = fit_gradient(img, init, newton_iters=1, newton_tol=1e-12, relax_ks=None)
    assert info.warnings and "NOT CONVERGED" in info.warnings[0]
    st = next(s for s in info.stages if "equilibrium_residual" in s.details)
    assert st.details["equilibrium_residual"] > 1e-12 and "NOT CONVERGED" in st.status
    _, _, ok = fit_gradient(img, init, relax_ks=None)
    grad = [s for s in ok.stages if "equilibrium_residual" in s.details]
    assert grad and not ok.warnings and all(s.details["equilibrium_residual"] <= 1e-3 for s in grad)


def test_bptt_reports_its_residual(mni_model64):
    """The eq. 4 path stopped after a few steps is reported as not converged, with its residual."""
    model, img, ref, init = mni_model64
    cfg = GradientConfig.of(equilibrium="bptt", bptt_steps=5, stages=(("pose+modes", 3),), relax_ks=None)
    _, _, info = fit_gradient(img, init, model=model, config=cfg)
    st = next(s for s in info.stages if "equilibrium_residual" in s.details)
    assert st.details["equilibrium_residual"] > cfg.equilibrium.newton_tol
    assert "NOT CONVERGED (eq. 4 residual" in st.status
    assert info.warnings
