"""Numerical stability at the extremes: the study's quick mode, the stiffness the guard sees, the checks
after the scan, and that no NaN (or empty result) reaches an output file."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh.image import EdgeForce, ImageField, image_potential
from jaxmesh.io import write_mask

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64

ROOT = Path(__file__).resolve().parents[1]
CAUGHT = {"guard", "guard°", "NaN", "div", "gain"}


def _study():
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import stability
    finally:
        sys.path.pop(0)
    return stability


# ---------------------------------------------------------------------------------------------
# The study (experiments/stability.py --quick)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quick_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("stability")
    rc = _study().main(["--quick", "--out", str(out)])
    # a JSON NaN would be a silent NaN in an output file: refuse to parse one
    data = json.loads((out / "stability.json").read_text(), parse_constant=lambda c: pytest.fail(f"JSON has {c}"))
    return rc, data, (out / "stability.md").read_text()


def _cells(data):
    for row in data["rows"]:
        for integ, per in row["cells"].items():
            for dtype, cell in per.items():
                yield row, integ, dtype, cell


def test_study_every_divergence_is_caught(quick_study):
    rc, data, _ = quick_study
    assert rc == 0
    seen = set()
    for row, integ, dtype, cell in _cells(data):
        where = (row["label"], integ, dtype)
        seen.add(cell["code"])
        assert cell["code"] not in ("SILENT", "alarm"), (where, cell)
        truth = cell.get("truth")
        if truth is None:
            continue
        if truth["diverged"]:
            # the run diverged: the library refused dt beforehand or reported it afterwards
            assert cell["code"] in CAUGHT - {"guard°"}, (where, cell)
            assert cell["library"] in ("guard", "nonfinite", "diverged", "energy"), (where, cell)
        else:
            assert cell["code"] in ("ok", "ok~", "guard°"), (where, cell)
        if cell["code"] in ("ok", "ok~"):
            assert truth["finite"] and truth["status"] in ("OK", "CONVERGED"), (where, cell)
    # the quick grid reaches every kind of outcome, so the assertions above are not vacuous
    assert {"ok", "guard", "gain"} <= seen and seen & {"NaN", "div"}, seen


def test_study_messages_name_the_value_and_the_fix(quick_study):
    _, data, _ = quick_study
    for _, integ, _, cell in _cells(data):
        msg = cell.get("message", "")
        if cell["code"].startswith("guard"):
            assert "exceeds the stability bound" in msg and f"integrator '{integ}'" in msg and "lower dt" in msg, msg
        elif cell["code"] == "NaN":
            assert "NaN/inf at step" in msg and "lower dt" in msg, msg
        elif cell["code"] == "div":
            assert "diverged" in msg and "lower dt" in msg, msg
        elif cell["code"] == "gain":
            assert "total energy grew" in msg and "lower dt" in msg, msg
        if msg:
            assert len(msg.splitlines()) == 1, msg


def test_study_covers_the_axes_and_writes_tables(quick_study):
    _, data, md = quick_study
    axes = {r["axis"] for r in data["rows"]}
    for word in ("stiffness", "time step", "mass", "operator", "degenerate", "mesh size", "images", "image force",
                 "rollouts"):
        assert any(word in a for a in axes), word
    for integ in jm.integrators.INTEGRATORS:
        assert integ in md
    assert "| k_ext \\ sigma (px) |" in md and "**Messages**" in md
    roll = [c for r, i, d, c in _cells(data) if "rollout" in r["axis"]]
    assert roll and all(c["truth"]["frames"] == 1001 and c["truth"]["trajectory_finite"] for c in roll)


# ---------------------------------------------------------------------------------------------
# Image stiffness enters the stability bound
# ---------------------------------------------------------------------------------------------
def _well(k_ext, b=0.01, a=12.0, shape=(40, 64), c0=32.0):
    """P = |grad I| exactly a downward parabola in col, P = a - b/3 - b (c - c0)^2 > 0: a harmonic well."""
    cols = np.arange(shape[1], dtype=np.float64)
    profile = a * cols - b * (cols - c0) ** 3 / 3.0  # dI/dc = a - b (c - c0)^2 > 0
    img = np.broadcast_to(profile, shape).copy()
    field = image_potential(img, sigma=0.0, normalize=False, dtype="float64")
    # a two-node mesh joined by a negligible spring; both nodes feel the image force
    x = np.array([[20.0, c0 + 2.0], [20.0, c0 - 3.0]])
    mesh = jm.mesh.make_mesh(x, [[0, 1]], kind=jm.SpringKind.STRETCH, ks=1e-9, kd=0.0, medial=[0, 1], dtype="float64")
    return mesh, EdgeForce.create(field, mesh, k_ext=k_ext, nodes=[0, 1])


def test_image_stiffness_bound_matches_a_harmonic_well():
    k_ext, b, c0 = 25.0, 0.01, 32.0
    mesh, term = _well(k_ext, b, c0=c0)
    # np.gradient of the cubic is a parabola and the Keys kernel reproduces it: curvature exactly 2b
    np.testing.assert_allclose(float(term.max_stiffness(mesh)), 2 * b * k_ext, rtol=1e-6)
    _, info = jm.simulate(mesh, dt=1e-3, steps=1, forces=(term,), return_info=True)
    w = np.sqrt(2 * b * k_ext)  # f = k_ext dP/dc = -2 b k_ext (c - c0): w^2 = 2 b k_ext / m
    np.testing.assert_allclose(float(info.dt_bound), 2.0 / w, rtol=1e-4)  # eq. 4, undamped: dt < 2 / w

    def peaks(dt):
        _, inf = jm.simulate(mesh, dt=dt, steps=600, forces=(term,), return_info=True, record_every=1,
                             check_stability=False, raise_on_nonfinite=False)
        return np.max(np.abs(np.asarray(inf.trajectory)[:, :, 1] - c0), axis=0)

    # eq. 4 conserves v^2 + w^2 x^2 - dt w^2 x v, an ellipse reaching |x0| / sqrt(1 - (w dt / 2)^2)
    h = 0.98 * 2 / w
    reach = np.array([2.0, 3.0]) / np.sqrt(1 - (w * h / 2) ** 2)
    got = peaks(h)
    assert np.all(got <= 1.001 * reach) and np.all(got >= 0.95 * reach), (got, reach)
    assert np.all(peaks(1.02 * 2 / w) > 3 * reach)  # past the bound the oscillation grows
    with pytest.raises(ValueError, match=r"exceeds the stability bound .* the force terms add stiffness 0\.5/px"):
        jm.simulate(mesh, dt=1.02 * 2 / w, steps=10, forces=(term,))


def test_derivative_bounds_bound_the_interpolant():
    from scipy.ndimage import gaussian_filter

    img = gaussian_filter(np.random.default_rng(0).normal(size=(24, 30)), 1.5)
    field = ImageField.from_arrays(img, dtype="float64")
    grad, hess = (float(v[0]) for v in field.derivative_bounds())
    # independent estimate: central finite differences of the sampled values at many points
    pts = np.random.default_rng(1).uniform([0.0, 0.0], [23.0, 29.0], size=(4000, 2))
    h = 1e-4
    value = jax.jit(lambda p: field.value(p))

    def f(dr, dc):
        return np.asarray(value(jnp.asarray(pts + np.array([dr, dc]))))

    f0 = f(0.0, 0.0)
    gr, gc = (f(h, 0) - f(-h, 0)) / (2 * h), (f(0, h) - f(0, -h)) / (2 * h)
    frr, fcc = (f(h, 0) - 2 * f0 + f(-h, 0)) / h**2, (f(0, h) - 2 * f0 + f(0, -h)) / h**2
    frc = (f(h, h) - f(h, -h) - f(-h, h) + f(-h, -h)) / (4 * h * h)
    sampled_grad = np.sqrt(gr**2 + gc**2).max()
    sampled_hess = (np.abs(frr + fcc) / 2 + np.sqrt((frr - fcc) ** 2 / 4 + frc**2)).max()
    assert sampled_grad <= grad * (1 + 1e-6) and sampled_hess <= hess * (1 + 1e-4)
    assert sampled_grad >= 0.9 * grad and sampled_hess >= 0.7 * hess  # and they are not loose



def _keys_np(t):
    """Keys (a = -1/2) cubic convolution weights of the taps at -1, 0, 1, 2 for the fraction t in [0, 1], and
    their first and second derivatives in t, from the kernel's pieces (numpy): the cell's own polynomial
    up to its edges, 1.5 u^3 - 2.5 u^2 + 1 for the taps at distance u = t, 1 - t and
    -0.5 u^3 + 2.5 u^2 - 4 u + 2 for those at u = 1 + t, 2 - t."""
    inner, outer = np.polynomial.Polynomial([1, 0, -2.5, 1.5]), np.polynomial.Polynomial([2, -4, 2.5, -0.5])
    taps = ((outer, 1 + t, 1.0), (inner, t, 1.0), (inner, 1 - t, -1.0), (outer, 2 - t, -1.0))  # (piece, u, du/dt)
    w0 = np.array([p(u) for p, u, _ in taps])
    w1 = np.array([p.deriv()(u) * du for p, u, du in taps])
    w2 = np.array([p.deriv(2)(u) for p, u, _ in taps])
    return w0, w1, w2


def test_cell_bounds_equal_a_direct_numpy_pass_over_the_lattice():
    """The separable per-cell maxima (image/field.py ``_cell_bounds``) equal the direct 16-tap sums of every
    derivative of the interpolant at every lattice point of every cell, in plain numpy."""
    from scipy.ndimage import gaussian_filter

    from jaxmesh.image.field import _BOUND_LATTICE, _cell_bounds

    img = gaussian_filter(np.random.default_rng(7).normal(size=(9, 11)), 1.2)
    field = ImageField.from_arrays(img, dtype="float64")
    data = np.asarray(field.data)[0]
    h, w = data.shape[0] - 4, data.shape[1] - 4
    want = np.zeros((2, h, w))
    for ta in np.linspace(0.0, 1.0, _BOUND_LATTICE):
        for tb in np.linspace(0.0, 1.0, _BOUND_LATTICE):
            wr, wc = _keys_np(ta), _keys_np(tb)
            for r in range(h):
                for c in range(w):
                    f = data[r + 1:r + 5, c + 1:c + 5]
                    d = {key: wr[i] @ f @ wc[j] for key, (i, j) in
                         dict(r=(1, 0), c=(0, 1), rr=(2, 0), cc=(0, 2), rc=(1, 1)).items()}
                    grad = np.hypot(d["r"], d["c"])
                    hess = abs(d["rr"] + d["cc"]) / 2 + np.sqrt((d["rr"] - d["cc"]) ** 2 / 4 + d["rc"] ** 2)
                    want[:, r, c] = np.maximum(want[:, r, c], (grad, hess))
    got = np.asarray(_cell_bounds(field.data))[:, 0]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_cell_bounds_give_the_same_bounds_in_every_box():
    """ImageField.with_cell_bounds: the per-cell maxima computed once give exactly the bounds of the pass over
    the image, on the whole image, in boxes (one cell, a corner, a box reaching past the border) and traced."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(4)
    chans = [gaussian_filter(rng.normal(size=(37, 52)), s) for s in (1.0, 2.0)]
    field = ImageField.from_arrays(*chans, dtype="float64")
    cached = field.with_cell_bounds()
    h, w = field.data.shape[-2] - 4, field.data.shape[-1] - 4  # the bucketed image's cells
    assert field.cells is None and cached.cells.shape == (2, 2, h, w)
    assert cached.with_cell_bounds() is cached
    boxes = [None, (10.2, 10.8, 20.1, 20.9), (-5.0, 6.0, -5.0, 8.0), (30.0, 60.0, 40.0, 90.0), (3.0, 25.0, 7.0, 44.0)]
    for box in boxes:
        for a, b in zip(field.derivative_bounds(box), cached.derivative_bounds(box)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a box meeting fewer cells cannot have larger maxima, and the one-cell box is below the image's
    whole, one = cached.derivative_bounds(), cached.derivative_bounds(boxes[1])
    assert np.all(np.asarray(one[1]) <= np.asarray(whole[1])) and np.any(np.asarray(one[1]) < np.asarray(whole[1]))
    traced = jax.jit(lambda f, b: f.derivative_bounds(b))(cached, jnp.asarray(boxes[4]))
    for a, b in zip(traced, field.derivative_bounds(boxes[4])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)


def test_guarded_terms_carry_cell_bounds_and_the_same_stability_bound():
    """DeformContext.term (every guarded stage) builds its term on a field with cell bounds: the stability
    bound of the scene is the one the term without them gives."""
    from jaxmesh.fitting.common import FieldCache
    from jaxmesh.fitting.relax import DeformContext

    img = np.zeros((96, 128))
    img[40:58, 20:105] = 1.0
    mask = np.zeros(img.shape, bool)
    mask[42:56, 25:100] = True
    mesh = jm.mesh_from_mask(mask, n_medial=12)
    cfg = jm.DynamicConfig.of(n_medial=12).in_pixels()
    fields = FieldCache(cfg, img, mask, mesh.x.dtype)
    ctx = DeformContext(fields=fields, polarity=1.0, per_edge=2, energy=0.0)
    guarded = ctx.term(1.0, mesh)
    plain = fields.terms(1.0, mesh, polarity=1.0, per_edge=2)
    edge_g = guarded.terms[0] if hasattr(guarded, "terms") else guarded
    edge_p = plain.terms[0] if hasattr(plain, "terms") else plain
    assert edge_g.field.cells is not None and edge_p.field.cells is None
    assert edge_g.field.data is edge_p.field.data  # one field, computed once
    a = jm.max_stable_dt(mesh, kv=cfg.dynamics.kv, forces=(guarded,))
    b = jm.max_stable_dt(mesh, kv=cfg.dynamics.kv, forces=(plain,))
    assert np.isfinite(a) and a == pytest.approx(b, rel=1e-6)
    assert ctx.term(1.0, mesh) is guarded  # cached


def _bar_scene(k_ext, sigma, dtype="float64"):
    img = np.zeros((128, 128))
    img[54:75, 23:106] = 1.0
    mesh = jm.ribbon(n_medial=9, length=80.0, width=20.0, center=(64.0, 64.0), dtype=dtype)
    mesh = dataclasses.replace(mesh, x=mesh.x + jnp.asarray(np.random.default_rng(0).normal(size=mesh.x.shape),
                                                            dtype))
    return mesh, EdgeForce.create(image_potential(img, sigma, dtype=dtype), mesh, k_ext=k_ext)


def _total_energy(mesh, term):
    return float(jm.forces.spring_energy(mesh) + jm.forces.kinetic_energy(mesh) + term.energy(mesh.x.T))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_stiff_image_force_is_refused_not_silent(dtype):
    mesh, term = _bar_scene(1e4, 0.5, dtype)
    # past the guard, the run gains energy in a damped scene (counted independently here), and the
    # check after the scan reports it: both layers see it
    out, info = jm.simulate(mesh, dt=0.05, steps=2000, kv=1.0, forces=(term,), return_info=True,
                            check_stability=False, raise_on_nonfinite=False)
    assert _total_energy(out, term) > _total_energy(mesh, term) + 100.0
    assert int(info.status) == jm.stability.Status.ENERGY_GAIN
    with pytest.raises(ValueError, match=r"dt=0\.05 exceeds the stability bound .* the force terms add stiffness"):
        jm.simulate(mesh, dt=0.05, steps=2000, kv=1.0, forces=(term,))
    # under a transformation the bound (with the image stiffness) is computed in the graph, and the
    # status says so (or, when the energy has already grown, that symptom, as NONFINITE would be)
    info = jax.jit(lambda m: jm.simulate(m, dt=0.05, steps=20, kv=1.0, forces=(term,), return_info=True)[1])(mesh)
    assert float(info.dt_bound) < 0.05
    assert int(info.status) in (jm.stability.Status.UNSTABLE_DT, jm.stability.Status.ENERGY_GAIN)
    # a moderate k_ext is accepted, and settles
    mesh, term = _bar_scene(10.0, 2.0, dtype)
    out, info = jm.simulate(mesh, dt=0.05, steps=2000, kv=1.0, forces=(term,), return_info=True)
    assert int(info.status) == jm.stability.Status.OK and float(info.max_speed) < 1e-3


def test_composite_terms_contribute_their_parts():
    mesh, term = _bar_scene(10.0, 2.0)

    @jax.tree_util.register_dataclass
    @dataclasses.dataclass(frozen=True)
    class Pair:
        terms: tuple

        def __call__(self, x, v, t, m):
            return sum(s(x, v, t, m) for s in self.terms)

    one = float(jm.stability.terms_stiffness((term,), mesh))
    assert one > 0
    np.testing.assert_allclose(float(jm.stability.terms_stiffness((Pair((term, term)),), mesh)), 2 * one, rtol=1e-12)
    assert float(jm.stability.terms_stiffness((jm.TranslationForce(jnp.zeros(2)),), mesh)) == 0.0


def test_user_force_stiffness_enters_the_bound():
    ks, ku = 4.0, 50.0
    mesh = jm.mesh.make_mesh([[0.0, 0.0], [0.0, 10.0]], [[0, 1]], kind=jm.SpringKind.STRETCH, ks=ks, kd=0.0,
                        medial=[0, 1], dtype="float64")
    drag = jm.forces.user_force(1, [0.0, 30.0], stiffness=ku, dtype="float64")
    _, info = jm.simulate(mesh, dt=1e-3, steps=1, fixed=[0], forces=(drag,), return_info=True)
    # node 1 alone (node 0 fixed): w^2 = (ks + ku) / m along the spring; eq. 4 undamped: dt < 2 / w
    np.testing.assert_allclose(float(info.dt_bound), 2.0 / np.sqrt(ks + ku), rtol=1e-4)
    with pytest.raises(ValueError, match="the force terms add stiffness 50/px"):
        jm.simulate(mesh, dt=0.3, steps=10, fixed=[0], forces=(drag,))


# ---------------------------------------------------------------------------------------------
# Checks after the scan
# ---------------------------------------------------------------------------------------------
def test_implicit_euler_energy_gain_is_reported():
    img = np.zeros((128, 128), np.uint16)
    img[54:75, 23:106] = 60000
    mesh = jm.ribbon(n_medial=9, length=80.0, width=20.0, center=(64.0, 64.0), dtype="float64")
    term = EdgeForce.create(image_potential(img, 2.0, normalize=False, dtype="float64"), mesh, k_ext=10.0)
    with pytest.raises(jm.NonFiniteError, match=r"total energy grew from .* integrator 'implicit_euler'.*lower dt"):
        jm.simulate(mesh, dt=0.05, steps=50, kv=1.0, forces=(term,), integrator="implicit_euler")
    _, info = jm.simulate(mesh, dt=0.05, steps=50, kv=1.0, forces=(term,), integrator="implicit_euler",
                          return_info=True, raise_on_nonfinite=False)
    e0, e1 = np.asarray(info.energy)
    assert int(info.status) == jm.stability.Status.ENERGY_GAIN and e1 > e0
    # an independent count of the energies agrees with the reported ones
    np.testing.assert_allclose(e0, _total_energy(mesh, term), rtol=1e-9)
    # a spring scene at a large step stays quiet, its energy reported and falling
    shaken = dataclasses.replace(mesh, x=mesh.x + 1.0)
    _, ok = jm.simulate(jm.bulge(shaken, center=(64.0, 64.0), radius=30.0, amplitude=2.0), dt=1.0, steps=50,
                        kv=0.5, integrator="implicit_euler", return_info=True)
    assert int(ok.status) == jm.stability.Status.OK and np.asarray(ok.energy)[1] < np.asarray(ok.energy)[0]
    # a scene with a force that has no energy (a user force) is not energy-checked
    _, ex = jm.simulate(mesh, dt=0.05, steps=5, kv=1.0, forces=(jm.forces.user_force(0, [60.0, 20.0]),),
                        return_info=True)
    assert ex.energy is None


def test_divergence_check_is_relative_to_the_starting_size():
    mesh = jm.ribbon(n_medial=7, length=60.0, width=16.0, dtype="float64")
    tiny = jm.scale(mesh, factor=0.01)  # rest lengths 1% of the lengths: far from rest, not diverged
    out, info = jm.simulate(tiny, dt=0.05, steps=1, kv=0.5, return_info=True)
    assert int(info.status) == jm.stability.Status.OK
    # it shrinks toward its rest lengths (crumpling, as any 100x shrink does), and is not flagged on the way
    out, info = jm.simulate(tiny, dt=0.05, steps=3000, kv=0.5, return_info=True)
    assert int(info.status) == jm.stability.Status.OK
    assert float(jm.forces.spring_energy(out)) < 1e-3 * float(jm.forces.spring_energy(tiny))


# ---------------------------------------------------------------------------------------------
# No NaN and no empty result reaches an output file
# ---------------------------------------------------------------------------------------------
def test_write_mask_refuses_nan(tmp_path):
    m = np.zeros((8, 8))
    m[2, 2] = np.nan
    with pytest.raises(ValueError, match="NaN/inf"):
        write_mask(tmp_path / "m.png", m)
    assert not any(tmp_path.iterdir())


def test_cli_outputs_are_checked_before_writing(tmp_path):
    from jaxmesh.cli import CLIError, _write_outputs

    mesh = jm.ribbon(n_medial=5, length=40.0, width=10.0, center=(20.0, 30.0))
    img = np.zeros((40, 60))
    mask = jm.rasterize(mesh, img.shape)
    for bad, match in ((dataclasses.replace(mesh, v=mesh.v.at[0, 0].set(jnp.nan)), "NaN/inf in v"),
                       (mesh, "covers no pixel")):
        out = tmp_path / match.replace(" ", "_").replace("/", "")
        with pytest.raises(CLIError, match=match):
            _write_outputs(out, img, mask if "NaN" in match else np.zeros_like(mask), bad)
        assert not out.exists()
    _write_outputs(tmp_path / "good", img, mask, mesh)
    assert sorted(p.name for p in (tmp_path / "good").iterdir()) == ["mask.png", "measures.json", "mesh.json",
                                                                       "overlay.png"]


def test_cli_deform_past_the_bound_writes_nothing(tmp_path, capsys):
    from jaxmesh.cli import main

    out = tmp_path / "deform"
    rc = main(["deform", "--op", "bulge at=0.5 radius=40 amplitude=1.5", "--dt", "5", "--steps", "10",
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "exceeds the stability bound" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_segment_extreme_k_ext_fails_cleanly_or_writes_whole_finite_outputs(tmp_path):
    """k_ext = 1e6, a million times the default: before the guarded fit it flung the mesh off the image and an
    empty mask.png and a NaN mesh.json were written. Now the guard halves dt until the run is stable: the
    command either fails with one line and writes nothing, or writes all four outputs, finite, with a mask."""
    from jaxmesh import data
    from jaxmesh.io import read_mask, write_png

    img, ref, _ = data.load_mni_slice(0)
    write_png(tmp_path / "img.png", np.round(img * 65535).astype(np.uint16))
    write_mask(tmp_path / "init.png", jm.transform_mask(data.load_mni_slice(6)[1], translation=(2.0, 2.0)))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "jaxmesh", "segment", "--image", str(tmp_path / "img.png"),
                        "--init-mask", str(tmp_path / "init.png"), "--out", str(out), "--k-ext", "1e6"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 2), (r.stdout, r.stderr)  # never a traceback
    if r.returncode == 2:
        assert len(r.stderr.strip().splitlines()) == 1 and "error:" in r.stderr, r.stderr
        assert not out.exists() or not any(out.iterdir())
        return
    assert sorted(p.name for p in out.iterdir()) == ["mask.png", "measures.json", "mesh.json", "overlay.png"]
    mesh = json.loads((out / "mesh.json").read_text())
    assert np.all(np.isfinite(np.asarray(mesh["x"], float)))
    assert read_mask(out / "mask.png").any()
    assert all(np.isfinite(v) for v in json.loads((out / "measures.json").read_text()).values()
               if isinstance(v, float))


def test_energy_check_ignores_rounding_noise_at_rest():
    import dataclasses

    import jaxmesh as jm

    # a mesh at rest, moved rigidly far from the origin: its energy is pure float32 rounding noise
    mesh = jm.ribbon(n_medial=30, length=290.0, width=30.0, center=(128.0, 128.0), dtype="float32")
    mesh = dataclasses.replace(mesh, x=mesh.x + 0.3)
    for kv in (None, 0.0, 0.5):
        _, info = jm.simulate(mesh, dt=0.05, steps=2000, kv=kv, return_info=True)
        assert int(info.status) in (jm.stability.Status.OK, jm.stability.Status.CONVERGED)
