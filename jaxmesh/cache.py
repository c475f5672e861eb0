"""Compiled programs that survive the process, for jaxmesh's commands.

Every ``jaxmesh`` command (and every cohort worker) turns the cache on before its first compilation
(:func:`enable_compilation_cache`), so that a second process on a problem of the same shapes pays
neither the tracing nor the XLA compilation of the fit's programs again. Two stores:

- ``<cache>/programs``: the fit's compiled stages (:func:`program`: the pose grid, the pose
  dynamics, the stability bound, the spring-mass scan) exported with ``jax.export`` after their
  first trace, keyed by function, static arguments, argument shapes and dtypes, the jaxmesh source
  digest and the jax version. A later process calls them without running their Python again.
- The rest of the folder: JAX's persistent compilation cache of XLA executables (every program
  counts, however fast it compiled).

Shapes are bucketed so that nearby problems share programs: image fields are padded to a ladder of
sizes (:func:`jaxmesh.image.bucket_size`), boundary samples per edge are quantised, and the mesh's
node count is ``3 n_medial``.

Where: ``$JAXMESH_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxmesh/xla``, else
``~/.cache/jaxmesh/xla``. Off: ``jaxmesh --no-cache ...`` or ``JAXMESH_CACHE_DIR=off``. The cache is a
trusted store (JAX runs what it finds there), so a folder that another user owns or that group or others
can write (``chmod g+w``, ``/tmp`` itself) is refused with a one-line warning, and the command compiles
as it would without a cache. Entries of
older jaxmesh or jax versions are never loaded, only left behind: delete the folder to reclaim them.
"""
from __future__ import annotations

import os
import stat
import warnings
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Program", "cache_dir", "enable_compilation_cache", "program", "untrusted"]

_OFF = ("", "0", "off", "none", "false")


def cache_dir() -> Path | None:
    """The cache folder jaxmesh uses, or None when ``JAXMESH_CACHE_DIR`` turns it off."""
    env = os.environ.get("JAXMESH_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jaxmesh" / "xla"


def untrusted(folder) -> str | None:
    """Why ``folder`` (or its ``programs`` store) is not safe to load compiled code from, or None.

    Unsafe: owned by another user, or writable by group or others (a ``chmod 1777`` folder included), or
    a symbolic link. Another user who can write there could plant a program that jaxmesh would run.
    """
    folder = Path(folder)
    uid = os.getuid() if hasattr(os, "getuid") else None
    for f in (folder, folder / "programs"):
        try:
            st = f.lstat()
        except FileNotFoundError:
            continue
        if stat.S_ISLNK(st.st_mode):
            return f"{f} is a symbolic link"
        if uid is not None and st.st_uid != uid:
            return f"{f} belongs to another user (uid {st.st_uid})"
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            return f"{f} can be written by other users (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def enable_compilation_cache(path=None) -> Path | None:
    """Turn on both stores at ``path`` (default :func:`cache_dir`): exported programs and XLA's executables.

    Call it before the first compilation. Returns the folder, or None when the cache is off, the folder
    cannot be made (a read-only home, say: jaxmesh then compiles as it would without a cache), or it is
    not safe to load code from (:func:`untrusted`; a one-line ``UserWarning`` says why and what to do).
    """
    import jax

    folder = Path(path).expanduser() if path is not None else cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return None
    why = untrusted(folder)
    if why is not None:
        warnings.warn(f"compilation cache not used: {why}; run 'chmod go-w {folder}' if it is yours, or set "
                      "JAXMESH_CACHE_DIR to a folder only you can write", UserWarning, stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    global _PROGRAM_DIR
    _PROGRAM_DIR = folder
    return folder


# --- compiled programs that skip tracing: jax.export on disk ---------------------------------------------------

#: The folder of exported programs while the cache is on (set by :func:`enable_compilation_cache`).
_PROGRAM_DIR: Path | None = None
_SOURCE_DIGEST: str | None = None


def _source_digest() -> str:
    """A digest of every jaxmesh source file and of the jax and jaxlib versions: a program exported by other
    code is never loaded."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        import hashlib

        import jax
        import jaxlib

        h = hashlib.sha256(f"{jax.__version__} {jaxlib.__version__}".encode())
        root = Path(__file__).resolve().parent
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


def _weak(x) -> bool:
    """A weakly typed leaf: a Python number, or a JAX array that carries weak_type."""
    return isinstance(x, (bool, int, float, complex)) or bool(getattr(x, "weak_type", False))


class Program:
    """A jitted function whose traced program is kept on disk (``jax.export``) while the cache is on.

    Calling it with concrete arrays looks its program up by (function, static arguments, argument tree,
    shapes and dtypes, jaxmesh source digest, jax version and configuration): in memory first, then in
    ``<cache>/programs``. A program found on disk is called without tracing or lowering the Python
    function again; its XLA compilation then comes from JAX's persistent cache. So a second process
    pays neither the tracing nor the compilation of the fit's programs. Inside a trace (``grad``,
    ``vmap``, another ``jit``), with the cache off, or for a function the exporter refuses, it is the
    plain ``jax.jit`` of the function; the values are the same either way.
    """

    def __init__(self, fun, static_argnames=(), static_argnums=()):
        import functools
        import inspect

        import jax

        self._fun = fun
        self._sig = inspect.signature(fun)
        params = list(self._sig.parameters)
        self._static = tuple(static_argnames) + tuple(params[i] for i in static_argnums)
        self._jit = jax.jit(fun, static_argnames=self._static)
        self._exportable = all(p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in self._sig.parameters.values())
        self._loaded: dict[str, Any] = {}
        self._keys: dict[tuple, str | None] = {}
        self._refused = False
        functools.update_wrapper(self, fun)

    def __getattr__(self, name):  # lower, trace, _cache_size, ... of the plain jit
        return getattr(self.__dict__["_jit"], name)

    def __call__(self, *args, **kwargs):
        if _PROGRAM_DIR is None or not self._exportable or self._refused:
            return self._jit(*args, **kwargs)
        import jax

        bound = self._sig.bind(*args, **kwargs)
        bound.apply_defaults()
        statics = {n: bound.arguments[n] for n in self._static}
        dynamic = {n: v for n, v in bound.arguments.items() if n not in self._static}
        leaves, tree = jax.tree_util.tree_flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self._jit(*args, **kwargs)
        key = self._memo_key(statics, tree, leaves)
        if key is None:
            return self._jit(*args, **kwargs)
        entry = self._loaded.get(key) or self._load(key) or self._export(key, statics, tree, leaves)
        if entry is None:
            return self._jit(*args, **kwargs)
        call, out_tree = entry
        # one signature per program: every leaf a strongly typed array committed to the default device, so
        # that the call's wrapper is traced and loaded once, not once per mix of Python numbers, fresh
        # transfers (uncommitted) and outputs of other programs (committed)
        # (one batched transfer for all of them: a transfer costs about as much as the call)
        device = jax.devices()[0]
        todo = [i for i, x in enumerate(leaves) if not getattr(x, "committed", False) or _weak(x)]
        if todo:
            leaves = list(leaves)
            for i, x in zip(todo, jax.device_put([np.asarray(leaves[i]) for i in todo], device)):
                leaves[i] = x
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves))

    def _memo_key(self, statics, tree, leaves):
        """:meth:`_key`, remembered per (statics, tree, leaf types, shapes and dtypes, x64, matmul precision):
        the repr and hash of the full key cost about a millisecond a call."""
        import jax

        try:
            fast = (tuple(sorted(statics.items())), tree,
                    tuple((type(x), np.shape(x), str(getattr(x, "dtype", "")), _weak(x)) for x in leaves),
                    jax.config.jax_enable_x64, jax.config.jax_default_matmul_precision)
            hash(fast)
        except TypeError:  # an unhashable static argument
            return self._key(statics, tree, leaves)
        if fast not in self._keys:
            self._keys[fast] = self._key(statics, tree, leaves)
        return self._keys[fast]

    def _key(self, statics, tree, leaves):
        import hashlib

        import jax
        from jax.api_util import shaped_abstractify

        text = repr((self._fun.__module__, self._fun.__qualname__, sorted(statics.items()), str(tree),
                     [str(shaped_abstractify(x)) for x in leaves], jax.default_backend(),
                     jax.config.jax_enable_x64, jax.config.jax_default_matmul_precision, _source_digest()))
        if " at 0x" in text:  # an object without a stable repr: no key that a later process would find
            return None
        return hashlib.sha256(text.encode()).hexdigest()

    def _path(self, key):
        return _PROGRAM_DIR / "programs" / f"{self._fun.__name__}-{key[:40]}.bin"

    def _load(self, key):
        import pickle

        import jax

        path = self._path(key)
        try:
            blob = pickle.loads(path.read_bytes())
            exported = jax.export.deserialize(bytearray(blob["exported"]))
        except Exception:  # noqa: BLE001 - missing, truncated or corrupt: export it again
            return None
        entry = (jax.jit(exported.call), blob["out_tree"])
        self._loaded[key] = entry
        return entry

    def _export(self, key, statics, tree, leaves):
        import os
        import pickle
        import tempfile

        import jax
        from jax.api_util import shaped_abstractify

        out_tree = []

        def flat(*xs):
            out = self._fun(**jax.tree_util.tree_unflatten(tree, xs), **statics)
            out_leaves, t = jax.tree_util.tree_flatten(out)
            out_tree.append(t)
            return tuple(out_leaves)

        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)
                 for a in map(shaped_abstractify, leaves)]
        try:
            exported = jax.export.export(jax.jit(flat))(*specs)
            blob = pickle.dumps(dict(exported=bytes(exported.serialize()), out_tree=out_tree[-1]))
        except Exception as exc:  # noqa: BLE001 - an unexportable program (a host callback, an unstable custom call)
            import logging

            logging.getLogger("jaxmesh.cache").info("%s is not kept on disk: %s", self._fun.__qualname__, exc)
            self._refused = True
            return None
        path = self._path(key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
            with os.fdopen(fd, "wb") as fh:
                fh.write(blob)
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only cache: the program still runs, from memory
        entry = (jax.jit(exported.call), out_tree[-1])
        self._loaded[key] = entry
        return entry


def program(fun=None, *, static_argnames=(), static_argnums=()):
    """Decorator: ``jax.jit`` whose traced program a later process loads from disk (:class:`Program`)."""
    if fun is None:
        return lambda f: Program(f, static_argnames=static_argnames, static_argnums=static_argnums)
    return Program(fun, static_argnames=static_argnames, static_argnums=static_argnums)
