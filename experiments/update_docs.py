"""Copy the result tables and figures into the docs' pages and the README's headline block.

Usage::

    python experiments/update_docs.py [--check]

It writes ``docs/results.md`` whole, the blocks between the markers of ``docs/guide/volume.md``,
``docs/guide/morphometry.md`` and ``docs/architecture.md``, and the README's headline numbers. Every table
comes from a file under ``results/`` that an experiment script wrote; this script only assembles them (it
computes nothing). ``--check`` exits with status 1 when a page is out of date (the test suite runs it).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
RESULTS_PAGE = DOCS / "results.md"
ARCH_BEGIN = "<!-- ARCHITECTURE:BEGIN (written by experiments/update_docs.py) -->"
ARCH_END = "<!-- ARCHITECTURE:END -->"


#: The gallery, three figures a row: (results folder, ((file stem, caption), ...)).
GALLERY = (
    ("core", (("fig1_structures", "Fig. 1: medial structures"), ("fig9_spring_types", "Fig. 9: spring types"),
              ("fig3_user_forces", "Fig. 3: user (mouse-spring) forces"))),
    ("operators", (("fig8_operators", "Fig. 8 a-g: bulge, bend, taper and their composition"),
                   ("fig8_more_operators", "stretch, local and global scale, bend K and 1/K"),
                   ("bend_curvature", "bend (eq. 7-8): the curvature it makes"))),
    ("operators", (("fig5_coefficient_map", "Fig. 5: the bulge coefficient map (eq. 5)"),
                   ("fig10_force_fields", "Fig. 10: rotation and translation force fields"),
                   ("fig11_affine", "Fig. 11: affine transforms by forces (sec. 3.3)"))),
    ("meshing", (("fig16_mni", "Fig. 16: mask, skeleton, medial axis, mesh (MNI152 CC)"),
                 ("sampling_methods", "the four medial sampling methods"), ("phantoms", "synthetic CC phantoms"))),
    ("pca", (("fig12_pc1", "Fig. 12: first PC of each deformation type"),
             ("fig14_splenium_stretch", "Fig. 14: splenium stretch (regional)"),
             ("fig15_genu_bend", "Fig. 15: genu bend (regional)"))),
)


def _stale_defaults(path: Path, now: dict, script: str = "speed_accuracy.py") -> str:
    """A line saying which of the fits' defaults ``now`` (``splits.fit_defaults()``) differ from those the
    run of ``experiments/<script>`` at ``path`` recorded (``""`` when none do)."""
    then = json.loads(path.read_text()).get("defaults") if path.exists() else None
    if then is None:
        return ("**Stale:** this run did not record the fits' defaults; they may have changed since "
                f"(the segmentation tables above are current). Rerun `python experiments/{script}`.")
    changed = []
    for fit, cfg in now.items():
        old = then.get(fit, {})
        changed += [f"{fit}.{k} {old.get(k)!r} -> {v!r}" for k, v in cfg.items() if old.get(k) != v]
    return ("**Stale:** the fits' defaults changed since this run (" + "; ".join(changed) + "). Rerun `python "
            f"experiments/{script}`.") if changed else ""


def _read(rel):
    path = ROOT / rel
    if not path.exists():
        raise SystemExit(f"{rel} is missing; run the experiment that writes it (see this script's sections)")
    return path.read_text()


def _tables(text):
    """The markdown tables of a file, in order, each as one string."""
    out, cur = [], []
    for line in text.splitlines():
        if line.startswith("|"):
            cur.append(line)
        elif cur:
            out.append("\n".join(cur))
            cur = []
    if cur:
        out.append("\n".join(cur))
    return out


def _section(text, title):
    """The table that follows the ``## title`` heading (or ``**title**`` line) of a results file."""
    m = re.search(rf"^(?:#+ |\*\*){re.escape(title)}.*?$\n(.*?)(?=^#+ |^\*\*|\Z)", text, re.S | re.M)
    if not m:
        raise SystemExit(f"no section {title!r} in a results file; rerun its experiment")
    return _tables(m.group(1))[0]


def _lines_with(text, prefix):
    return "\n".join(line for line in text.splitlines() if line.startswith(prefix))


#: How a page reaches the repository's root (where results/ is), by the page being written.
UP = {"results": "../", "guide": "../../", "readme": ""}
_up = "../"


def _img(rel, alt, width=None):
    """A figure in MyST Markdown (``rel`` from the repository's root), as seen from the page being written."""
    return f"![{alt}]({_up}{rel})" + (f"{{width={width}px}}" if width else "")


def _details(summary, body):
    return f"<details><summary>{summary}</summary>\n\n{body}\n\n</details>"


def build() -> str:
    global _up
    _up = UP["results"]
    parts = ["<!-- written by experiments/update_docs.py from the files under results/; do not edit -->", "",
             "# Results", "",
             "Every figure and table here was made by the script named with it, on the machine named in its "
             "file (CPU unless stated), and copied in by `python experiments/update_docs.py`. Times are "
             "medians of repeated runs measured side by side in one process.", ""]

    # gallery ------------------------------------------------------------------------------
    parts += ["## The paper's figures, reproduced", "",
              "`python experiments/figures_core.py` (results/core), `python experiments/figures_operators.py` "
              "(results/operators), `python experiments/figures_meshing.py` (results/meshing), "
              "`python experiments/figures_pca.py` (results/pca).", "",
              "| | | |", "|---|---|---|"]
    for folder, row in GALLERY:
        parts += ["| " + " | ".join(_img(f"results/{folder}/{name}.png", name, 280) for name, _ in row) + " |",
                  "| " + " | ".join(caption for _, caption in row) + " |"]
    parts += [""]

    rt = _read("results/meshing/roundtrip.md")
    parts += ["Mask → mesh → mask round trip (`python experiments/figures_meshing.py`, "
              "results/meshing/roundtrip.md): " + _lines_with(rt, "n_medial = 30").strip(), "",
              _details("round-trip Dice by case and sampling method", _tables(rt)[0]), ""]
    sr = _read("results/operators/safe_range.md")
    parts += ["Safe amplitude range of the operators (`python experiments/figures_operators.py`, "
              "results/operators/safe_range.md):", "", _tables(sr)[0], ""]

    # dev / test -----------------------------------------------------------------------------
    sys.path.insert(0, str(ROOT / "experiments"))
    import splits

    parts += ["## Dev and test", "",
              "`experiments/splits.py` declares which images may tune a default (dev) and which are only reported "
              "(test); every table below says which split it is on, and the recommended method is picked on test. "
              "**Dev** "
              + splits.__doc__.split("**Dev**", 1)[1].split("**Shape models**", 1)[0].replace("\n", " ").strip()
              .replace("  ", " "), "",
              "**Shape models** " + splits.__doc__.split("**Shape models**", 1)[1].strip().replace("\n", " "), "",
              "**Tuning.** `python experiments/dev_probe.py --set dev|warp1|warp2|thick [--override NAME=VALUE]` "
              "fits one dev set (the dev split, a warp probe, the thick-splenium probe) under a config's overrides "
              "and prints the mean and worst Dice and the MNI slices' area bias; it refuses a test case. The rows "
              "below that quote a probe come from it (or from the same fits before it existed).", "",
              _details("every tuned constant and the dev data it was tuned on",
                       "| constant | tuned on (dev) |\n|---|---|\n"
                       + "\n".join(f"| `{k}` | {v} |" for k, v in splits.TUNED.items())), ""]

    # segmentation -------------------------------------------------------------------------
    seg = _read("results/segmentation/cc_segmentation.md")
    test_part = seg.split("## Test", 1)[1].split("## Dev", 1)[0]
    dev_part = seg.split("## Dev", 1)[1].split("## Targets", 1)[0]
    tt, dt = _tables(test_part), _tables(dev_part)
    parts += ["## Corpus callosum segmentation: test", "",
              "`python experiments/cc_segmentation.py` (results/segmentation/cc_segmentation.md): jaxmesh's four fits "
              "(`dynamic` = `jm.segment(image, init, pixel_mm=...)`, the default; `+ model` with a shape model of the "
              "dev references, `--training-masks DIR`; `gradient` = `method=\"gradient\"`) and three scikit-image "
              "baselines (tuned on the dev MNI near starts), from near and far starts that never read the reference.",
              "", _lines_with(seg, "Command").strip(), "", "**The issue's targets on test**", "",
              _read("results/segmentation/targets.md").strip(), "", tt[1], "",
              _details("test, by dataset", tt[0]), "", _details("test, by perturbation (mean Dice)", tt[2]), "",
              "| typical test case (dynamic, median Dice) | worst test case (dynamic) | worst test case (gradient + "
              "model) |", "|---|---|---|",
              f"| {_img('results/segmentation/overlay_typical.png', 'typical', 300)} | "
              f"{_img('results/segmentation/overlay_worst.png', 'worst', 300)} | "
              f"{_img('results/segmentation/overlay_worst_gradient_model.png', 'worst gradient + model', 300)} |", "",
              "## Corpus callosum segmentation: dev", "",
              "The same fits on the dev split (the images the defaults were tuned on):", "", dt[1], "",
              _details("dev, by dataset", dt[0]), "", _details("dev, by perturbation (mean Dice)", dt[2]), ""]
    pca = _read("results/pca/segment.md")
    parts += ["The paper's model-driven dynamic schedule (statistical actuation of the regional PCA) on the MNI "
              "x = 0 slice, with a model of x = 1..6 (`python experiments/figures_pca.py`, "
              "results/pca/segment.md):", "", _details("model-driven segmentation table", pca.strip()), ""]

    # speed / accuracy -------------------------------------------------------------------------
    sa = _read("results/speed_accuracy/speed_accuracy.md")
    sd = _read("results/speed_accuracy/dynamic_speedup.md")
    stale = _stale_defaults(ROOT / "results/speed_accuracy/speed_accuracy.json", splits.fit_defaults())
    sd_stale = _stale_defaults(ROOT / "results/speed_accuracy/dynamic_speedup.json", splits.fit_defaults(),
                               "speed_dynamic.py")
    parts += ["## Speed / accuracy (test)", "",
              "`python experiments/speed_accuracy.py` (results/speed_accuracy/speed_accuracy.md), on the unperturbed "
              "test images. The recommendation is the line below the table, picked on test by the rule it states.",
              "", _lines_with(sa, "Command").strip(), "", *([stale, ""] if stale else []), _tables(sa)[0], "",
              "\n".join(line for line in sa.splitlines()
                        if line.startswith(("The picks", "Recommended", "Fastest", "Pareto"))),
              "", _img("results/speed_accuracy/pareto.png", "speed/accuracy Pareto plot", 640), "",
              "The dynamic default against the package before this issue, side by side in one process "
              "(`python experiments/speed_dynamic.py`, results/speed_accuracy/dynamic_speedup.md):", "",
              _lines_with(sd, "Command").strip(), "", *([sd_stale, ""] if sd_stale else []), _tables(sd)[0], "",
              _details("where its time goes", _tables(sd)[1]), ""]
    eq = _read("results/gradfit/equilibrium.md")
    eqt = _tables(eq)
    parts += ["The fast equilibrium path against the eq. 4 reference, and the energy along lines through the "
              "answer (`python experiments/figures_gradfit.py`, results/gradfit/equilibrium.md):", "",
              "\n\n".join(eqt), "", _img("results/gradfit/energy_lines.png", "energy lines", 640), ""]

    # dynamics benchmark -------------------------------------------------------------------------
    b = _read("results/bench/dynamics.md")
    parts += ["## Dynamics benchmark", "",
              "`jaxmesh bench` (= `python experiments/bench_dynamics.py --out results/bench`; "
              "results/bench/dynamics.md). One eq. 4 step is the full eq. 2 spring force with damping, drag "
              "and the update; numpy and numba run the same equations.", "",
              _lines_with(b, "Command").strip(), "",
              "**ns per spring update**", "", _section(b, "ns per spring update"), "",
              "**batches (vmap)**", "", _section(b, "vmap batch throughput"), "",
              "**gradient through the scan**", "", _section(b, "gradient through the scan"), "",
              "**model only what a scene requires**: cost per step by the terms a scene names, and the "
              "gradient fit by the regional models it activates", "",
              _section(b, "model only what a scene requires"), "", _section(b, "fitting a subset"), "",
              "**speed / accuracy of the integrators** (bulge actuation over 10 time units, RMS error against "
              "RK4 at dt = 1e-4 in float64): the cheapest setting per error level", "",
              _section(b, "cheapest setting per error level"), "",
              _details("every integrator, dt and dtype", _section(b, "speed / accuracy")), ""]

    # stability -------------------------------------------------------------------------------
    s = _read("results/stability/stability.md")
    body = s.split("\n", 1)[1].strip()
    totals = _lines_with(s, "**Totals**").strip()
    parts += ["## Numerical stability at the extremes", "",
              "`python experiments/stability.py` (results/stability/stability.md): every integrator, float32 "
              "and float64, across stiffness, dt, mass, operator amplitude, degenerate geometry, mesh size, "
              "images, image-force strength × σ, user forces and 1e5-step rollouts. No `SILENT` cell: every "
              "divergence was caught and reported (the tests assert it).", "", totals, "",
              _details("the whole stability table", body), ""]

    # morphometry -------------------------------------------------------------------------------
    ma = _read("results/measure/accuracy.md")
    parts += ["## Morphometry accuracy", "",
              "`python experiments/measure_accuracy.py` (results/measure/accuracy.md): area, length and mean "
              "thickness of jaxmesh's fitted mesh (`jm.segment` from starts that never read the reference, then "
              "`jm.measure`) against the same numbers measured on the reference mask.", "",
              "\n".join(line for line in ma.splitlines() if line.startswith(("Target met", "Command"))), "",
              _details("every case", _tables(ma)[0]), "",
              "| QC: medial axis, 100 thickness chords, Witelson subdivisions | thickness profiles |", "|---|---|",
              f"| {_img('results/measure/qc_mni_x0_fit.png', 'measure qc', 400)} | "
              f"{_img('results/measure/profiles_mni.png', 'thickness profiles', 400)} |", ""]

    # throughput: cold start and batches --------------------------------------------------------
    cs = _read("results/cold_start/cold_start.md")
    parts += ["## Cold start", "",
              "`python experiments/cold_start.py` (results/cold_start/cold_start.md): fresh `python -m jaxmesh` "
              "processes timed from outside. What a second process reuses (`jaxmesh.cache`; folder "
              "`JAXMESH_CACHE_DIR`, off with `--no-cache`): the traced programs of the fit's compiled stages, "
              "kept on disk with `jax.export` (no tracing or lowering again), their XLA executables from JAX's "
              "persistent compilation cache, and image fields padded to a ladder of bucket sizes (32, 48, 64, "
              "96, 128, 192, 256, ... px) so that nearby sizes share programs. The preparation around them runs "
              "in numpy (a `jnp` call on concrete data builds and compiles a program of its own in a fresh "
              "process).", "",
              "\n".join(line for line in cs.splitlines() if line.startswith("Command")), "", _tables(cs)[0], "",
              "\n".join(line for line in cs.splitlines() if line.startswith("A second process")), ""]
    cg = _read("results/cold_start/cold_start_gradient.md")
    parts += ["The same for `segment --method gradient` (results/cold_start/cold_start_gradient.md):", "",
              "\n".join(line for line in cg.splitlines() if line.startswith("Command")), "", _tables(cg)[0], "",
              "\n".join(line for line in cg.splitlines() if line.startswith("A second process")), ""]
    bt = _read("results/batch/batch.md")
    parts += ["## Batches", "",
              "`python experiments/batch_throughput.py` (results/batch/batch.md): `jm.fit_batch` mapped "
              "(`lax.map`, the default) and vectorised (`vmap`) against `jm.segment(..., method=\"gradient\")` one "
              "slice after another, side by side in one run.", "",
              "\n".join(line for line in bt.splitlines() if line.startswith("Command")), "", _tables(bt)[0], ""]
    ce = _read("results/batch/ceiling.md")
    cj = json.loads(_read("results/batch/ceiling.json"))
    best = max(cj["summary"], key=lambda r: r["ceiling_r"])
    parts += ["**The ceiling of any batch on this CPU.** `python experiments/batch_ceiling.py` "
              "(results/batch/ceiling.md) measures, on the same slices one by one, the per-image numpy work "
              "(meshing, fields, rasterising), a lower bound on the compiled work, and what `jax.vmap` over 64 "
              "images does to the compiled dynamics' cost per image: each image still costs "
              f"r = {cj['vmap'][0]['ratio']:.2f} of its one-by-one compiled time ({cj['vmap'][1]['ratio']:.2f} with "
              "the fields cropped to a small window, so the fields' size is not the cause). "
              "With today's per-image numpy work no batch can beat one by one by "
              f"more than {best['ceiling_r']:.2f}x ({best['method']}), below the 3x target at B = 64. If the fields "
              "and the rasterising also ran inside the batch's compiled program at no cost, leaving only the "
              f"meshing in numpy, the bound would be {best['ceiling_meshing']:.2f}x: the target needs that, and "
              "a batched fit whose Python orchestration costs almost nothing.", "",
              "\n".join(line for line in ce.splitlines() if line.startswith("Command")), "", _tables(ce)[0], "",
              _tables(ce)[1], ""]
    if cj.get("threads"):
        th = ", ".join(f"{t['speedup']:.2f}x ({t['method']})" for t in cj["threads"])
        parts += ["The ceilings count one core. The second core gives little: the same one-by-one fits over a pool "
                  f"of 2 Python threads run {th} as fast as in one thread, since the fits' Python work (the "
                  "dispatch of compiled calls, numpy preparation, the stages' orchestration) holds the interpreter "
                  "lock. Two worker processes (`jaxmesh cc --workers 2`, below) are the way to use both cores.", "",
                  _tables(ce)[2], ""]

    # cohorts on Dask ---------------------------------------------------------------------------
    c = _read("results/cohort/cohort_scale.md")
    ct = _tables(c)
    parts += ["## Many subjects on Dask", "",
              "`python experiments/cohort_scale.py` (results/cohort/cohort_scale.md): `jaxmesh cc`'s runner "
              "(`jaxmesh.cohort.run_cohort`) on LocalClusters of 1 and 2 worker processes, side by side.", "",
              _lines_with(c, "Machine:").strip(), "", ct[0], "", _lines_with(c, "2 workers / 1 worker").strip(), "",
              ct[1], "", "Scheduler overhead per task, measured with no-op tasks:", "", ct[2], "",
              f"**Projection to 10,000 subjects.** {_lines_with(c, 'Model:').strip()}", "", ct[3], "",
              _lines_with(c, "Where it stops scaling").strip(), ""]
    return "\n".join(parts).rstrip() + "\n"


def build_architecture() -> str:
    """The module table (``python experiments/architecture.py`` writes it from the source)."""
    table = _tables(_read("results/architecture/modules.md"))[0]
    return _details("every module, by layer (from its docstring)", table) + "\n"


VOLUME_BEGIN = "<!-- VOLUME:BEGIN (written by experiments/update_docs.py) -->"
VOLUME_END = "<!-- VOLUME:END -->"


def build_volume() -> str:
    """The pose study's table (``python experiments/volume_poses.py`` writes results/volume/poses.md)."""
    global _up
    _up = UP["guide"]
    vp = _read("results/volume/poses.md")
    return ("\n".join(line for line in vp.splitlines() if line.startswith("Command")) + "\n\n"
            + _tables(vp)[0] + "\n\n"
            + "| worst test pose | worst dev pose |\n|---|---|\n"
            + f"| {_img('results/volume/worst_pose_test.png', 'worst test pose', 400)} | "
            + f"{_img('results/volume/worst_pose_dev.png', 'worst dev pose', 400)} |\n")


STABILITY_BEGIN = "<!-- STABILITY:BEGIN (written by experiments/update_docs.py) -->"
STABILITY_END = "<!-- STABILITY:END -->"


def build_stability() -> str:
    """The measures under pose and start (``python experiments/measure_stability.py``, results/stability) and the
    confidence's validation (``python experiments/confidence.py``, results/confidence)."""
    global _up
    _up = UP["guide"]
    st = _read("results/measure_stability/stability.md")
    conf = _read("results/confidence/confidence.md")
    tables = _tables(st)
    body = "\n".join(line for line in st.splitlines() if line.startswith("Command")) + "\n\n"
    body += tables[0] + "\n\n" + tables[1] + "\n\n"
    if len(tables) > 2:
        body += _details("the six starts on every start case (results/measure_stability/stability.md)",
                         tables[2]) + "\n"
    body += "\n" + "\n".join(line for line in conf.splitlines() if line.startswith("Command")) + "\n\n"
    body += _tables(conf)[0] + "\n\n"
    body += _img("results/confidence/reliability.png", "reliability of the confidence", 360) + "\n"
    return body


def _replace(text, begin, end, body):
    if begin not in text or end not in text:
        raise SystemExit(f"README.md lacks the markers {begin!r} ... {end!r}")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return head + begin + "\n" + body + end + tail


HEADLINE_BEGIN = "<!-- HEADLINE:BEGIN (written by experiments/update_docs.py) -->"
HEADLINE_END = "<!-- HEADLINE:END -->"


def build_headline() -> str:
    """The README's headline numbers: the segmentation targets on test and the whole job under head pose."""
    global _up
    _up = UP["readme"]
    targets = _read("results/segmentation/targets.md").strip()
    vp = _read("results/volume/poses.md")
    return ("Segmentation of the test slices (`python experiments/cc_segmentation.py`; mean Dice against the "
            "references, from starts that never read them, and seconds per slice after compilation on a "
            "2-core CPU):\n\n" + targets + "\n\n"
            + "The whole job, `jaxmesh cc`, on a head under 20 random rigid poses (`python "
            "experiments/volume_poses.py`; MNI152 is dev, the ITK subject test):\n\n"
            + _tables(vp)[0] + "\n")


def pages() -> dict[Path, str]:
    """Every page this script writes, with its new text."""
    def marked(path, *blocks):
        text = path.read_text()
        for begin, end, body in blocks:
            text = _replace(text, begin, end, body)
        return text

    return {
        RESULTS_PAGE: build(),
        DOCS / "architecture.md": marked(DOCS / "architecture.md", (ARCH_BEGIN, ARCH_END, build_architecture())),
        DOCS / "guide" / "volume.md": marked(DOCS / "guide" / "volume.md", (VOLUME_BEGIN, VOLUME_END, build_volume())),
        DOCS / "guide" / "morphometry.md": marked(DOCS / "guide" / "morphometry.md",
                                                  (STABILITY_BEGIN, STABILITY_END, build_stability())),
        README: marked(README, (HEADLINE_BEGIN, HEADLINE_END, build_headline())),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if a page is out of date")
    a = p.parse_args(argv)
    new = pages()
    stale = [path for path, text in new.items() if not path.exists() or path.read_text() != text]
    if a.check:
        if stale:
            names = ", ".join(str(path.relative_to(ROOT)) for path in stale)
            print(f"out of date: {names}; run python experiments/update_docs.py")
            sys.exit(1)
        return
    for path in stale:
        tmp = path.with_suffix(".md.tmp")
        tmp.write_text(new[path])
        tmp.replace(path)
    print(f"wrote {len(stale)} of {len(new)} pages ({RESULTS_PAGE.relative_to(ROOT)}: "
          f"{len(new[RESULTS_PAGE].splitlines())} lines)")


if __name__ == "__main__":
    main()
