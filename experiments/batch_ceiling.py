"""How fast a batch of fits could be on this CPU: the per-image work no batching removes, and how the
compiled work scales when it is vectorised.

Usage::

    python experiments/batch_ceiling.py [--slices 32] [--repeats 3] [--out results/batch]

A batched fit of ``B`` images still does, for each image, the numpy work outside jit: meshing the
init mask (skeleton and contour), the Gaussian-smoothed fields, and rasterising the result. And it
still runs each image's compiled dynamics. So for one image of a batch it costs at least
``numpy + r * compiled``, where ``compiled`` is the compiled work of a one-by-one fit and ``r`` is
the per-image cost of the vectorised program over the single one. The speed-up of any batch over
one by one is then at most ``total / (numpy + r * compiled)``.

Measured here, side by side on the same slices (the first ``--slices`` near starts of the test split,
as experiments/batch_throughput.py, no model, float32):

- ``total``: ``jm.segment`` one by one (the dynamic default and ``method="gradient"``), compiled;
- ``numpy``: the same image's meshing (``mesh_from_mask``), the fields the fit used (recorded from
  its :class:`~jaxmesh.fitting.common.FieldCache`), and ``rasterize`` of the fitted mesh;
- ``compiled``: a lower bound on the fit's compiled work, the time its Python thread is blocked
  waiting for compiled results (``cProfile``'s time in ``jax.Array._value``, the one place a result
  is awaited); compiled work that overlapped Python is not counted, so the true figure is larger;
- ``r``: 150 steps of the compiled dynamics (``simulate``'s core, eq. 4, springs plus the fit's
  image term) for one mesh, against the same program ``jax.vmap``-ed over 64 copies (each with its
  own copy of the fields), per image; and the same for the image term alone with the fields cropped
  to a 64 x 96 px window around the mesh, to separate the cache from the batching;
- ``threads``: the same one-by-one fits spread over a pool of 2 Python threads (``jm.segment`` per slice,
  ``concurrent.futures.ThreadPoolExecutor``) against one thread, alternated: what the second core gives
  a fit whose Python work holds the interpreter lock (the ceilings above assume one core).

Writes ``ceiling.md`` and ``ceiling.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import splits  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh.bench import median_time  # noqa: E402
from jaxmesh.fitting import common  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.meshing import mesh_from_mask, rasterize  # noqa: E402

METHODS = ("dynamic", "gradient")
STEPS = 150
ROUNDS = 15  # alternated timing rounds of the vmap comparison


def slices(n):
    """The first ``n`` (image, near-start init) of the test split, as experiments/batch_throughput.py."""
    out = [(c.image, splits.start_mask(c, "near"), c.name) for c in splits.cases("test")
           if c.dataset != "ITK subject" and c.pixel_mm == 1.0]
    return out[:n]


def fit(img, init, method):
    return jm.segment(img, init, method=method, dtype="float32")


def numpy_part(img, init, keys, mesh):
    """Seconds of the per-image numpy work: meshing the init, the fields in ``keys``, rasterising ``mesh``."""
    cfg = jm.DynamicConfig().in_pixels()
    t0 = time.perf_counter()
    mesh_from_mask(init, n_medial=cfg.model.n_medial, start="max_col", dtype="float32")
    t1 = time.perf_counter()
    fields = common.FieldCache(cfg, np.asarray(img, np.float32), init, np.float32)
    for kind, sigma in keys:
        fields.get(kind, sigma)
    t2 = time.perf_counter()
    rasterize(mesh, np.shape(img))
    return np.array([t1 - t0, t2 - t1, time.perf_counter() - t2])


def blocked_seconds(run):
    """Seconds ``run()`` spends in ``jax.Array._value`` (waiting for compiled results), by cProfile."""
    prof = cProfile.Profile()
    prof.enable()
    run()
    prof.disable()
    st = pstats.Stats(prof)
    return sum(v[2] for (file, _, name), v in st.stats.items() if name == "_value" and file.endswith("array.py"))


def per_slice(items, method, repeats):
    """One row per slice: total, numpy and blocked (compiled lower bound) seconds."""
    rows = []
    orig_get = common.FieldCache.get
    for img, init, name in items:
        keys = []

        def get(self, kind, sigma, _keys=keys):
            _keys.append((kind, float(sigma)))
            return orig_get(self, kind, sigma)

        common.FieldCache.get = get
        try:
            _, mesh, _ = fit(img, init, method)  # compiles, records the fields the fit uses
        finally:
            common.FieldCache.get = orig_get
        keys = sorted(set(keys))
        total = median_time(lambda: fit(img, init, method), repeats, warmup=False)
        blocked = float(np.median([blocked_seconds(lambda: fit(img, init, method)) for _ in range(repeats)]))
        parts = np.median([numpy_part(img, init, keys, mesh) for _ in range(repeats)], axis=0)
        rows.append(dict(slice=name, method=method, total=total, numpy=float(parts.sum()), meshing=float(parts[0]),
                         fields=float(parts[1]), raster=float(parts[2]), compiled_lb=blocked))
        print(rows[-1], flush=True)
    return rows


def vmap_ratio(item, batch=64, crop=None):
    """Per-image seconds of 150 compiled dynamics steps, one mesh against ``jax.vmap`` over ``batch`` copies."""
    import jax
    import jax.numpy as jnp

    from jaxmesh.integrators import get_integrator
    from jaxmesh.simulate import _simulate_core

    img, init, _ = item
    cfg = jm.DynamicConfig().in_pixels()
    mesh = mesh_from_mask(init, n_medial=cfg.model.n_medial, dtype="float32")
    image = np.asarray(img, np.float32)
    if crop is not None:  # a window around the mesh, the mesh moved into it
        lo = np.maximum(np.floor(np.asarray(mesh.x).min(axis=0)).astype(int) - 8, 0)
        image = image[lo[0]:lo[0] + crop[0], lo[1]:lo[1] + crop[1]]
        init = np.asarray(init)[lo[0]:lo[0] + crop[0], lo[1]:lo[1] + crop[1]]
        mesh = jm.transforms.transform_mesh(mesh, translation=(-float(lo[0]), -float(lo[1])))
    fields = common.FieldCache(cfg, image, init, np.float32)
    per_edge = common.samples_per_edge(mesh, cfg.energy.spacing)
    term = fields.terms(cfg.energy.sigmas[-1], mesh, polarity=1.0, per_edge=per_edge)
    integ = get_integrator(cfg.dynamics.integrator)
    inv_mass = 1.0 / mesh.mass
    dt = 0.9 * jm.max_stable_dt(mesh, integrator=cfg.dynamics.integrator, kv=cfg.dynamics.kv, forces=(term,))

    def core(m, terms):
        return _simulate_core._fun(m, dt, terms, inv_mass, 1e-9, None, None, integ=integ, steps=STEPS,
                                   record_every=None, checkpoint=False, use_tol=False, want_bound=False,
                                   structured=False)

    one = jax.jit(core)
    many = jax.jit(jax.vmap(core))
    stack = [jax.tree_util.tree_map(lambda a: jnp.stack([jnp.array(a)] * batch), t) for t in (mesh, (term,))]
    jax.block_until_ready(one(mesh, (term,)))
    jax.block_until_ready(many(*stack))
    singles, batched = [], []
    for _ in range(ROUNDS):  # alternated, so that a change in the machine's load hits both alike
        singles.append(median_time(lambda: jax.block_until_ready(one(mesh, (term,))), 1, warmup=False))
        batched.append(median_time(lambda: jax.block_until_ready(many(*stack)), 1, warmup=False) / batch)
    single, per_image = float(np.median(singles)), float(np.median(batched))
    return dict(field=f"{image.shape[0]} x {image.shape[1]} px", single_ms=1e3 * single, vmap_ms=1e3 * per_image,
                ratio=per_image / single)


def threads_ratio(items, method, repeats):
    """Seconds per slice of the one-by-one fits in one thread and over 2 threads, alternated, and the lowest
    Dice between a slice's two masks (1: the threads fit the same)."""
    def one_fit(item):
        return np.asarray(fit(item[0], item[1], method)[0])

    with ThreadPoolExecutor(2) as pool:
        list(pool.map(one_fit, items))  # compiled, and every thread has run once
        one, two = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            d1 = [one_fit(it) for it in items]
            one.append((time.perf_counter() - t) / len(items))
            t = time.perf_counter()
            d2 = list(pool.map(one_fit, items))
            two.append((time.perf_counter() - t) / len(items))
    return dict(method=method, one_thread=float(np.median(one)), two_threads=float(np.median(two)),
                speedup=float(np.median(one) / np.median(two)),
                min_dice_between=min(float(jm.metrics.dice(m1, m2)) for m1, m2 in zip(d1, d2)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--slices", type=int, default=32)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="results/batch")
    a = p.parse_args(argv)
    items = slices(a.slices)
    rows = [r for m in METHODS for r in per_slice(items, m, a.repeats)]
    ratios = [vmap_ratio(items[0]), vmap_ratio(items[0], crop=(64, 96))]
    for r in ratios:
        print(r, flush=True)
    threads = [threads_ratio(items, m, a.repeats) for m in METHODS]
    for t in threads:
        print(t, flush=True)
    r_full = ratios[0]["ratio"]
    summary = []
    for m in METHODS:
        sel = [r for r in rows if r["method"] == m]
        tot, npy, msh, fld, ras, comp = (float(np.mean([r[k] for r in sel]))
                                         for k in ("total", "numpy", "meshing", "fields", "raster", "compiled_lb"))
        summary.append(dict(method=m, slices=len(sel), total=tot, numpy=npy, meshing=msh, fields=fld, raster=ras,
                            compiled_lb=comp, amdahl=tot / npy, ceiling_r1=tot / (npy + comp),
                            ceiling_r=tot / (npy + r_full * comp), ceiling_meshing=tot / (msh + r_full * comp)))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = ["# The ceiling of a batched fit on this CPU", "",
             f"Command: `python experiments/batch_ceiling.py --slices {a.slices} --repeats {a.repeats}`. "
             f"{os.cpu_count()} CPU cores, load average {load:.1f} at the end; the first {len(items)} near starts "
             "of the test split, no model, float32, medians of the repeats. Per slice, s: `total` one-by-one "
             "`jm.segment`; `numpy` its meshing, fields and rasterising, which a batch still does per image; "
             "`compiled` a lower bound on its compiled work (the time the thread waits for compiled results). "
             "Ceiling of any batch's speed-up over one by one: `total / numpy` if the compiled work were free, "
             "`total / (numpy + compiled)` if vectorising it cost nothing extra, `total / (numpy + r compiled)` "
             "with the measured vmap cost `r` below, and `total / (meshing + r compiled)` if the fields and the "
             "rasterising were also computed in the batch's compiled program at no cost. Every ceiling is an "
             "upper bound: it leaves out all Python orchestration of a batch.", "",
             "| method | slices | total | numpy: meshing / fields / raster | compiled (lower bound) "
             f"| ceiling, compiled free | ceiling, r = 1 | ceiling, r = {r_full:.2f} "
             f"| ceiling, r = {r_full:.2f}, only meshing in numpy |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['method']} | {s['slices']} | {s['total']:.3f} | {s['numpy']:.3f}: {s['meshing']:.3f} / "
                     f"{s['fields']:.3f} / {s['raster']:.3f} | {s['compiled_lb']:.3f} | {s['amdahl']:.2f}x | "
                     f"{s['ceiling_r1']:.2f}x | {s['ceiling_r']:.2f}x | {s['ceiling_meshing']:.2f}x |")
    lines += ["", f"The compiled dynamics vectorised: {STEPS} steps of `simulate`'s core (springs and the fit's "
              f"image term at its finest sigma) for one mesh, against `jax.vmap` over 64 copies, ms per image "
              f"(medians of {ROUNDS} alternated rounds):", "",
              "| fields | one | vmap over 64, per image | r |", "|---|---|---|---|"]
    for r in ratios:
        lines.append(f"| {r['field']} | {r['single_ms']:.2f} | {r['vmap_ms']:.2f} | {r['ratio']:.2f} |")
    lines += ["", "The second core: the same one-by-one fits over a pool of 2 Python threads against one thread, s "
              f"per slice (medians of {a.repeats} alternated rounds; Dice between: the lowest Dice of a slice's two "
              "masks):", "",
              "| method | 1 thread | 2 threads | speed-up | Dice between |", "|---|---|---|---|---|"]
    for t in threads:
        lines.append(f"| {t['method']} | {t['one_thread']:.3f} | {t['two_threads']:.3f} | {t['speedup']:.2f}x | "
                     f"{t['min_dice_between']:.4f} |")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_write(out / "ceiling.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "ceiling.json", "w") as f:
        json.dump(dict(rows=rows, summary=summary, vmap=ratios, threads=threads), f, indent=1)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
