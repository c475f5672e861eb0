"""The dynamic default before and after issue 13, side by side in one process: where its time goes, and medians.

Usage::

    python experiments/speed_dynamic.py [--baseline COMMIT] [--repeats N] [--quick] [--out results/speed_accuracy]

The baseline is the package at ``COMMIT`` (default :data:`BASELINE`, main after issue 12), extracted by
``git archive`` into a temporary folder as ``jaxmesh_baseline`` and imported beside ``jaxmesh``. Both
fit the same unperturbed test images of ``experiments/splits.py`` from the same near and far starts
(``jm.segment(image, init)``: the dynamic default without a model; the current one is also given
the case's ``pixel_mm``, and so is a baseline with the option: the default one has none),
alternately, after a compiling fit each; every time is the median of ``--repeats`` fits. The stage
profile times the current default's stages on MNI x = 2 mm (each stage blocked until its result is ready).

Writes ``dynamic_speedup.md`` and ``dynamic_speedup.json`` (which records the fits' defaults, so that
``experiments/update_docs.py`` can say when the table is stale).
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import splits  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.metrics import dice  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: main after the restructuring of issue 12, the branch point of issue 13.
BASELINE = "0e0b9d7"


def load_baseline(commit, tmp: Path):
    """The package at ``commit`` imported as ``jaxmesh_baseline`` (its modules import each other relatively)."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "jaxmesh"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar.stdout, check=True)
    (tmp / "jaxmesh").rename(tmp / "jaxmesh_baseline")
    sys.path.insert(0, str(tmp))
    return importlib.import_module("jaxmesh_baseline")


def _median(fn, repeats):
    ts = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), out


def profile_stages(case, init, repeats):
    """Seconds per stage of the current dynamic default (medians), from its own stage records and timers."""
    from jaxmesh.fitting import common, dynamic, posing, relax

    timers = {}

    def timed(mod, name, key):
        f = getattr(mod, name)

        def g(*a, **k):
            t0 = time.perf_counter()
            r = f(*a, **k)
            try:
                import jax

                jax.block_until_ready(r)
            except TypeError:
                pass
            timers[key] = timers.get(key, 0.0) + time.perf_counter() - t0
            return r

        setattr(mod, name, g)
        return f

    saved = [(posing, "pose_search", timed(posing, "pose_search", "pose grid (coarse and fine)")),
             (posing, "pose_dynamics", timed(posing, "pose_dynamics", "pose dynamics")),
             (dynamic, "mesh_from_mask", timed(dynamic, "mesh_from_mask", "meshing the init")),
             (relax, "simulate", timed(relax, "simulate", "deformation and relaxation steps (simulate)")),
             (relax, "max_stable_dt", timed(relax, "max_stable_dt", "stability bounds")),
             (dynamic, "rasterize", timed(dynamic, "rasterize", "rasterize"))]
    orig_terms = common.FieldCache.terms

    def terms(self, *a, **k):
        t0 = time.perf_counter()
        r = orig_terms(self, *a, **k)
        timers["image fields and terms"] = timers.get("image fields and terms", 0.0) + time.perf_counter() - t0
        return r

    common.FieldCache.terms = terms
    runs = []
    try:
        for _ in range(repeats):
            timers.clear()
            t0 = time.perf_counter()
            jm.segment(case.image, init, pixel_mm=case.pixel_mm)
            runs.append({"total": time.perf_counter() - t0, **timers})
    finally:
        for mod, name, f in saved:
            setattr(mod, name, f)
        common.FieldCache.terms = orig_terms
    keys = list(runs[0])
    return {k: float(np.median([r.get(k, 0.0) for r in runs])) for k in keys}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", default=BASELINE)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="two images, 2 repeats (for the tests)")
    p.add_argument("--out", default="results/speed_accuracy")
    a = p.parse_args(argv)
    repeats = 2 if a.quick else a.repeats
    cs = [c for c in splits.cases("test", a.quick) if c.perturbation == "none"]
    cs = cs[:2] if a.quick else cs
    with tempfile.TemporaryDirectory() as tmp:
        old = load_baseline(a.baseline, Path(tmp))
        takes_pixel_mm = "pixel_mm" in old.DynamicConfig.__dataclass_fields__
        rows = []
        for case in cs:
            for start in splits.STARTS:
                init = splits.start_mask(case, start)
                old_kw = dict(pixel_mm=case.pixel_mm) if takes_pixel_mm else {}
                now = lambda: jm.segment(case.image, init, pixel_mm=case.pixel_mm)  # noqa: E731
                before = lambda: old.segment(case.image, init, **old_kw)  # noqa: E731
                now()  # compile
                before()
                t_new, (m_new, _, _) = _median(now, repeats)
                t_old, (m_old, _, _) = _median(before, repeats)
                rows.append(dict(case=case.name, start=start, seconds_new=t_new, seconds_old=t_old,
                                 dice_new=dice(m_new, case.reference), dice_old=dice(m_old, case.reference)))
                r = rows[-1]
                print(f"{case.name:26s} {start:4s} before {t_old:.3f} s Dice {r['dice_old']:.3f} | now {t_new:.3f} s "
                      f"Dice {r['dice_new']:.3f}", flush=True)
    prof_case = next((c for c in cs if c.dataset == "MNI" and c.pixel_mm == 1.0), cs[0])
    prof = profile_stages(prof_case, splits.start_mask(prof_case, "near"), repeats)
    med = {k: float(np.median([r[k] for r in rows])) for k in ("seconds_old", "seconds_new", "dice_old", "dice_new")}
    flags = (" --quick" if a.quick else "") + ("" if a.baseline == BASELINE else f" --baseline {a.baseline}")
    lines = ["# The dynamic default, before and after issue 13", "",
             f"Command: `python experiments/speed_dynamic.py{flags}`. Baseline: the package at "
             f"`{a.baseline}`{' (main after issue 12)' if a.baseline == BASELINE else ''}, in the same process; "
             f"{len(cs)} unperturbed test images x near "
             f"and far starts; each time the median of {repeats} fits after compilation.", "",
             "| | median s per slice | mean Dice |", "|---|---|---|",
             f"| before (`{a.baseline}`) | {med['seconds_old']:.3f} | {np.mean([r['dice_old'] for r in rows]):.3f} |",
             f"| now | {med['seconds_new']:.3f} | {np.mean([r['dice_new'] for r in rows]):.3f} |",
             f"| speed-up | {med['seconds_old'] / med['seconds_new']:.2f}x | |", "",
             f"Where the time goes now ({prof_case.name}, near start; medians of {repeats} fits, s):", "",
             "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in sorted(prof.items(), key=lambda kv: -kv[1])]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_write(out / "dynamic_speedup.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "dynamic_speedup.json", "w") as f:
        json.dump(dict(baseline=a.baseline, rows=rows, median=med, profile=prof,
                       defaults=splits.fit_defaults()), f, indent=1)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
