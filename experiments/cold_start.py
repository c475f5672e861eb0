"""Cold start of the ``jaxmesh`` command: the import, a first process, a second process with the cache.

Usage::

    python experiments/cold_start.py [--quick] [--out results/cold_start]

Each row is a fresh ``python -m jaxmesh ...`` process, timed from outside (wall clock), repeated
``--repeats`` times (median): ``--help`` (the import alone); ``segment`` on image A with an empty
persistent compilation cache (cold); ``segment`` on image B, of another size in the same field bucket,
with the cache A's run left (warm: the traced programs and XLA executables A's run kept, see
:mod:`jaxmesh.cache`); the same with ``--no-cache``; and, for reference, the second fit
of B inside one process (compiled programs in memory). Image A is the bundled MNI152 x = 0 slice
(189 x 233 px), B the x = 3 slice cropped to 176 x 224 px; a third image C, the 2 mm slice
(94 x 116 px, another bucket), shows what a new bucket costs. Starts: another slice's reference moved
by a fixed offset. The machine's load average is recorded with each row.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _images(folder: Path):
    import jaxmesh as jm
    from jaxmesh import data
    from jaxmesh.io import write_mask, write_png

    cases = {}
    img, _, _ = data.load_mni_slice(0)
    cases["A"] = (img, jm.transform_mask(data.load_mni_slice(6)[1], translation=(2.0, 2.0)))
    img, _, _ = data.load_mni_slice(3)
    init = jm.transform_mask(data.load_mni_slice(1)[1], translation=(-2.0, 3.0))
    cases["B"] = (img[5:181, 4:228], init[5:181, 4:228])
    img, _, _ = data.load_mni_slice(0, resolution=2)
    cases["C"] = (img, jm.transform_mask(data.load_mni_slice(6, resolution=2)[1], translation=(1.0, 1.0)))
    out = {}
    for k, (im, m) in cases.items():
        write_png(folder / f"{k}.png", (np.clip(im, 0, 1) * 255).astype(np.uint8))
        write_mask(folder / f"{k}_init.png", m)
        out[k] = (folder / f"{k}.png", folder / f"{k}_init.png", im.shape)
    return out


def _run(args, env, cwd):
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "jaxmesh", *args], env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"jaxmesh {' '.join(args)} failed: {res.stderr.strip().splitlines()[-1:]}")
    return wall


def _segment(case, out, method="dynamic"):
    img, init, _ = case
    return ["segment", "--image", str(img), "--init-mask", str(init), "--out", str(out), "--method", method]


def _in_process(case, method):
    """The second fit of a case inside one process (compiled programs in memory), seconds."""
    code = ("import time, sys; from jaxmesh.cli import main; a = sys.argv[1:]; main(a); t = time.perf_counter(); "
            "main(a); print(time.perf_counter() - t)")
    env = dict(os.environ, JAXMESH_CACHE_DIR="off")
    res = subprocess.run([sys.executable, "-c", code, *_segment(case, tempfile.mkdtemp(), method)], env=env,
                         capture_output=True, text=True, cwd=ROOT)
    return float(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "results" / "cold_start"))
    ap.add_argument("--method", default="dynamic", choices=("dynamic", "gradient"),
                    help="the fit `segment` runs (gradient: written to cold_start_gradient.md)")
    a = ap.parse_args(argv)
    reps = 1 if a.quick else a.repeats
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="jaxmesh-cold-"))
    cases = _images(work)
    rows = []

    def row(name, times, note=""):
        rows.append(dict(run=name, seconds=statistics.median(times), runs=len(times), note=note,
                         load=round(os.getloadavg()[0], 2)))

    base = dict(os.environ)
    base.pop("JAXMESH_CACHE_DIR", None)
    row("`jaxmesh --help` (the import)", [_run(["--help"], base, work) for _ in range(reps)])
    cold, warm, warm_c, nocache = [], [], [], []
    for _ in range(reps):
        cache = work / "cache"
        shutil.rmtree(cache, ignore_errors=True)
        env = dict(base, JAXMESH_CACHE_DIR=str(cache))
        cold.append(_run(_segment(cases["A"], work / "outA", a.method), env, work))
        warm.append(_run(_segment(cases["B"], work / "outB", a.method), env, work))
        warm_c.append(_run(_segment(cases["C"], work / "outC", a.method), env, work))
        nocache.append(_run(_segment(cases["B"], work / "outB", a.method) + ["--no-cache"], base, work))
    sa, sb, sc = (f"{cases[k][2][0]} x {cases[k][2][1]}" for k in "ABC")
    row(f"`segment` A ({sa} px), empty cache (cold)", cold)
    row(f"`segment` B ({sb} px, same bucket), cache of A's run (warm)", warm)
    row(f"`segment` C ({sc} px, 2 mm, another bucket), cache of A and B", warm_c)
    row("`segment` B, `--no-cache`", nocache)
    row("second `segment` of B in one process (compiled in memory)",
        [_in_process(cases["B"], a.method) for _ in range(reps)])
    help_s = rows[0]["seconds"]
    extra = rows[2]["seconds"] - help_s
    info = dict(python=platform.python_version(), machine=platform.machine(), cpus=os.cpu_count(), quick=a.quick)
    flags = (" --quick" if a.quick else "") + (f" --method {a.method}" if a.method != "dynamic" else "")
    lines = [f"# Cold start of the jaxmesh command (`segment --method {a.method}`)", "",
             f"Command: `python experiments/cold_start.py{flags}` ({info}). Wall time of "
             f"fresh processes, median of {reps}; load = 1-minute load average after the row.", "",
             "| run | seconds | runs | load |", "|---|---:|---:|---:|"]
    lines += [f"| {r['run']} | {r['seconds']:.2f} | {r['runs']} | {r['load']} |" for r in rows]
    lines += ["", f"A second process on another image of another size (B) takes {extra:.2f} s more than `--help` "
                  f"(target: at most 2.5 s)."]
    stem = "cold_start" if a.method == "dynamic" else f"cold_start_{a.method}"
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    (out / f"{stem}.json").write_text(json.dumps(dict(info=info, rows=rows, extra_over_help=extra), indent=1))
    print("\n".join(lines))
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
