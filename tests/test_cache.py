"""The persistent compilation cache of the jaxmesh command (jaxmesh.cache)."""

import os
import subprocess
import sys

import pytest

from jaxmesh.cache import cache_dir


def test_cache_dir_rules(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXMESH_CACHE_DIR", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
    for off in ("off", "0", "", "None"):
        monkeypatch.setenv("JAXMESH_CACHE_DIR", off)
        assert cache_dir() is None
    monkeypatch.delenv("JAXMESH_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "jaxmesh" / "xla"


@pytest.mark.parametrize("flag", [[], ["--no-cache"]])
def test_a_command_fills_the_cache_unless_told_not_to(tmp_path, flag):
    """A jaxmesh command run as a user runs it writes compiled programs to JAXMESH_CACHE_DIR; --no-cache
    (anywhere on the line) writes none, and the command still works."""
    cache = tmp_path / "cache"
    env = dict(os.environ, JAXMESH_CACHE_DIR=str(cache))
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "jaxmesh", "deform", "--op", "bulge at=0.5 radius=40 amplitude=1.5",
                          "--steps", "200", "--out", str(out), *flag], env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert (out / "mesh.json").is_file()
    entries = list(cache.glob("*")) if cache.exists() else []
    if flag:
        assert not entries
    else:
        assert len(entries) >= 3  # the scan and the stability bound at least
        assert oct(cache.stat().st_mode & 0o777) == "0o700"


# --- traced programs kept on disk (jaxmesh.cache.Program) -----------------------------------------------------


@pytest.fixture
def program_dir(tmp_path, monkeypatch):
    """Exported programs go to a fresh folder (XLA's own persistent cache stays as it is in this process)."""
    from jaxmesh import cache

    monkeypatch.setattr(cache, "_PROGRAM_DIR", tmp_path)
    return tmp_path


def _counting_program():
    """A fresh Program of a small function whose Python body counts its traces."""
    import jax.numpy as jnp

    from jaxmesh.cache import Program

    traces = []

    def scaled_sum(x, w, *, power):
        traces.append(x.shape)
        return {"s": jnp.sum(w * x**power), "y": x * w}

    return Program(scaled_sum, static_argnames=("power",)), traces


def test_a_program_on_disk_is_called_without_tracing_and_gives_the_jit_values(program_dir):
    import jax
    import jax.numpy as jnp
    import numpy as np

    x = jnp.linspace(0.0, 1.0, 7)
    f, traces = _counting_program()
    want = jax.jit(f._fun, static_argnames=("power",))(x, 0.5, power=3)
    traces.clear()
    got = f(x, 0.5, power=3)
    assert len(traces) == 1 and len(list((program_dir / "programs").glob("scaled_sum-*.bin"))) == 1
    np.testing.assert_array_equal(np.asarray(got["s"]), np.asarray(want["s"]))
    np.testing.assert_array_equal(np.asarray(got["y"]), np.asarray(want["y"]))
    f(x + 1.0, 2.0, power=3)  # same shapes: the program in memory
    assert len(traces) == 1
    again, traces2 = _counting_program()  # as a new process would: nothing in memory
    res = again(x, 0.5, power=3)
    assert traces2 == [] and isinstance(res, dict)
    np.testing.assert_array_equal(np.asarray(res["y"]), np.asarray(want["y"]))
    again(x, 0.5, power=2)  # another static argument: another program
    again(jnp.ones(3), 0.5, power=2)  # another shape: another program
    assert len(traces2) == 2 and len(list((program_dir / "programs").glob("scaled_sum-*.bin"))) == 3


def test_a_program_falls_back_to_jit_inside_traces_and_when_its_file_is_corrupt(program_dir):
    import jax
    import jax.numpy as jnp
    import numpy as np

    x = jnp.linspace(0.0, 1.0, 5)
    f, traces = _counting_program()
    g = jax.grad(lambda w: f(x, w, power=2)["s"])(0.5)  # a tracer argument: the plain jit, differentiable
    np.testing.assert_allclose(float(g), float(np.sum(np.asarray(x) ** 2)), rtol=1e-6)
    assert not (program_dir / "programs").exists()
    f(x, 0.5, power=2)
    (path,) = (program_dir / "programs").glob("scaled_sum-*.bin")
    path.write_bytes(b"not a program")
    again, traces2 = _counting_program()
    np.testing.assert_allclose(float(again(x, 0.5, power=2)["s"]), 0.5 * float(np.sum(np.asarray(x) ** 2)), rtol=1e-6)
    assert len(traces2) == 1 and path.read_bytes() != b"not a program"  # exported again, over the bad file


def test_a_program_is_not_reused_by_changed_sources(program_dir, monkeypatch):
    import jax.numpy as jnp

    from jaxmesh import cache

    f, _ = _counting_program()
    f(jnp.ones(4), 1.0, power=1)
    monkeypatch.setattr(cache, "_SOURCE_DIGEST", "another version of jaxmesh")
    again, traces = _counting_program()
    again(jnp.ones(4), 1.0, power=1)
    assert len(traces) == 1 and len(list((program_dir / "programs").glob("*.bin"))) == 2


@pytest.mark.parametrize("method", ["dynamic", "gradient"])
def test_the_fit_through_programs_on_disk_equals_the_fit_without(program_dir, method):
    """The fit's compiled stages (pose grid, pose dynamics, stability bound, settle; the gradient stages and
    the closing shape) exported, then loaded by a fresh process's view of them: the same mask and mesh as
    without the cache, to the bit."""
    import numpy as np

    import jaxmesh as jm
    from jaxmesh import cache, data, stability
    from jaxmesh.fitting import common, gradient, posing
    from jaxmesh.simulate import _simulate_core

    img, _, _ = data.load_mni_slice(0, resolution=2)
    init = jm.transform_mask(data.load_mni_slice(6, resolution=2)[1], translation=(1.0, 1.0))
    programs = (common.grid_energies, common.boundary_energy, posing.pose_dynamics, stability.dt_bound,
                _simulate_core, gradient._stage_program, gradient._rest_shape)
    names = {"grid_energies", "boundary_energy", "pose_dynamics", "dt_bound", "_simulate_core"}
    names |= {"_stage_program", "_rest_shape"} if method == "gradient" else set()

    def fit():
        mask, mesh, _ = jm.segment(img, init, n_medial=16, method=method)
        return np.asarray(mask), np.asarray(mesh.x)

    for p in programs:
        p._loaded.clear()  # programs loaded by an earlier test live in another folder
    exported = fit()
    assert {p.name.split("-")[0] for p in (program_dir / "programs").glob("*.bin")} >= names
    for p in programs:
        p._loaded.clear()  # as a new process: every program comes from disk
    loaded = fit()
    cache_off = None
    try:
        cache._PROGRAM_DIR, cache_off = None, fit()
    finally:
        cache._PROGRAM_DIR = program_dir
    for a, b in ((exported, loaded), (exported, cache_off)):
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])


def test_a_folder_other_users_can_write_is_refused(tmp_path):
    """The cache runs what it loads, so a group- or world-writable folder is refused with one warning line,
    and the command still works (it compiles as it would without a cache)."""
    from jaxmesh.cache import untrusted

    cache = tmp_path / "shared"
    cache.mkdir()
    assert untrusted(cache) is None
    os.chmod(cache, 0o777)
    assert "can be written by other users (mode 777)" in untrusted(cache)
    os.chmod(cache, 0o700)
    (cache / "programs").mkdir(mode=0o775)
    os.chmod(cache / "programs", 0o775)
    assert "programs can be written by other users" in untrusted(cache)
    os.chmod(cache / "programs", 0o700)
    link = tmp_path / "link"
    link.symlink_to(cache)
    assert "symbolic link" in untrusted(link)

    os.chmod(cache, 0o1777)  # like /tmp
    env = dict(os.environ, JAXMESH_CACHE_DIR=str(cache))
    res = subprocess.run([sys.executable, "-m", "jaxmesh", "deform", "--op", "bulge at=0.5 radius=40 amplitude=1.5",
                          "--steps", "200", "--out", str(tmp_path / "out")], env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    warned = [line for line in res.stderr.splitlines() if "compilation cache not used" in line]
    assert len(warned) == 1 and "chmod go-w" in warned[0] and warned[0].startswith("jaxmesh: warning:"), res.stderr
    assert sorted(p.name for p in cache.iterdir()) == ["programs"]  # nothing compiled was written or read
