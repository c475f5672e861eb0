"""Dev probes: the fits of one dev set under a configuration's overrides, for tuning a default.

Usage::

    python experiments/dev_probe.py [--set dev|warp1|warp2|thick] [--method dynamic|gradient] [--model]
                                    [--override NAME=VALUE]... [--against-defaults] [--limit N]
                                    [--out FILE.json]

Sets (all dev, :mod:`splits`; no test image can be named): ``dev`` the dev split (:func:`splits.dev_split`,
the shape model of each case's dev training masks with ``--model``), ``warp1`` and ``warp2`` the warp probes
(:func:`splits.warp_probe`), ``thick`` the thick-splenium probe (:func:`splits.thick_probe`). Every case is
fitted from its near and far starts (:func:`splits.start_mask`, never read from the reference) by
``jm.segment(image, start, method=..., pixel_mm=..., **overrides)``.

``--override NAME=VALUE`` sets one option of the fit's config (``jm.DynamicConfig`` or ``jm.GradientConfig``);
VALUE is JSON (``null``, a number, a list for a tuple). The numbers of :data:`splits.TUNED` that name a probe
come from this script, e.g. the relaxation's region strength on the thick probe::

    python experiments/dev_probe.py --set thick --override relax_k_reg=0.8

``--against-defaults`` fits every case with the defaults too, alternating with the overrides, so that
their times are measured side by side (a time step's cost, e.g. ``--override dt=0.05``).

Prints one summary line (mean and worst Dice, fits below 0.85, the MNI cases' mean Dice and mean area
bias, the phantoms' mean Dice, the median seconds per fit after the first) and the five worst fits; with
``--out`` writes them, with every fit's row, as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import splits  # noqa: E402

import jaxmesh as jm  # noqa: E402
from jaxmesh.io import atomic_write  # noqa: E402
from jaxmesh.metrics import dice  # noqa: E402

SETS = {"dev": splits.dev_split, "warp1": lambda: splits.warp_probe(1),
        "warp2": lambda: splits.warp_probe(2), "thick": splits.thick_probe}
CONFIGS = {"dynamic": jm.DynamicConfig, "gradient": jm.GradientConfig}


def parse_override(text: str, method: str) -> tuple[str, object]:
    """``NAME=VALUE`` -> ``(name, value)``: VALUE parsed as JSON (lists become tuples); NAME checked."""
    name, sep, raw = text.partition("=")
    fields = set(CONFIGS[method]().flat())
    if not sep or name not in fields:
        raise ValueError(f"--override {text!r}: expected NAME=VALUE with NAME an option of "
                         f"{CONFIGS[method].__name__} (e.g. relax_k_reg=0.8)")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        raise ValueError(f"--override {text!r}: VALUE {raw!r} is not JSON; write a number, null, or a list "
                         "such as [3.5, 2, 1]") from None
    return name, tuple(value) if isinstance(value, list) else value


def _after_first(seconds) -> np.ndarray:
    """The times after the first fit (which compiles), or the only one."""
    return np.asarray(seconds[1:] or seconds)


def _summary(rows, seconds) -> dict:
    d = np.array([r["dice"] for r in rows])
    mni = [r for r in rows if r["dataset"] == "MNI"]
    phantom = [r for r in rows if r["dataset"] == "phantom"]

    def mean(rs, key):
        return float(np.mean([r[key] for r in rs])) if rs else None

    return dict(n=len(rows), mean=float(d.mean()), worst=float(d.min()), below_085=int((d < 0.85).sum()),
                mni_mean=mean(mni, "dice"), mni_area=mean(mni, "area"), phantom_mean=mean(phantom, "dice"),
                median_s=float(np.median(_after_first(seconds))))


def run(cases, *, method="dynamic", model=False, overrides=None, limit=None, against_defaults=False):
    """Fit every case (the first ``limit``) from its near and far starts; returns (rows, summary).

    ``against_defaults``: every fit is also made with the defaults, the two alternating (which goes
    first swaps from fit to fit), so that their times are measured side by side in one run; the
    summary then has ``defaults`` (the defaults' summary, their rows under ``"config": "defaults"``)
    and ``time_ratio`` (the median over fits of the overrides' seconds over the defaults').
    """
    overrides = dict(overrides or {})
    CONFIGS[method].of(**overrides)  # a bad value fails here, before any fit
    configs = {"overrides": overrides, **({"defaults": {}} if against_defaults else {})}
    rows = {k: [] for k in configs}
    seconds = {k: [] for k in configs}
    for case in list(cases)[:limit]:
        if case.split != "dev":
            raise ValueError(f"case {case.name!r} is {case.split}: a probe tunes on dev cases only")
        shape_model = splits.model_for(case) if model else None
        for start in ("near", "far"):
            init = splits.start_mask(case, start)
            order = list(configs) if len(seconds["overrides"]) % 2 == 0 else list(configs)[::-1]
            for key in order:
                t0 = time.perf_counter()
                mask = jm.segment(case.image, init, method=method, model=shape_model, pixel_mm=case.pixel_mm,
                                  **configs[key])[0]
                seconds[key].append(time.perf_counter() - t0)
                rows[key].append(dict(case=case.name, dataset=case.dataset, start=start,
                                      dice=float(dice(mask, case.reference)),
                                      area=float(mask.sum() / case.reference.sum() - 1.0)))
    summary = _summary(rows["overrides"], seconds["overrides"])
    if not against_defaults:
        return rows["overrides"], summary
    ratio = _after_first(seconds["overrides"]) / _after_first(seconds["defaults"])
    summary.update(defaults=_summary(rows["defaults"], seconds["defaults"]), time_ratio=float(np.median(ratio)))
    return rows["overrides"] + [dict(r, config="defaults") for r in rows["defaults"]], summary


def summary_line(tag: str, s: dict) -> str:
    """One line: ``tag mean M worst W n<0.85 K [MNI m area a] [phantoms p] n=N s S``."""
    parts = [tag, f"mean {s['mean']:.4f}", f"worst {s['worst']:.3f}", f"n<0.85 {s['below_085']}"]
    if s["mni_mean"] is not None:
        parts.append(f"MNI {s['mni_mean']:.4f} area {100 * s['mni_area']:+.1f}%")
    if s["phantom_mean"] is not None:
        parts.append(f"phantoms {s['phantom_mean']:.4f}")
    return " ".join(parts + [f"n={s['n']}", f"s {s['median_s']:.3f}"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--set", default="dev", choices=list(SETS))
    p.add_argument("--method", default="dynamic", choices=list(CONFIGS))
    p.add_argument("--model", action="store_true", help="fit with each case's dev shape model")
    p.add_argument("--override", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--limit", type=int, default=None, help="only the first N cases (for the tests)")
    p.add_argument("--against-defaults", action="store_true",
                   help="also fit each case with the defaults, alternating, and print the median time ratio")
    p.add_argument("--out", default=None, help="write the rows and the summary to this JSON file")
    a = p.parse_args(argv)
    try:
        overrides = dict(parse_override(o, a.method) for o in a.override)
        rows, summary = run(SETS[a.set](), method=a.method, model=a.model, overrides=overrides, limit=a.limit,
                            against_defaults=a.against_defaults)
    except ValueError as e:
        p.error(str(e))
    fit = f"{a.set} {a.method}{' + model' if a.model else ''}"
    print(summary_line(f"{fit} {overrides or 'defaults'}", summary))
    if a.against_defaults:
        print(summary_line(f"{fit} defaults", summary["defaults"]))
        print(f"time ratio (overrides / defaults, median over fits, side by side): {summary['time_ratio']:.3f}")
    for r in sorted((r for r in rows if "config" not in r), key=lambda r: r["dice"])[:5]:
        print(f"    {r['case']} ({r['start']}): Dice {r['dice']:.3f}, area {100 * r['area']:+.1f}%")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(a.out, "w") as f:
            json.dump(dict(set=a.set, method=a.method, model=a.model, overrides=overrides, summary=summary,
                           rows=rows), f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
