"""Dynamics benchmark: speed per spring update, batching, gradients, and the speed/accuracy trade.

Run as ``jaxmesh bench [--quick]`` or ``python experiments/bench_dynamics.py [--quick]``.
Prints markdown tables and writes them (markdown + JSON) to ``results/bench/``.

What is timed (medians of repeated runs, after compilation, measured side by side in
one process):

* ``jm.simulate`` (the public call: one jitted ``lax.scan`` of paper eq. 2 + eq. 4)
  on the ladder fast path and the general scatter path, against two references
  running the same equations: a plain numpy loop (``np.bincount`` scatter) and a
  numba-compiled loop (the ``bench`` extra; skipped with a note if numba is absent);
* ``jax.vmap`` batch throughput;
* ``jax.grad`` time over forward time, with and without ``checkpoint=True``, and
  the compiled temporary memory of each (XLA's ``memory_analysis``);
* RMS error against an RK4 ``dt = 1e-4`` float64 reference, and wall time, for each
  integrator x dt x dtype on a bulge actuation simulated for 10 time units.

Timings are machine- and load-dependent: compare ratios within one run only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .simulate import LADDER_MIN_MEDIAL

__all__ = ["main", "median_time"]


def median_time(fn, repeats, *, warmup=True):
    """Median wall seconds of ``repeats`` calls of ``fn()`` (after one untimed call if ``warmup``)."""
    if warmup:
        fn()  # compile / warm up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _mesh(m, dtype="float32"):
    import jaxmesh as jm

    mesh = jm.ribbon(n_medial=m, length=10.0 * (m - 1), width=30.0, center=(0.0, 0.0), dtype=dtype)
    rng = np.random.default_rng(0)
    return dataclasses.replace(mesh, x=mesh.x + jnp.asarray(rng.normal(size=mesh.x.shape) * 0.5, mesh.x.dtype))


# ------------------------------------------------------------------------------------------
# references: the same equations (eq. 2 + drag + eq. 4) in numpy and numba
# ------------------------------------------------------------------------------------------
def numpy_loop(x, v, springs, rest, ks, kd, mass, kv, dt, steps):
    x, v = x.copy(), v.copy()
    i, j = springs[:, 0], springs[:, 1]
    n = len(x)
    for _ in range(steps):
        d = x[i] - x[j]
        length = np.sqrt(np.einsum("sk,sk->s", d, d))
        u = d / length[:, None]
        dv = v[i] - v[j]
        mag = -(ks * (length - rest) + kd * np.einsum("sk,sk->s", dv, u))
        f = mag[:, None] * u
        fr = np.bincount(i, f[:, 0], n) - np.bincount(j, f[:, 0], n)
        fc = np.bincount(i, f[:, 1], n) - np.bincount(j, f[:, 1], n)
        a = (np.stack([fr, fc], 1) - kv * v) / mass[:, None]
        v = v + a * dt
        x = x + v * dt
    return x, v


def _numba_loop():
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(cache=False, fastmath=False)
    def loop(x, v, springs, rest, ks, kd, mass, kv, dt, steps):
        x = x.copy()
        v = v.copy()
        n = x.shape[0]
        f = np.zeros_like(x)
        for _ in range(steps):
            f[:] = 0.0
            for s in range(springs.shape[0]):
                i, j = springs[s, 0], springs[s, 1]
                d0, d1 = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1]
                length = np.sqrt(d0 * d0 + d1 * d1)
                u0, u1 = d0 / length, d1 / length
                rel = (v[i, 0] - v[j, 0]) * u0 + (v[i, 1] - v[j, 1]) * u1
                mag = -(ks[s] * (length - rest[s]) + kd[s] * rel)
                f[i, 0] += mag * u0
                f[i, 1] += mag * u1
                f[j, 0] -= mag * u0
                f[j, 1] -= mag * u1
            for k in range(n):
                for c in range(2):
                    v[k, c] += (f[k, c] - kv * v[k, c]) / mass[k] * dt
                    x[k, c] += v[k, c] * dt
        return x, v

    return loop


def _np_args(mesh):
    dt = np.float64 if mesh.x.dtype == jnp.float64 else np.float32
    return (np.asarray(mesh.x, dt), np.asarray(mesh.v, dt), np.asarray(mesh.springs, np.int64),
            np.asarray(mesh.rest, dt), np.asarray(mesh.ks, dt), np.asarray(mesh.kd, dt), np.asarray(mesh.mass, dt))


def bench_sizes(sizes, quick):
    import jaxmesh as jm

    numba_loop = _numba_loop()
    rows = []
    for m in sizes:
        mesh = _mesh(m)
        s = mesh.n_springs
        steps = int(max(200 if quick else 1000, (2e5 if quick else 2e7) / s))
        reps = 3 if quick else 7
        dt, kv = 0.02, 0.1
        t_lad = median_time(
            lambda: jm.simulate(mesh, dt=dt, steps=steps, kv=kv, structured=True).x.block_until_ready(), reps)
        t_gen = median_time(
            lambda: jm.simulate(mesh, dt=dt, steps=steps, kv=kv, structured=False).x.block_until_ready(), reps)
        t_def = t_lad if m >= LADDER_MIN_MEDIAL else t_gen
        args = _np_args(mesh)
        np_steps = max(20, steps // 20)
        t_np = median_time(lambda: numpy_loop(*args, kv, dt, np_steps), max(1, reps // 2)) * steps / np_steps
        if numba_loop is not None:
            t_nb = median_time(lambda: numba_loop(*args, np.float32(kv), np.float32(dt), steps), reps)
        else:
            t_nb = float("nan")
        per = 1e9 / (steps * s)
        rows.append(dict(M=m, nodes=mesh.n_nodes, springs=s, steps=steps,
                         ns_default=t_def * per, ns_ladder=t_lad * per, ns_general=t_gen * per,
                         ns_numpy=t_np * per, ns_numba=t_nb * per,
                         steps_per_s=steps / t_def, steps_per_s_numpy=steps / t_np,
                         steps_per_s_numba=steps / t_nb if t_nb == t_nb else float("nan")))
    return rows


def bench_batch(batches, quick, m=25):
    import jaxmesh as jm

    base = _mesh(m)
    steps = 200 if quick else 1000
    rows = []
    for b in batches:
        rng = np.random.default_rng(1)
        x = base.x[None] + jnp.asarray(rng.normal(size=(b,) + base.x.shape) * 0.3, base.x.dtype)
        batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), base)
        batch = dataclasses.replace(batch, x=x)
        run = jax.jit(jax.vmap(lambda mm: jm.simulate(mm, dt=0.02, steps=steps, kv=0.1).x))
        t = median_time(lambda: run(batch).block_until_ready(), 3 if quick else 5)
        rows.append(dict(B=b, M=m, steps=steps, seconds=t, mesh_steps_per_s=b * steps / t,
                         ns_per_spring_update=t * 1e9 / (b * steps * base.n_springs)))
    return rows


def bench_grad(quick, m=100):
    import jaxmesh as jm

    mesh = _mesh(m)
    steps = 300 if quick else 2000
    rows = []
    for ckpt in (False, True):
        def loss(rest, ckpt=ckpt):
            out = jm.simulate(dataclasses.replace(mesh, rest=rest), dt=0.02, steps=steps, kv=0.1, checkpoint=ckpt)
            return jnp.sum(out.x ** 2)

        fwd = jax.jit(loss)
        grd = jax.jit(jax.grad(loss))
        t_f = median_time(lambda: fwd(mesh.rest).block_until_ready(), 3 if quick else 5)
        t_g = median_time(lambda: grd(mesh.rest).block_until_ready(), 3 if quick else 5)
        mem_f = fwd.lower(mesh.rest).compile().memory_analysis().temp_size_in_bytes
        mem_g = grd.lower(mesh.rest).compile().memory_analysis().temp_size_in_bytes
        rows.append(dict(M=m, steps=steps, checkpoint=ckpt, forward_s=t_f, grad_s=t_g, ratio=t_g / t_f,
                         forward_temp_MiB=mem_f / 2**20, grad_temp_MiB=mem_g / 2**20))
    return rows


def _pinned_child(m, quick):
    """ns per spring update for size m in a child process pinned to one core (or None)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = min(os.sched_getaffinity(0))
    # the child pins itself before JAX starts its thread pool
    code = (f"import os; os.sched_setaffinity(0, {{{cpu}}}); import json; from jaxmesh.bench import bench_sizes; "
            f"print(json.dumps(bench_sizes([{m}], {quick})[0]))")
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
        return json.loads(out.stdout.strip().splitlines()[-1])["ns_default"]
    except Exception:  # noqa: BLE001 - a missing measurement is reported as such
        return None


# ------------------------------------------------------------------------------------------
# "model only what a scene requires"
# ------------------------------------------------------------------------------------------
def bench_scene_terms(quick):
    """Cost per step as a scene names more force terms (CC mesh on the MNI slice, float32)."""
    import jaxmesh as jm
    from jaxmesh import data
    from jaxmesh.image import PolarityEdgeForce, intensity_field

    img, ref, _ = data.load_mni_slice(0)
    mesh = jm.mesh_from_mask(ref, n_medial=30)
    mesh = dataclasses.replace(mesh, x=mesh.x + 0.3)
    image = PolarityEdgeForce.create(intensity_field(img, 2.0), mesh, polarity=1.0, k_ext=5.0, per_edge=2)
    tip = int(mesh.medial[-1])
    user = jm.forces.user_force(tip, [np.asarray(mesh.x[tip]) + 5.0], stiffness=1.0)
    steps = 500 if quick else 4000
    scenes = [
        ("springs only (kv=None)", dict(kv=None, forces=())),
        ("springs + drag, kv=0.0 (traced)", dict(kv=0.0, forces=())),
        ("springs + drag", dict(kv=0.5, forces=())),
        ("springs + drag + image force", dict(kv=0.5, forces=(image,))),
        ("springs + drag + image + user force", dict(kv=0.5, forces=(image, user))),
        ("springs + user force (no drag, no image)", dict(kv=None, forces=(user,))),
    ]
    rows = []
    for name, kw in scenes:
        t = median_time(lambda kw=kw: jm.simulate(mesh, dt=0.05, steps=steps, **kw).x.block_until_ready(),
                         3 if quick else 9)
        rows.append(dict(scene=name, steps=steps, us_per_step=1e6 * t / steps))
    base = rows[0]["us_per_step"]
    for r in rows:
        r["x_springs_only"] = r["us_per_step"] / base
    return rows


def bench_regional_subsets(quick):
    """Time of one energy + gradient evaluation of the gradient fit as more regional models are active.

    The start is the x = 6 mm slice's reference moved by a fixed offset (never the x = 0 answer).
    """
    import jaxmesh as jm
    from jaxmesh import data
    from jaxmesh.fitting.gradient import (
        GradientConfig,
        ModelShape,
        fit_gradient,
        initial_theta,
        make_energy,
        make_problem,
        prepare,
    )
    from jaxmesh.metrics import dice

    model = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=30) for x in range(1, 7)])
    img, ref, _ = data.load_mni_slice(0)
    init = jm.transform_mask(data.load_mni_slice(6)[1], translation=(2.0, 2.0), angle=0.05)
    rows = []
    subsets = [("1 model (S, whole axis)", None), ("level 0 (4 models)", (0,)), ("levels 0-1", (0, 1)),
               ("all levels", tuple(range(model.n_levels)))]
    for name, levels in subsets:
        cfg = GradientConfig.of(model_levels=levels or (0,), operators=())
        prep = prepare(img, init, cfg, model=model)
        if levels is None:  # only the whole-axis stretch model
            basis = model.basis([model.whole("S")], dtype=prep.base.x.dtype)
            prep = dataclasses.replace(prep, shape=ModelShape(basis=basis, log_scale=prep.shape.log_scale,
                                                              turn_sign=prep.shape.turn_sign))
        energy = make_energy(cfg, ())
        theta = initial_theta(prep, ())
        prob = make_problem(prep, 1.0)
        vg = jax.jit(jax.value_and_grad(lambda th, prob=prob: energy(th, prob, prep.base.x)[0]))
        t = median_time(lambda: vg(theta)[0].block_until_ready(), 5 if quick else 21)
        row = dict(active=name, models=len(prep.shape.basis.keys), modes=prep.shape.n_modes,
                   ms_per_value_and_grad=1e3 * t)
        if levels is not None:  # the whole fit (pose and modes), with its early stop
            fcfg = cfg.replace(stages=(("pose", 30), ("pose+modes", 60)))
            fit_gradient(img, init, model=model, config=fcfg)
            t0 = time.perf_counter()
            mask, _, info = fit_gradient(img, init, model=model, config=fcfg)
            row.update(fit_s=time.perf_counter() - t0, fit_iterations=sum(st.steps for st in info.stages[1:]),
                       fit_dice=dice(mask, ref))
        else:
            row.update(fit_s=float("nan"), fit_iterations=float("nan"), fit_dice=float("nan"))
        rows.append(row)
    base = rows[-1]["ms_per_value_and_grad"]
    for r in rows:
        r["fraction_of_all"] = r["ms_per_value_and_grad"] / base
    return rows


# ------------------------------------------------------------------------------------------
# speed / accuracy
# ------------------------------------------------------------------------------------------
def _scene(dtype):
    import jaxmesh as jm
    from jaxmesh.simulate import RestRamp

    mesh = jm.ribbon(n_medial=21, length=200.0, width=40.0, center=(128.0, 128.0), dtype=dtype)
    bulged = jm.bulge(mesh, center=(128.0, 128.0), radius=60.0, amplitude=1.6)
    ramp = RestRamp(mesh.rest, bulged.rest, t0=0.0, t1=4.0)
    return mesh, ramp


def bench_accuracy(quick, T=10.0, grid=None, ref_dt=None):
    # float64 rows and the float64 reference need x64; without it JAX would quietly
    # truncate them to float32 (and the reference would carry float32 rounding error).
    with jax.enable_x64(True):
        return _bench_accuracy(quick, T, grid, ref_dt)


def _bench_accuracy(quick, T, grid, ref_dt):
    import jaxmesh as jm

    kv = 0.2
    mesh64, ramp64 = _scene("float64")
    if ref_dt is None:
        ref_dt = 1e-3 if quick else 1e-4
    ref = jm.simulate(mesh64, dt=ref_dt, steps=int(round(T / ref_dt)), integrator="rk4", kv=kv, actuation=ramp64)
    ref_x = np.asarray(ref.x)
    default_grid = {
        "euler": [0.005, 0.01, 0.02, 0.04, 0.08, 0.125],
        "forward_euler": [0.005, 0.01, 0.02, 0.04, 0.08],
        "verlet": [0.005, 0.01, 0.02, 0.04, 0.08],
        "rk4": [0.01, 0.02, 0.05, 0.1, 0.2, 0.25],
        "implicit_euler": [0.05, 0.1, 0.25, 0.5, 1.0],
    }
    if grid is None:
        grid = {k: v[-3:] for k, v in default_grid.items()} if quick else default_grid
    rows = []
    for dtype in ("float32", "float64"):
        mesh, ramp = _scene(dtype)
        if mesh.x.dtype != jnp.dtype(dtype):
            raise RuntimeError(f"accuracy rows asked for {dtype} but got {mesh.x.dtype}")
        for integ, dts in grid.items():
            for dt in dts:
                steps = int(round(T / dt))
                try:
                    def run(dt=dt, steps=steps, integ=integ):
                        return jm.simulate(mesh, dt=dt, steps=steps, integrator=integ, kv=kv, actuation=ramp)

                    t = median_time(lambda run=run: run().x.block_until_ready(), 3 if quick else 5)
                    err = float(np.sqrt(np.mean(np.sum((np.asarray(run().x, np.float64) - ref_x) ** 2, axis=1))))
                    status = "ok"
                except (ValueError, FloatingPointError) as e:
                    t, err, status = float("nan"), float("nan"), str(e).split(";")[0][:60]
                rows.append(dict(integrator=integ, dt=dt, dtype=dtype, steps=steps, seconds=t, rms_px=err,
                                 status=status))
    cheapest = {}
    for level in (1.0, 0.1, 0.01, 1e-3, 1e-4, 1e-5):
        ok = [r for r in rows if r["status"] == "ok" and r["rms_px"] <= level]
        cheapest[level] = min(ok, key=lambda r: r["seconds"]) if ok else None
    return rows, cheapest


# ------------------------------------------------------------------------------------------
# reporting
# ------------------------------------------------------------------------------------------
def _fmt(v, nd=3):
    if isinstance(v, float):
        if v != v:
            return "n/a"
        return f"{v:.{nd}g}"
    return str(v)


def _table(rows, cols, headers):
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        out.append("| " + " | ".join(_fmt(r[c]) if not callable(c) else c(r) for c in cols) + " |")
    return "\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(prog="jaxmesh bench", description="Dynamics speed/accuracy benchmark.")
    p.add_argument("--quick", action="store_true", help="small sizes and few repeats (a smoke run)")
    p.add_argument("--out", default="results/bench", help="folder for dynamics.md and dynamics.json")
    p.add_argument("--skip-accuracy", action="store_true", help="skip the speed/accuracy table")
    a = p.parse_args(argv)
    quick = a.quick
    sizes = [25, 100] if quick else [25, 100, 400, 1600]
    batches = [1, 16] if quick else [1, 16, 256, 1024]
    info = dict(jax=jax.__version__, python=platform.python_version(), machine=platform.machine(),
                cpus=os.cpu_count(), quick=quick, backend=jax.default_backend())
    print(f"# jaxmesh dynamics benchmark ({'quick' if quick else 'full'}; {info})\n")

    sz = bench_sizes(sizes, quick)
    for r in sz:
        r["pinned_ns_default"] = _pinned_child(r["M"], quick) if r["M"] <= 100 else float("nan")
        r["x_numpy"] = r["ns_numpy"] / r["ns_default"]
        r["x_numba"] = r["ns_default"] / r["ns_numba"]
    t1 = _table(sz, ["M", "springs", "steps", "ns_default", "ns_general", "ns_ladder", "ns_numpy", "ns_numba",
                     "x_numpy", "x_numba", "pinned_ns_default", "steps_per_s"],
                ["M medial", "springs", "steps", "jm.simulate ns", "general path ns", "ladder path ns", "numpy ns",
                 "numba ns", "speed-up vs numpy", "time / numba", "jm.simulate pinned to 1 core ns", "steps/s"])
    print("## ns per spring update (full eq. 2 + drag + eq. 4 step, float32)\n\n" + t1 + "\n")
    bt = bench_batch(batches, quick)
    t2 = _table(bt, ["B", "M", "steps", "seconds", "mesh_steps_per_s", "ns_per_spring_update"],
                ["batch B", "M", "steps", "seconds", "mesh-steps/s", "ns per spring update"])
    print("## vmap batch throughput\n\n" + t2 + "\n")
    gr = bench_grad(quick)
    t3 = _table(gr, ["M", "steps", "checkpoint", "forward_s", "grad_s", "ratio", "forward_temp_MiB", "grad_temp_MiB"],
                ["M", "steps", "checkpoint", "forward s", "grad s", "grad/forward", "forward temp MiB",
                 "grad temp MiB"])
    print("## gradient through the scan\n\n" + t3 + "\n")
    sc = bench_scene_terms(quick)
    t6 = _table(sc, ["scene", "steps", "us_per_step", "x_springs_only"],
                ["scene (CC mesh, 90 nodes)", "steps", "us per step", "x springs only"])
    print("## model only what a scene requires: cost per step by the terms named\n\n" + t6 + "\n")
    rs = bench_regional_subsets(quick)
    t7 = _table(rs, ["active", "models", "modes", "ms_per_value_and_grad", "fraction_of_all", "fit_s", "fit_iterations",
                     "fit_dice"],
                ["active regional models", "models", "modes", "ms per E + grad", "fraction of all", "whole fit s",
                 "fit iterations", "fit Dice"])
    print("## fitting a subset of the regional models\n\n" + t7 + "\n")
    result = dict(info=info, sizes=sz, batch=bt, grad=gr, scene_terms=sc, regional_subsets=rs)
    md = [f"# jaxmesh dynamics benchmark\n\nCommand: `jaxmesh bench{' --quick' if quick else ''}`. {info}\n",
          "## ns per spring update (full eq. 2 + drag + eq. 4 step, float32)\n", t1,
          "\n## vmap batch throughput\n", t2, "\n## gradient through the scan\n", t3,
          "\n## model only what a scene requires: cost per step by the terms named\n", t6,
          "\n## fitting a subset of the regional models\n", t7]
    if not a.skip_accuracy:
        acc, cheapest = bench_accuracy(quick)
        t4 = _table(acc, ["integrator", "dtype", "dt", "steps", "seconds", "rms_px", "status"],
                    ["integrator", "dtype", "dt", "steps", "wall s", "RMS error px", "status"])
        ch = [dict(level=k, **(v or dict(integrator="none", dtype="", dt=float("nan"), seconds=float("nan"),
                                          rms_px=float("nan")))) for k, v in cheapest.items()]
        t5 = _table(ch, ["level", "integrator", "dtype", "dt", "seconds", "rms_px"],
                    ["error level px", "cheapest integrator", "dtype", "dt", "wall s", "RMS error px"])
        print("## speed / accuracy (bulge actuation, 10 time units, vs RK4 dt=1e-4 float64)\n\n" + t4 + "\n")
        print("## cheapest setting per error level\n\n" + t5 + "\n")
        md += ["\n## speed / accuracy (bulge actuation, 10 time units, vs RK4 dt=1e-4 float64)\n", t4,
               "\n## cheapest setting per error level\n", t5]
        result.update(accuracy=acc, cheapest={str(k): v for k, v in cheapest.items()})
    from .io import atomic_write

    out = Path(a.out)
    with atomic_write(out / "dynamics.md", "w") as f:
        f.write("\n".join(md) + "\n")
    with atomic_write(out / "dynamics.json", "w") as f:
        json.dump(result, f, indent=1, default=float)
    print(f"wrote {out / 'dynamics.md'} and {out / 'dynamics.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
