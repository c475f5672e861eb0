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
