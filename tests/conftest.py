"""Test configuration: float32, as users run jaxmesh, with float64 only where a test asks for it (the
``x64`` marker, on a module or a test), strict rank promotion, headless matplotlib."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# the commands the tests run in process or as subprocesses compile as they would without a cache; the cache
# itself is tested on its own folder (tests/test_cache.py)
os.environ.setdefault("JAXMESH_CACHE_DIR", "off")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxmesh as jm  # noqa: E402


def pytest_configure(config):
    config.addinivalue_line("markers", "x64: run with jax_enable_x64 on (float64 available), for this test or module")


def _x64(node):
    """A context that turns jax_enable_x64 on for a node marked ``x64`` (and back after), else nothing."""
    import contextlib

    @contextlib.contextmanager
    def on():
        prev = jax.config.jax_enable_x64
        jax.config.update("jax_enable_x64", True)
        try:
            yield
        finally:
            jax.config.update("jax_enable_x64", prev)

    return on() if node.get_closest_marker("x64") is not None else contextlib.nullcontext()


@pytest.fixture(autouse=True, scope="module")
def _x64_module(request):
    """float64 for a module marked ``x64`` (``pytestmark``), its module-scoped fixtures included: an autouse
    fixture of the module's scope is set up before them."""
    with _x64(request.node):
        yield


@pytest.fixture(autouse=True)
def _x64_test(request):
    """float64 for a single test marked ``x64``. Every other test runs in float32, the dtype of jaxmesh's
    users."""
    with _x64(request.node):
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def perturbed(mesh, scale=1.0, seed=0):
    """The mesh with its positions jittered by N(0, scale^2) px (rest lengths kept)."""
    import dataclasses

    import jax.numpy as jnp

    r = np.random.default_rng(seed).normal(size=mesh.x.shape) * scale
    return dataclasses.replace(mesh, x=mesh.x + jnp.asarray(r, mesh.x.dtype))


@pytest.fixture
def small_ribbon():
    dtype = "float64" if jax.config.jax_enable_x64 else "float32"  # float64 in the tests marked x64
    return jm.ribbon(n_medial=7, length=60.0, width=16.0, center=(50.0, 50.0), dtype=dtype)


def pytest_collection_modifyitems(config, items):
    """Run the cohort tests last. They start Dask clusters, whose client keeps an event-loop thread in this
    process; twice, with that thread alive, a later XLA compilation in this process crashed (a segfault in
    test_operators, an abort in test_gradfit, both inside backend_compile_and_load). Nothing after them
    compiles, so their state cannot reach another test."""
    items.sort(key=lambda item: item.nodeid.startswith("tests/test_cohort.py"))


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after each test module. One pytest process compiles thousands of XLA
    programs; kept alive, each holds its JIT code mappings, and twice a long run crashed inside a later XLA
    compilation (a segfault, an abort) while every file alone passed."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()
