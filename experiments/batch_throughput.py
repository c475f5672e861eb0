"""Batched gradient fits against one by one: slices/s of ``jm.fit_batch`` (vmap and lax.map) and of
``jm.segment(..., method="gradient")`` in a loop, at the same Dice.

Usage::

    python experiments/batch_throughput.py [--batches 1 16 64] [--repeats 3] [--out results/batch]

The slices are the first cases of the **test** split (``experiments/splits.py``: MNI152 slices at 1 and
2 mm with their perturbations, then phantoms), cycled to the largest batch, each from its near or far
start (never read from the reference), without a shape model. They have several sizes, so a batch
holds several field buckets (``jm.fitting.batch.bucket_of``). Every mode fits the same slices; each
mode and batch size runs once to compile, then ``--repeats`` times, alternating the modes in each
round so that a change in the machine's load hits all alike; the table gives medians. The time of a
batch is split by its progress callback into the numpy preparation (meshing, pose grid, fields), the
compiled stages and the per-image closing relaxation.

Writes ``batch.md`` and ``batch.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import splits  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh.fitting.batch import bucket_of  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.metrics import dice  # noqa: E402

MODES = ("one by one", "fit_batch map", "fit_batch vmap")


def slices(n):
    """``n`` (image, init, reference, name) of the test split, near and far starts, cycled."""
    out = []
    for case in splits.cases("test"):
        if case.dataset == "ITK subject":
            continue  # a 270 x 206 slice of a whole head: its own bucket, and one case only
        if case.pixel_mm != 1.0:
            continue  # a batch has one configuration, so one pixel size: the 1 mm slices (not 2 mm or scaled)
        for start in ("near", "far"):
            out.append((case.image, splits.start_mask(case, start), case.reference, f"{case.name} {start}"))
    return [out[k % len(out)] for k in range(n)]


def run_mode(mode, items):
    """One timed run: ``(seconds, dices, phases)``; ``phases`` splits a batch's time (None one by one)."""
    images, inits = [i for i, _, _, _ in items], [m for _, m, _, _ in items]
    marks = {}

    def progress(done, total, label):
        marks["prepared" if label == "prepared" else "stages"] = time.perf_counter()

    t0 = time.perf_counter()
    if mode == "one by one":
        masks = [jm.segment(img, init, method="gradient", dtype="float32")[0] for img, init in zip(images, inits)]
        phases = None
    else:
        res = jm.fit_batch(images, inits, dtype="float32", batch_mode=mode.split()[-1], progress=progress)
        masks = [m for m, _ in res]
    seconds = time.perf_counter() - t0
    if mode != "one by one":
        phases = dict(prepare=marks["prepared"] - t0, stages=marks["stages"] - marks["prepared"],
                      relax=t0 + seconds - marks["stages"])
    return seconds, [dice(m, r) for m, (_, _, r, _) in zip(masks, items)], phases


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="results/batch")
    a = p.parse_args(argv)
    items_all = slices(max(a.batches))
    rows = []
    for b in a.batches:
        items = items_all[:b]
        buckets = sorted({bucket_of(np.shape(i)) for i, _, _, _ in items})
        runs = {m: [] for m in MODES}
        for m in MODES:
            run_mode(m, items)  # compiles (and fills the stage-runner cache)
        for _ in range(a.repeats):
            for m in MODES:
                runs[m].append(run_mode(m, items))
                print(b, m, f"{runs[m][-1][0]:.2f} s", flush=True)
        base = float(np.median([s for s, _, _ in runs["one by one"]]))
        for m in MODES:
            secs = float(np.median([s for s, _, _ in runs[m]]))
            d = runs[m][-1][1]
            ph = [r[2] for r in runs[m] if r[2] is not None]
            rows.append(dict(batch=b, mode=m, buckets=len(buckets), seconds=secs, slices_per_s=b / secs,
                             speedup=base / secs, mean_dice=float(np.mean(d)), min_dice=float(np.min(d)),
                             max_dice_diff=float(np.max(np.abs(np.subtract(d, runs["one by one"][-1][1])))),
                             **({k: float(np.median([x[k] for x in ph])) for k in ph[0]} if ph else {})))
            print(rows[-1], flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = ["# Batched gradient fits against one by one", "",
             f"Command: `python experiments/batch_throughput.py --batches {' '.join(map(str, a.batches))} --repeats "
             f"{a.repeats}`. {os.cpu_count()} CPU cores, load average {load:.1f} at the end. Test-split slices "
             "(experiments/splits.py; MNI152 at 1 and 2 mm with perturbations, phantoms), near and far starts, no "
             "model, float32; medians of the repeats, all modes alternated in each round. Speed-up: against one by "
             "one at the same batch. Dice diff: the largest |Dice - Dice one by one| over the batch. prepare / "
             "stages / relax: the batch's numpy preparation, compiled gradient stages and per-image closing "
             "relaxation, s.", "",
             "| batch | buckets | mode | s | slices/s | speed-up | mean Dice | min Dice | Dice diff | prepare | stages "
             "| relax |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ph = " | ".join(f"{r[k]:.2f}" if k in r else "" for k in ("prepare", "stages", "relax"))
        lines.append(f"| {r['batch']} | {r['buckets']} | {r['mode']} | {r['seconds']:.2f} | {r['slices_per_s']:.2f} | "
                     f"{r['speedup']:.2f} | {r['mean_dice']:.3f} | {r['min_dice']:.3f} | {r['max_dice_diff']:.3f} | "
                     f"{ph} |")
    with atomic_write(out / "batch.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "batch.json", "w") as f:
        json.dump(rows, f, indent=1)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
