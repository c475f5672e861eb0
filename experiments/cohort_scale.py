"""Cohort throughput on Dask: subjects/s on 1 and 2 workers, memory per worker, scheduler overhead per
task, and the projection for 10,000 subjects on N workers.

Usage::

    python experiments/cohort_scale.py [--quick] [--out results/cohort] [--subject-fn fit|io|pipeline]
                                       [--inputs VOLUME ...] [--subjects M] [--rounds R]

Everything goes through ``jaxmesh.cohort.run_cohort`` (one task a subject, completion markers, the
CSVs), on the LocalClusters that ``jaxmesh cc --workers N`` starts (``jaxmesh.cohort.open_client``),
two of them side by side: one of 1 worker process and one of 2 (one thread each). Every worker is
warmed first, one at a time (a subject each: import, compilation and the fit, timed as its cold
start). Then the rounds alternate in process / 1 worker / 2 workers, each fitting the same M
subjects from scratch (``force=True``), so that a change in the machine's load hits all three
alike; the table gives the medians over rounds and the machine's load average. "In process" fits
the same subjects in a plain loop in this process without Dask: the baseline that Dask's cost per
subject is measured against.

Subject functions:

- ``fit`` (default): a proxy of the volume pipeline that does real jaxmesh work: it reads a NIfTI
  volume (13 sagittal slices of the bundled MNI152 template, seeded noise per subject), runs
  ``jm.segment`` (the paper's dynamic fit) on the middle slice from another slice's mask shifted
  by 3 px, and writes the five outputs of the volume pipeline. The real pipeline adds
  mid-sagittal plane detection and automatic initialisation, so its cost per subject is higher.
- ``io`` (``--quick``'s): the same reading and writing with a thresholded slice instead of the
  fit: the floor of file I/O and Dask's overhead, and a quick check of the script.
- ``pipeline``: ``jaxmesh.volume.pipeline.run_subject`` on ``--inputs`` (T1 volumes; repeated to
  make M subjects).

The scheduler's overhead per task is measured with no-op tasks (``client.map`` of M tiny tasks,
waited for with ``distributed.wait``), on the same clusters.

Every wait on Dask has a limit (:data:`TIMEOUT_S`; 120 s with ``--quick``): a run that hangs stops
with an error naming the step, instead of waiting on a lock for ever.

Writes ``cohort_scale.md`` and ``cohort_scale.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

import nibabel as nib
import numpy as np

import jaxmesh as jm
from jaxmesh import data
from jaxmesh.cohort import open_client, run_cohort
from jaxmesh.io import atomic_write, write_png

N_PROJECT = 10_000
PROJECT_WORKERS = (1, 2, 8, 32, 128, 512, 2048, 8192)


# ----------------------------------------------------------------- proxy subject functions (sent to workers)

#: The limit of every wait on Dask, s (set by :func:`main`: 120 with ``--quick``, else 1800).
TIMEOUT_S = 1800


def _save_nifti(path: Path, img) -> None:
    with atomic_write(path, "wb") as f:
        f.write(gzip.compress(img.to_bytes(), compresslevel=6, mtime=0))


def _outputs(d: Path, img, k: int, image, mask, mesh, pixel_mm: float, t0: float, extra: dict) -> dict:
    """Write the volume pipeline's five files for a fitted mesh on slice k; return its record."""
    affine = img.affine @ np.array([[1, 0, 0, k], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    _save_nifti(d / "midsagittal.nii.gz", nib.Nifti1Image(image[None].astype(np.float32), affine))
    _save_nifti(d / "cc_mask.nii.gz", nib.Nifti1Image(mask[None].astype(np.uint8), affine))
    jm.save_mesh(d / "mesh.json", mesh, meta={"command": "experiments/cohort_scale.py"})
    x = np.asarray(mesh.x)
    width = np.linalg.norm(x[np.asarray(mesh.left)] - x[np.asarray(mesh.right)], axis=1) * pixel_mm
    s = np.linspace(0, 1, width.size)
    thickness = np.interp((np.arange(100) + 0.5) / 100, s, width).round(4).tolist()
    area = float(mask.sum()) * pixel_mm**2
    measures = {"area_mm2": area, "thickness_mm": thickness, "thickness_mean_mm": float(np.mean(thickness)),
                "pixel_mm": pixel_mm, "fit_status": "converged", "qc_flags": [], **extra}
    with atomic_write(d / "measures.json", "w") as f:
        json.dump(measures, f)
    lo, hi = np.percentile(image, [1, 99])
    g = (np.clip((image - lo) / max(hi - lo, 1e-6), 0, 1) * 255).astype(np.uint8)
    rgb = np.stack([g, g, g], -1)
    rgb[mask] = (0.5 * rgb[mask] + [0, 127, 0]).astype(np.uint8)
    write_png(d / "qc.png", rgb)
    return {"fit_status": "converged", "qc_flags": [], "seconds": time.perf_counter() - t0, "area_mm2": area,
            "thickness_mm": thickness, **extra}


def _read(input_path):
    try:
        img = nib.load(str(input_path))
        vol = np.asarray(img.get_fdata(), np.float32)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"cannot read {str(input_path)!r} as NIfTI ({type(e).__name__})") from None
    return img, vol


def fit_proxy(input_path, subject_dir, *, model=None, method="dynamic", preset="default", pixel_mm=1.0,
              init_mask=None):
    """Read the volume, fit the CC on its middle slice with jm.segment, write the five files."""
    t0 = time.perf_counter()
    img, vol = _read(input_path)
    k = vol.shape[0] // 2
    image = vol[k]
    init = np.roll(data.load_mni_slice(6)[1], (3, -3), axis=(0, 1))
    mask, mesh, info = jm.segment(image, init, method=method)
    return _outputs(Path(subject_dir), img, k, image, np.asarray(mask, bool), mesh, pixel_mm, t0,
                    {"energy": float(getattr(info, "energy", float("nan")))})


def io_proxy(input_path, subject_dir, *, model=None, method="dynamic", preset="default", pixel_mm=1.0,
             init_mask=None):
    """Read the volume, threshold the middle slice, write the five files (no fit: the I/O and Dask floor)."""
    t0 = time.perf_counter()
    img, vol = _read(input_path)
    k = vol.shape[0] // 2
    image = vol[k]
    mask = image > np.percentile(image, 99)
    mesh = jm.ribbon(n_medial=21, length=120.0, width=20.0, center=(95.0, 116.0))
    return _outputs(Path(subject_dir), img, k, image, mask, mesh, pixel_mm, t0, {})


def _noop(i):
    return i


def _memory():
    import resource

    import psutil

    return {"rss_mb": psutil.Process().memory_info().rss / 2**20,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


# ----------------------------------------------------------------- measurements

def make_volumes(folder: Path, m: int) -> list[Path]:
    """m NIfTI volumes: 13 sagittal slices of the bundled MNI152 template (x = -6..6 mm), noise seeded per subject."""
    slices = [data.load_mni_slice(abs(j))[0] for j in range(-6, 7)]
    base = np.stack(slices).astype(np.float32)
    sd = float(base.std())
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    out = []
    for i in range(m):
        vol = base + np.random.default_rng(i).normal(0, 0.03 * sd, base.shape).astype(np.float32)
        p = folder / f"sub-{i + 1:03d}.nii.gz"
        nib.save(nib.Nifti1Image(vol, affine), str(p))
        out.append(p)
    return out


def repeat_inputs(folder: Path, given, m: int) -> list[Path]:
    out = []
    for i in range(m):
        src = Path(given[i % len(given)])
        p = folder / f"sub-{i + 1:03d}.nii.gz" if src.name.endswith(".gz") else folder / f"sub-{i + 1:03d}.nii"
        os.symlink(os.path.abspath(src), p)
        out.append(p)
    return out


def warm(clients, fn, vol: Path, scratch: Path, *, one_at_a_time: bool = True) -> list[float]:
    """Fit one subject on each worker of ``clients``; the seconds each took: import, compilation and
    the fit. One worker at a time (the default) gives each the machine to itself, as each worker of
    a cluster has its own core; ``--quick`` warms them all at once, to be quick."""
    futures = []
    for c in clients:
        for addr in sorted(c.scheduler_info()["workers"]):
            d = scratch / f"warm-{len(futures)}"
            d.mkdir(parents=True, exist_ok=True)
            futures.append(c.submit(_timed, fn, str(vol), str(d), workers=[addr], allow_other_workers=False,
                                    pure=False))
            if one_at_a_time:
                futures[-1].result(timeout=TIMEOUT_S)
    _wait(futures, "the warm-up fits")
    return [f.result(timeout=TIMEOUT_S) for f in futures]


def _wait(futures, what: str) -> None:
    """``distributed.wait`` with the script's limit, failing with the step's name."""
    from distributed import wait

    try:
        wait(futures, timeout=TIMEOUT_S)
    except TimeoutError as e:
        raise TimeoutError(f"cohort_scale: {what} did not finish in {TIMEOUT_S} s (a hung Dask client or "
                           "worker); rerun, and report it if it repeats") from e


def _timed(fn, *args):
    t = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t


def noop_overhead(client, n: int) -> dict:
    """Scheduler overhead per task: n no-op tasks mapped and collected with ``distributed.wait``; and the
    round trip of one tiny task (median of 30, one at a time)."""
    t = time.perf_counter()
    futures = client.map(_noop, range(n), pure=False)
    _wait(futures, f"{n} no-op tasks")
    wall = time.perf_counter() - t
    del futures
    rt = []
    for i in range(30):
        t = time.perf_counter()
        client.submit(_noop, i, pure=False).result(timeout=60)
        rt.append(time.perf_counter() - t)
    return {"tasks": n, "wall_s": wall, "per_task_ms": 1000 * wall / n, "tasks_per_s": n / wall,
            "round_trip_ms": 1000 * statistics.median(rt)}


def timed_run(client, inputs, out: Path, fn) -> dict:
    t = time.perf_counter()
    res = run_cohort(inputs, out, subject_fn=fn, client=client, force=True, progress=False, timeout=TIMEOUT_S)
    wall = time.perf_counter() - t
    if res.n_failed:
        raise RuntimeError(f"{res.n_failed} subjects failed: {res.records[0].error}")
    fit_s = [r.seconds for r in res.records]
    return {"wall_s": wall, "subjects_per_s": len(inputs) / wall, "median_fit_s": statistics.median(fit_s)}


def in_process(fn, inputs, scratch: Path) -> dict:
    """The subjects fitted one by one in this process, no Dask (after :func:`warm_here`)."""
    t = time.perf_counter()
    for i, p in enumerate(inputs):
        d = scratch / f"inproc-{uuid.uuid4().hex[:8]}-{i}"
        d.mkdir()
        fn(str(p), str(d))
    wall = time.perf_counter() - t
    return {"wall_s": wall, "subjects_per_s": len(inputs) / wall}


def warm_here(fn, vol: Path, scratch: Path) -> float:
    d = scratch / "inproc-warm"
    d.mkdir()
    return _timed(fn, str(vol), str(d))


def resume_scan(client, inputs, out: Path, fn) -> dict:
    """A rerun of a finished batch: every subject resumed (marker checks + the CSVs), no task sent."""
    t = time.perf_counter()
    res = run_cohort(inputs, out, subject_fn=fn, client=client, progress=False, timeout=TIMEOUT_S)
    wall = time.perf_counter() - t
    assert res.n_resumed == len(inputs) and res.n_fitted == 0
    return {"wall_s": wall, "per_subject_ms": 1000 * wall / len(inputs)}


def bytes_per_subject(inputs, out: Path) -> dict:
    read = statistics.mean(os.path.getsize(os.path.realpath(p)) for p in inputs)
    written = statistics.mean(sum(f.stat().st_size for f in d.iterdir()) for d in out.iterdir() if d.is_dir())
    return {"input_mb": read / 2**20, "output_mb": written / 2**20}


def project(t_subject: float, overhead_s: float, cold_s: float, mem_mb: float, io_mb: float) -> list[dict]:
    """10,000 subjects on N workers: wall = cold start + max(work / N, scheduler time), where work =
    N_PROJECT * t_subject and the scheduler hands out at most one task per overhead_s."""
    rows = []
    sched = N_PROJECT * overhead_s
    for n in PROJECT_WORKERS:
        compute = math.ceil(N_PROJECT / n) * t_subject
        wall = cold_s + max(compute, sched)
        rows.append({"workers": n, "hours": wall / 3600, "subjects_per_s": N_PROJECT / wall,
                     "efficiency": (N_PROJECT * t_subject / n) / wall, "scheduler_bound": sched > compute,
                     "memory_gb": n * mem_mb / 1024, "io_mb_per_s": n * io_mb / t_subject})
    return rows


# ----------------------------------------------------------------- report

def markdown(r: dict) -> str:
    s = r["side_by_side"]
    one, two, base = s["1 worker"], s["2 workers"], s["in process, no Dask"]
    extra_ms = 1000 * (1 / one["subjects_per_s"] - 1 / base["subjects_per_s"])
    dask_cost = (f"Dask's cost per subject on 1 worker, over the same fits in process (the task, marker, resume "
                 f"check and CSVs included): {extra_ms:.0f} ms." if extra_ms >= 0 else
                 f"Dask's cost per subject is below this run's noise: 1 worker was {-extra_ms:.0f} ms per subject "
                 "faster than the same fits in process.")
    rss = ", ".join(f"{m['rss_mb']:.0f}" for m in r["memory"])
    peak = ", ".join(f"{m['peak_rss_mb']:.0f}" for m in r["memory"])
    lines = [
        "# Cohort throughput on Dask (`experiments/cohort_scale.py`)",
        "",
        f"Machine: {r['machine']}. Subject function: `{r['subject_fn']}` ({r['subject_fn_doc']}); "
        f"{r['subjects']} subjects a round, {r['rounds']} rounds alternating in process, 1 worker and 2 workers "
        "(one process, one thread each), medians over rounds. The machine was shared with other work while this ran "
        "(its load average is in the table; a load above the core count leaves a second worker no core of its own): "
        "compare the ratios, measured side by side, rather than the absolute rates.",
        "",
        "| configuration | subjects/s | s per subject | vs in process | machine load (1-min average) |",
        "|---|---|---|---|---|",
    ]
    for name, row in s.items():
        lines.append(f"| {name} | {row['subjects_per_s']:.3f} | {1 / row['subjects_per_s']:.2f} | "
                     f"{row['subjects_per_s'] / base['subjects_per_s']:.2f} | {row['load_1min']:.1f} |")
    lines += [
        "",
        f"2 workers / 1 worker: **{two['subjects_per_s'] / one['subjects_per_s']:.2f}x** "
        f"(on {r['cpu_count']} cores). {dask_cost}",
        "",
        "| per worker | value |",
        "|---|---|",
        f"| cold start (first subject on a fresh worker: import + compile + fit, one worker at a time), s | "
        f"{', '.join(f'{t:.1f}' for t in r['cold_start_s'])} |",
        f"| the same in this process (jaxmesh already imported), s | {r['cold_start_in_process_s']:.1f} |",
        f"| memory after the runs (RSS), MiB | {rss} |",
        f"| peak memory (max RSS), MiB | {peak} |",
        f"| input read / outputs written per subject, MiB | {r['bytes']['input_mb']:.2f} / "
        f"{r['bytes']['output_mb']:.2f} |",
        f"| resume check of a finished subject (rerun of the batch, CSVs included), ms | "
        f"{r['resume']['per_subject_ms']:.1f} |",
        "",
        "Scheduler overhead, no-op tasks (`client.map` + `wait`):",
        "",
        "| cluster | tasks | per task, ms | tasks/s | one task's round trip, ms |",
        "|---|---|---|---|---|",
    ]
    for name, o in r["noop"].items():
        lines.append(f"| {name} | {o['tasks']} | {o['per_task_ms']:.2f} | {o['tasks_per_s']:.0f} | "
                     f"{o['round_trip_ms']:.1f} |")
    p = r["projection"]
    lines += [
        "",
        f"## Projection: {N_PROJECT:,} subjects on N workers",
        "",
        f"Model: wall = cold start ({p['cold_s']:.0f} s, the median above: once per worker, all in parallel) "
        "+ max(work / N, "
        f"scheduler time), with work = {N_PROJECT:,} x {p['t_subject_s']:.2f} s (the 1-worker seconds per "
        f"subject of this run) and scheduler time = {N_PROJECT:,} x {1000 * p['overhead_s']:.2f} ms (the no-op "
        "overhead per task: the scheduler handles tasks one at a time). Memory and I/O scale with N.",
        "",
        "| workers | hours | subjects/s | efficiency | bound by | memory, GiB | shared-filesystem I/O, MiB/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in p["rows"]:
        lines.append(f"| {row['workers']} | {row['hours']:.2f} | {row['subjects_per_s']:.1f} | "
                     f"{row['efficiency']:.2f} | {'scheduler' if row['scheduler_bound'] else 'compute'} | "
                     f"{row['memory_gb']:.1f} | {row['io_mb_per_s']:.0f} |")
    lines += [
        "",
        f"Where it stops scaling: the scheduler alone caps the rate at about 1 / {1000 * p['overhead_s']:.2f} ms = "
        f"{1 / p['overhead_s']:.0f} tasks/s, reached at N ~ {p['t_subject_s'] / p['overhead_s']:.0f} workers for "
        f"{p['t_subject_s']:.2f} s subjects. The cold start ({p['cold_s']:.0f} s a worker, paid in parallel) matters "
        "only for short runs; memory grows with N, and the shared filesystem must serve the I/O column (real "
        "1 mm T1 volumes are ~10 MiB gzipped, more than these proxies). Chunking several subjects per task "
        "(issue 16 part 2) divides the scheduler's share by the chunk size.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small run (the tests' check of the script)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "cohort"))
    ap.add_argument("--subject-fn", choices=["fit", "io", "pipeline"], default=None)
    ap.add_argument("--inputs", nargs="*", help="T1 volumes for --subject-fn pipeline")
    ap.add_argument("--subjects", type=int, default=None, help="subjects a round (default 6; quick 3)")
    ap.add_argument("--rounds", type=int, default=None, help="rounds of 1 and 2 workers (default 3; quick 1)")
    args = ap.parse_args(argv)
    import cloudpickle

    # imported by name (a test): the workers cannot import this file, so its functions travel by value
    # (as they do when it runs as __main__, or is loaded without a sys.modules entry)
    if __name__ != "__main__" and __name__ in sys.modules:
        cloudpickle.register_pickle_by_value(sys.modules[__name__])

    global TIMEOUT_S
    TIMEOUT_S = 120 if args.quick else 1800
    which = args.subject_fn or ("io" if args.quick else "fit")
    m = args.subjects or (3 if args.quick else 6)
    rounds = args.rounds or (1 if args.quick else 3)
    if which == "pipeline":
        if not args.inputs:
            ap.error("--subject-fn pipeline needs --inputs T1 volumes")
        from jaxmesh.volume.pipeline import run_subject as fn
    else:
        fn = {"fit": fit_proxy, "io": io_proxy}[which]
    out = Path(args.out)
    scratch = Path(tempfile.mkdtemp(prefix="cohort-scale-"))
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
              "cpu_count": os.cpu_count(), "subject_fn": which,
              "subject_fn_doc": (fn.__doc__ or "").strip().splitlines()[0], "subjects": m, "rounds": rounds,
              "quick": bool(args.quick)}
    try:
        (scratch / "in").mkdir()
        inputs = (repeat_inputs(scratch / "in", args.inputs, m) if which == "pipeline"
                  else make_volumes(scratch / "in", m))
        print(f"cohort_scale: {m} subjects ({which}), {rounds} rounds; scratch {scratch}", file=sys.stderr)
        with open_client(workers=1) as c1, open_client(workers=2) as c2:  # the clusters `jaxmesh cc` starts
            c1.wait_for_workers(1, timeout=120)
            c2.wait_for_workers(2, timeout=120)
            result["cold_start_s"] = warm((c1, c2), fn, inputs[0], scratch, one_at_a_time=not args.quick)
            result["cold_start_in_process_s"] = warm_here(fn, inputs[0], scratch)
            print(f"cohort_scale: cold starts {result['cold_start_s']} s (workers), "
                  f"{result['cold_start_in_process_s']:.1f} s (in process)", file=sys.stderr)
            runs = {"in process, no Dask": [], "1 worker": [], "2 workers": []}
            for r in range(rounds):  # alternating, so that a change of the machine's load hits all three
                for name in runs:
                    if name == "1 worker" or name == "2 workers":
                        c = c1 if name == "1 worker" else c2
                        runs[name].append(timed_run(c, inputs, scratch / f"out-{name[0]}", fn))
                    else:
                        runs[name].append(in_process(fn, inputs, scratch))
                    runs[name][-1]["load_1min"] = os.getloadavg()[0]  # the machine's load, other work included
                    print(f"cohort_scale: round {r + 1}, {name}: {runs[name][-1]['subjects_per_s']:.3f} subjects/s "
                          f"(load {runs[name][-1]['load_1min']:.1f})", file=sys.stderr)
            result["runs"] = runs
            result["side_by_side"] = {k: {"subjects_per_s": statistics.median(x["subjects_per_s"] for x in v),
                                          "load_1min": statistics.median(x["load_1min"] for x in v)}
                                      for k, v in runs.items()}
            result["resume"] = resume_scan(c2, inputs, scratch / "out-2", fn)
            result["bytes"] = bytes_per_subject(inputs, scratch / "out-2")
            result["memory"] = list(c1.run(_memory).values()) + list(c2.run(_memory).values())
            n_noop = 300 if args.quick else 3000
            result["noop"] = {"1 worker": noop_overhead(c1, n_noop), "2 workers": noop_overhead(c2, n_noop)}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    one = result["side_by_side"]["1 worker"]["subjects_per_s"]
    overhead = min(o["per_task_ms"] for o in result["noop"].values()) / 1000
    mem = max(x["peak_rss_mb"] for x in result["memory"])
    io_mb = result["bytes"]["input_mb"] + result["bytes"]["output_mb"]
    cold = statistics.median(result["cold_start_s"])
    result["projection"] = {"t_subject_s": 1 / one, "overhead_s": overhead, "cold_s": cold, "memory_mb": mem,
                            "rows": project(1 / one, overhead, cold, mem, io_mb)}
    out.mkdir(parents=True, exist_ok=True)
    md = markdown(result)
    with atomic_write(out / "cohort_scale.json", "w") as f:
        json.dump(result, f, indent=1)
    with atomic_write(out / "cohort_scale.md", "w") as f:
        f.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
