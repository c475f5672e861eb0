"""Mesh construction, validation, templates, conventions and mesh.json."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh.mesh import ladder_springs

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64

K = jm.SpringKind


def test_ribbon_shapes_and_roles():
    m = jm.ribbon(n_medial=21, length=200.0, width=40.0, center=(128.0, 128.0), angle=0.0)
    assert m.x.shape == (63, 2) and m.v.shape == (63, 2) and m.mass.shape == (63,)
    s = m.springs.shape[0]
    assert m.springs.shape == (s, 2) and m.rest.shape == m.ks.shape == m.kd.shape == m.kind.shape == (s,)
    assert list(np.asarray(m.medial)) == list(range(21))
    # counts per kind: 20 stretch, 19 bend, 21+21 thickness, 2*20 boundary, 4*20 shear
    counts = np.bincount(np.asarray(m.kind), minlength=6)
    assert counts.tolist() == [20, 19, 21, 21, 40, 80]
    # at rest: rest lengths equal current lengths
    np.testing.assert_allclose(np.asarray(m.lengths()), np.asarray(m.rest), rtol=1e-6)
    # geometry: medial axis along +col, length 200, full width 40
    x = np.asarray(m.x, np.float64)
    np.testing.assert_allclose(x[m.medial[-1]] - x[m.medial[0]], [0.0, 200.0], atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(x[m.left] - x[m.right], axis=1), 40.0, atol=1e-4)


@pytest.mark.parametrize("angle", [0.0, 0.7, -2.0, np.pi])
def test_left_is_ccw_normal_of_tangent(angle):
    m = jm.ribbon(n_medial=9, angle=angle, dtype="float64")
    x = np.asarray(m.x)
    t = x[m.medial[-1]] - x[m.medial[0]]
    t /= np.linalg.norm(t)
    # angle is CCW as displayed: from +col toward -row
    np.testing.assert_allclose(t, [-np.sin(angle), np.cos(angle)], atol=1e-12)
    n = np.array([-t[1], t[0]])
    side = (x[m.left] - x[m.medial]) @ n
    assert np.all(side > 0), "left nodes must lie on n = (-t_col, t_row)"
    assert np.all((x[m.right] - x[m.medial]) @ n < 0)


def test_angle_zero_left_is_above():
    m = jm.ribbon(angle=0.0)
    assert np.all(np.asarray(m.x[m.left, 0]) < np.asarray(m.x[m.medial, 0]))  # smaller row = above


def test_arch_curves_toward_left_and_cc_orientation():
    m = jm.templates.arch(n_medial=15, bend=np.pi / 2, angle=np.pi, dtype="float64")
    x = np.asarray(m.x)
    med = x[np.asarray(m.medial)]
    # angle = pi: axis runs toward -col and arches up (midpoint above the ends: smaller row)
    assert med[-1, 1] < med[0, 1]
    assert med[7, 0] < min(med[0, 0], med[-1, 0]) - 5
    # left side is the inferior (larger row) side at the top of the arch
    assert x[np.asarray(m.left)[7], 0] > med[7, 0]
    # medial arc length is the requested length
    np.testing.assert_allclose(np.sum(np.linalg.norm(np.diff(med, axis=0), axis=1)), 200.0, rtol=2e-3)


@pytest.mark.parametrize("name", sorted(jm.templates.STRUCTURES))
def test_structures_of_fig1(name):
    m = jm.ribbon(n_medial=6, structure=name)
    present = set(np.unique(np.asarray(m.kind)).tolist())
    assert present == {int(k) for k in jm.templates.STRUCTURES[name]}


def test_template_defaults_documented():
    m = jm.ribbon(n_medial=5)
    assert float(m.ks[0]) == 10.0 and float(m.kd[0]) == 1.0 and float(m.mass[0]) == 1.0


def test_ladder_springs_canonical_order():
    groups = ladder_springs(4)
    kinds = [k for k, _, _ in groups]
    assert kinds == [0, 1, 2, 3, 4, 4, 5, 5, 5, 5]
    k, i, j = groups[0]
    assert i.tolist() == [0, 1, 2] and j.tolist() == [1, 2, 3]


def _fields(m):
    return {f.name: getattr(m, f.name) for f in dataclasses.fields(m)}


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(x=jnp.zeros((5, 3))), "'x' has shape"),
        (dict(v=jnp.zeros((4, 2))), "'v' has shape"),
        (dict(mass=jnp.ones(4)), "'mass' has shape"),
        (dict(rest=jnp.ones(3)), "'rest' has shape"),
        (dict(springs=jnp.array([[0, 9], [1, 2]])), "out of range"),
        (dict(springs=jnp.array([[0, 0], [1, 2]])), "to itself"),
        (dict(springs=jnp.array([[0, 1], [1, 0]])), "duplicate springs"),
        (dict(mass=jnp.array([1.0, 0.0, 1.0])), "'mass' must be > 0"),
        (dict(rest=jnp.array([-1.0, 1.0])), "'rest' must be finite and >= 0"),
        (dict(ks=jnp.array([1.0, -1.0])), "'ks' must be finite and >= 0"),
        (dict(kd=jnp.array([-1.0, 1.0])), "'kd' must be finite and >= 0"),
        (dict(kind=jnp.array([0, 9])), "outside jm.SpringKind"),
        (dict(springs=jnp.array([[0.0, 1.0], [1.0, 2.0]])), "'springs' has dtype"),
    ],
)
def test_validation_names_the_field(change, match):
    base = jm.mesh.make_mesh(np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0]]), [[0, 1], [1, 2]], kind=0,
                        medial=[0, 1, 2])
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(base, **change)


def test_layout_mismatch_detected():
    m = jm.ribbon(n_medial=5)
    sp = np.asarray(m.springs).copy()
    sp[[0, 1]] = sp[[1, 0]]
    with pytest.raises(ValueError, match="does not match its Ladder layout"):
        dataclasses.replace(m, springs=jnp.asarray(sp))
    dataclasses.replace(m, springs=jnp.asarray(sp), layout=None)  # general topology is fine


def test_pytree_roundtrip_and_batch():
    m = jm.ribbon(n_medial=5)
    leaves, tree = jax.tree_util.tree_flatten(m)
    assert jax.tree_util.tree_unflatten(tree, leaves).layout == m.layout
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *([m] * 3))
    assert batch.x.shape == (3, 15, 2)  # leading batch axes are allowed
    # tree_map with non-array leaves must not trip validation
    jax.tree_util.tree_map(lambda a: None, m)
    jax.tree_util.tree_map(lambda a: True, m)


def test_jax_rebuilds_a_mesh_without_checks_but_construction_still_checks():
    """A pytree rebuilt by JAX (jit outputs, tree_map) is not validated again (each check read every
    array back from the device); the constructor and ``dataclasses.replace`` still validate, and the
    key paths name the fields."""
    m = jm.ribbon(n_medial=5)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(m)[0]]
    assert paths[:3] == [".x", ".v", ".mass"] and len(paths) == 11
    out = jax.jit(lambda mesh: dataclasses.replace(mesh, x=2.0 * mesh.x))(m)
    assert isinstance(out, jm.Mesh) and out.layout == m.layout
    np.testing.assert_allclose(np.asarray(out.x), 2.0 * np.asarray(m.x))
    negative = jax.tree_util.tree_map(lambda a: -a if a.dtype.kind == "f" else a, m)  # no check on rebuild
    assert float(negative.mass.min()) < 0
    with pytest.raises(ValueError, match="'mass' must be > 0"):
        dataclasses.replace(negative, x=negative.x)
    with pytest.raises(ValueError, match="'mass' must be > 0"):
        jm.Mesh(**{f: getattr(negative, f) for f in ("x", "v", "mass", "springs", "rest", "ks", "kd", "kind",
                                                      "medial", "left", "right")})


def test_mesh_json_roundtrip(tmp_path):
    m = jm.templates.arch(n_medial=8, dtype="float64")
    p = jm.save_mesh(tmp_path / "mesh.json", m, meta={"source": "test"})
    obj = json.loads(p.read_text())
    assert obj["version"] == 1 and obj["format"] == "jaxmesh.mesh"
    back = jm.load_mesh(p, dtype="float64")
    for f in ("x", "v", "mass", "springs", "rest", "ks", "kd", "kind", "medial", "left", "right"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(m, f)))
    assert back.layout == m.layout


def test_mesh_json_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        jm.load_mesh(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        jm.load_mesh(bad)
    m = jm.ribbon(n_medial=4)
    p = jm.save_mesh(tmp_path / "m.json", m)
    obj = json.loads(p.read_text())
    obj["version"] = 99
    p.write_text(json.dumps(obj))
    with pytest.raises(ValueError, match="version 99"):
        jm.load_mesh(p)


def test_save_refuses_nan_and_keeps_old_file(tmp_path):
    m = jm.ribbon(n_medial=4)
    p = jm.save_mesh(tmp_path / "m.json", m)
    before = p.read_text()
    nan_mesh = jax.tree_util.tree_map(lambda a: a, m)
    object.__setattr__(nan_mesh, "x", m.x.at[0, 0].set(jnp.nan))  # bypass validation on purpose
    with pytest.raises(ValueError, match="NaN"):
        jm.save_mesh(p, nan_mesh)
    assert p.read_text() == before
    assert [q.name for q in tmp_path.iterdir()] == ["m.json"]  # no temporary left behind


def test_outline_index_is_numpy_on_a_concrete_mesh_and_traces_under_jit():
    """The outline order medial[0], left..., medial[-1], right reversed: numpy for a concrete mesh, the same
    indices as a JAX array under a trace."""
    mesh = jm.ribbon(n_medial=5)
    med, left, right = (np.asarray(a) for a in (mesh.medial, mesh.left, mesh.right))
    want = np.concatenate([med[:1], left, med[-1:], right[::-1]])
    idx = mesh.outline_index()
    assert isinstance(idx, np.ndarray) and np.array_equal(idx, want)
    traced = jax.jit(lambda m: m.outline_index())(mesh)
    assert isinstance(traced, jax.Array) and np.array_equal(np.asarray(traced), want)
    np.testing.assert_array_equal(np.asarray(mesh.boundary_polygon()), np.asarray(mesh.x)[want])


def test_to_device_many_equals_to_device_pair_by_pair():
    from jaxmesh.geometry import to_device, to_device_many

    pairs = [(np.arange(5, dtype=np.int64), None), ([0.5, 1.5], np.float32), (2.0, np.float32),
             (np.ones((2, 3)), None)]
    for got, (x, dtype) in zip(to_device_many(*pairs), pairs, strict=True):
        want = to_device(x, dtype)
        assert isinstance(got, jax.Array) and got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_value_checks_read_back_only_fields_not_checked_before(monkeypatch):
    """A jax array that passed a field's value checks is not read back again in a new mesh (a fit rebuilds
    its mesh with new positions at every stage); a new array, or a numpy one (mutable), is still checked."""
    from jaxmesh import mesh as mesh_mod

    m = jm.ribbon(n_medial=5)
    m = dataclasses.replace(m, rest=m.rest + 0.0, ks=m.ks + 0.0)  # fresh jax arrays, checked once here
    read = []
    real = jax.device_get
    monkeypatch.setattr(mesh_mod.jax, "device_get", lambda tree: read.append(len(tree)) or real(tree))
    dataclasses.replace(m, x=m.x + 1.0, v=m.v * 0.0)
    assert read == []  # x and v have no value checks, the rest passed them before
    dataclasses.replace(m, rest=m.rest * 2.0)
    assert read == [1]  # only the new rest lengths
    with pytest.raises(ValueError, match="'rest' must be finite and >= 0"):
        dataclasses.replace(m, rest=m.rest.at[0].set(-1.0))
    with pytest.raises(ValueError, match="'ks' must be finite and >= 0"):
        dataclasses.replace(m, ks=m.ks.at[1].set(jnp.nan))
    host = np.asarray(m.kd).copy()
    dataclasses.replace(m, kd=host)
    host[0] = -1.0  # changed in place after it passed: numpy leaves are checked every time
    with pytest.raises(ValueError, match="'kd' must be finite and >= 0"):
        dataclasses.replace(m, kd=host)
