"""The README's tour runs as written, and its Quick start is exactly two commands."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_quick_start_is_two_commands():
    text = README.read_text()
    block = text.split("## Quick start", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    commands = [line for line in block.strip().splitlines() if line.strip()]
    assert commands == ['pip install . && jaxmesh demo', 'pip install -e ".[dev]" && python -m pytest']


def test_ci_runs_the_readme_test_command():
    ci = (README.parent / ".ci" / "run").read_text()
    assert 'pip install -e ".[dev]" && python -m pytest' in ci


def test_tour_runs():
    code = re.search(r"## A tour\s+```python\n(.*?)```", README.read_text(), re.S).group(1)
    namespace = {}
    exec(compile(code, "README tour", "exec"), namespace)  # noqa: S102 - our own README
    from jaxmesh.metrics import dice

    assert dice(namespace["mask"], namespace["reference"]) > 0.9
    assert namespace["bent"].x.shape == namespace["mesh"].x.shape


def test_results_section_is_generated_from_the_results_files():
    """The README's tables are the experiments' own files, assembled by experiments/update_readme.py."""
    import subprocess
    import sys

    script = README.parent / "experiments" / "update_readme.py"
    r = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    text = README.read_text()
    for rel in re.findall(r'(?:src="|\]\()(results/[^")]+)', text):
        assert (README.parent / rel).exists(), rel  # every figure the README shows is in the repository
