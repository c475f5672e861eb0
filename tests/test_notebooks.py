"""Every notebook in notebooks/ executes without error (nbclient), and is saved without outputs."""

from pathlib import Path

import nbclient  # the dev extra brings nbclient, nbformat and ipykernel
import nbformat
import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 3, NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_saved_without_outputs(path):
    book = nbformat.read(path, as_version=4)
    for cell in book.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name}: clear the outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path):
    book = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(book, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError, naming the cell, on any error
    errors = [o for c in book.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    assert sum(len(c.outputs) for c in book.cells if c.cell_type == "code") > 0  # it ran and showed something


def test_write_your_own_fit_is_short_and_uses_public_names_only():
    """The "write your own fit" notebook fits pose, modes and an operator amplitude with optax in at most 40
    lines of code (blank lines, comments and docstrings aside), through public names only: no ``_name`` of
    jaxmesh, and every ``jm.X.Y`` it reads is in its package's ``__all__``."""
    import re

    import jaxmesh as jm

    book = nbformat.read(NOTEBOOKS[0].parent / "06_write_your_own_fit.ipynb", as_version=4)
    code = "\n".join(c.source for c in book.cells if c.cell_type == "code")
    lines = [s for s in (line.strip() for line in code.splitlines()) if s and not s.startswith(("#", "%", '"""'))]
    assert len(lines) <= 40, len(lines)
    assert "jax.grad" in code or "jax.value_and_grad" in code
    assert "optax." in code and "jm.simulate(" in code  # the optax loop and the explicit integrator's check
    assert not re.search(r"\b(?:jm|jaxmesh)(?:\.\w+)*\._\w", code)
    import types

    for pkg, name in re.findall(r"\bjm\.(\w+)\.(\w+)", code):
        assert pkg in jm.__all__ or isinstance(getattr(jm, pkg), types.ModuleType), pkg
        if isinstance(getattr(jm, pkg), types.ModuleType):
            assert name in getattr(jm, pkg).__all__, f"jm.{pkg}.{name}"
    for mod, names in re.findall(r"from (jaxmesh[\w.]*) import ([\w, ]+)", code):
        module = __import__(mod, fromlist=["_"])
        assert all(n.strip() in module.__all__ for n in names.split(",")), (mod, names)
