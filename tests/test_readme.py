"""The README's example and the tour run as written, the Quick start is exactly two commands, the README
stays a front page, and the docs' results pages are the experiments' own files."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"


def test_quick_start_is_two_commands():
    text = README.read_text()
    block = text.split("## Quick start", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    commands = [line for line in block.strip().splitlines() if line.strip()]
    assert commands == ['pip install . && jaxmesh demo', 'pip install -e ".[dev]" && python -m pytest']


def test_ci_runs_the_readme_test_command_and_builds_the_docs_strictly():
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install -e ".[dev]" && python -m pytest' in ci
    assert re.search(r"sphinx-build .*-W", ci), "the docs must build with warnings as errors in .ci/run"


def test_the_readme_is_a_front_page():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    for heading in ("## Install", "## Quick start", "## `jaxmesh cc`: inputs and outputs", "## The measures",
                    "## Headline numbers", "## Limitations", "## Documentation"):
        assert heading in text, heading
    assert "jax[cuda" in text  # the JAX GPU wheels


def _python_block(path, after):
    return re.search(rf"{re.escape(after)}\s+```python\n(.*?)```", path.read_text(), re.S).group(1)


def test_the_readme_example_runs(capsys):
    namespace = {}
    exec(compile(_python_block(README, "## In Python"), "README example", "exec"), namespace)  # noqa: S102
    from jaxmesh.metrics import dice

    assert dice(namespace["mask"], namespace["reference"]) > 0.9
    assert re.fullmatch(r"\d+ mm2, \d+\.\d mm thick\n", capsys.readouterr().out)


def test_tour_runs():
    """Every Python block of the tour, in order, in one namespace."""
    namespace = {}
    blocks = re.findall(r"```python\n(.*?)```", (DOCS / "guide" / "tour.md").read_text(), re.S)
    assert len(blocks) >= 2
    for i, code in enumerate(blocks):
        exec(compile(code, f"tour block {i}", "exec"), namespace)  # noqa: S102 - our own docs
    from jaxmesh.metrics import dice

    assert dice(namespace["mask"], namespace["reference"]) > 0.9
    assert namespace["bent"].x.shape == namespace["mesh"].x.shape


def test_the_results_pages_are_generated_from_the_results_files():
    """The tables of docs/ and the README's headline are the experiments' own files, assembled by
    experiments/update_docs.py, and every figure a page shows is in the repository."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "update_docs.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    pages = [README, *DOCS.glob("*.md"), *DOCS.glob("guide/*.md")]
    n = 0
    for page in pages:
        for rel in re.findall(r'(?:src="|\]\()((?:\.\./)*results/[^")]+)', page.read_text()):
            assert (page.parent / rel).resolve().exists(), f"{page.name}: {rel}"
            n += 1
    assert n > 30
