"""The house rules, checked from the source: layers, no cycles, no private names across modules, size."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _architecture():
    spec = importlib.util.spec_from_file_location("architecture", ROOT / "experiments" / "architecture.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_import_points_down_a_layer():
    arch = _architecture()
    mods = arch.modules()
    bad = arch.violations(mods, arch.imports(mods))
    assert not bad, "\n".join(bad)
    # the check sees imports inside functions: a module of the bottom layer reaching up would be caught
    edges = arch.imports(mods)
    assert "simulate" in edges["fitting.relax"] and "fitting.dynamic" in edges["fitting.segment"]


def test_violation_is_detected(tmp_path, monkeypatch):
    """The check can fail: a fake bottom-layer module importing the fitting package is reported."""
    arch = _architecture()
    mods = dict(arch.modules())
    fake = tmp_path / "geometry_extra.py"
    fake.write_text("def f():\n    from .fitting import segment\n    return segment\n")
    monkeypatch.setattr(arch, "PKG", tmp_path)  # resolve the fake as if it lived in jaxmesh/
    mods["geometry"] = fake
    edges = arch.imports(mods)
    assert any("geometry" in line and "fitting" in line for line in arch.violations(mods, edges))


def test_module_table_is_current():
    """results/architecture/modules.md (copied into docs/architecture.md) lists exactly today's modules."""
    arch = _architecture()
    assert (ROOT / "results" / "architecture" / "modules.md").read_text() == arch.module_table(arch.modules()), (
        "run python experiments/architecture.py and python experiments/update_docs.py")


def test_no_cycles_private_names_or_long_modules():
    arch = _architecture()
    mods = arch.modules()
    edges = arch.imports(mods)
    assert not arch.cycles(mods, edges)
    assert not arch.private_uses(mods)
    long = {m: p.read_text().count("\n") for m, p in mods.items() if p.read_text().count("\n") > arch.MAX_LINES}
    assert not long


def test_cycle_and_private_use_are_detected(tmp_path):
    arch = _architecture()
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("from .b import g\n\ndef f():\n    return g()\n")
    b.write_text("def g():\n    from .a import f\n    from . import a as mod\n    return mod._hidden\n")
    mods = {"a": a, "b": b}
    assert arch.cycles(mods, arch.imports(mods))
    assert arch.private_uses(mods) == ["b uses mod._hidden"]


def test_the_public_surface_is_small_and_every_package_names_its_own():
    """The top level is what a notebook learns first (at most 40 names); every other name lives in its
    subpackage, each with an __all__ whose names all resolve; the names outside checks call are there."""
    import importlib

    import jaxmesh as jm

    assert len(jm.__all__) <= 40 and len(set(jm.__all__)) == len(jm.__all__)
    assert all(hasattr(jm, n) for n in jm.__all__)
    for name in ("ribbon", "simulate", "bulge", "stretch", "local_scale", "bend", "taper", "scale", "mesh_from_mask",
                 "rasterize", "save_mesh", "load_mesh", "segment", "ShapeModel", "load_model", "actuate",
                 "image_potential", "image_force", "load_volume", "measure", "Mesh", "SpringKind", "data"):
        assert name in jm.__all__, name
    assert callable(jm.data.load_mni_slice)
    for sub in ("actuation", "data", "fitting", "forces", "geometry", "image", "integrators", "io", "mesh", "meshing",
                "metrics", "morphometry", "operators", "phantoms", "pose", "shape", "stability", "templates",
                "transforms", "volume", "simulate", "cohort"):  # studio: an application, its modules name their own
        mod = importlib.import_module(f"jaxmesh.{sub}")
        assert isinstance(getattr(mod, "__all__", None), (list, tuple)) and mod.__all__, sub
        missing = [n for n in mod.__all__ if not hasattr(mod, n)]
        assert not missing, (sub, missing)
