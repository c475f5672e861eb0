"""JAX's persistent compilation cache for jaxmesh's commands: compiled programs survive the process.

Every ``jaxmesh`` command (and every cohort worker) turns it on before its first compilation, so that
a second process on a problem of the same shapes loads its programs from disk instead of compiling
them (tens of seconds of XLA compilation become a fraction of a second). Shapes are bucketed so that
nearby problems share programs: image fields are padded to multiples of
:data:`jaxmesh.image.field.FIELD_BUCKET` px, boundary samples per edge are quantised, and the mesh's
node count is ``3 n_medial``.

Where: ``$JAXMESH_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxmesh/xla``, else
``~/.cache/jaxmesh/xla``. Off: ``jaxmesh --no-cache ...`` or ``JAXMESH_CACHE_DIR=off``. The cache is a
trusted store (JAX runs what it finds there): keep it in a folder only you can write.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "enable_compilation_cache"]

_OFF = ("", "0", "off", "none", "false")


def cache_dir() -> Path | None:
    """The cache folder jaxmesh uses, or None when ``JAXMESH_CACHE_DIR`` turns it off."""
    env = os.environ.get("JAXMESH_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jaxmesh" / "xla"


def enable_compilation_cache(path=None) -> Path | None:
    """Turn on JAX's persistent compilation cache at ``path`` (default :func:`cache_dir`); every program counts.

    Call it before the first compilation. Returns the folder, or None when the cache is off or the folder
    cannot be made (a read-only home, say: jaxmesh then compiles as it would without a cache).
    """
    import jax

    folder = Path(path).expanduser() if path is not None else cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return folder
