"""The ``jaxmesh`` command (``python -m jaxmesh`` is the same).

Each subcommand is a ``_cmd_<name>(args)`` function registered in :func:`build_parser`.
Errors in user input are reported as one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from .fitting import PRESETS

__all__ = ["build_parser", "main"]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


#: Default number of medial nodes, shared by ``segment``, ``mesh`` and ``train``.
DEFAULT_N_MEDIAL = 30


def _write_outputs(out: Path, image, mask, mesh, *, init=None, reference=None, title=None, meta=None, pixel_mm=1.0,
                   anterior="right"):
    from jaxmesh.io import atomic_write, save_mesh, write_mask
    from jaxmesh.morphometry import measure
    from jaxmesh.viz import overlay_figure, save_figure

    # every check before the first file, so that the outputs are written whole or not at all
    bad = [n for n in ("x", "v", "mass", "rest", "ks", "kd") if not np.all(np.isfinite(np.asarray(getattr(mesh, n))))]
    if bad:
        raise CLIError(f"the fitted mesh has NaN/inf in {', '.join(bad)}; nothing was written")
    if not np.asarray(mask).any():
        raise CLIError("the fitted mesh covers no pixel of the image (it left the image or collapsed); nothing was "
                       "written; try a smaller --k-ext or a closer --init-mask")
    measures = measure(mesh, pixel_mm=pixel_mm, anterior=anterior, shape=np.asarray(mask).shape).to_dict()
    out.mkdir(parents=True, exist_ok=True)
    write_mask(out / "mask.png", mask)
    save_mesh(out / "mesh.json", mesh, meta=meta)
    save_figure(overlay_figure(image, mesh, init=init, reference=reference, title=title), out / "overlay.png")
    with atomic_write(out / "measures.json", "w") as f:
        f.write(json.dumps(measures, indent=1))
    return measures


def _cmd_segment(args) -> int:
    import jaxmesh as jm
    from jaxmesh.io import image_pixel_mm, read_image, read_mask
    from jaxmesh.metrics import summary

    kw = dict(slice_index=args.slice, axis=args.axis, rot90=args.rot90)
    image = read_image(args.image, **kw)
    pixel_mm = args.pixel_mm
    if pixel_mm is None:
        sizes = image_pixel_mm(args.image, axis=args.axis, rot90=args.rot90) or (1.0, 1.0)
        if not np.isclose(sizes[0], sizes[1], rtol=1e-4):
            raise CLIError(f"{Path(args.image).name} has {sizes[0]:g} x {sizes[1]:g} mm pixels; the fit needs square "
                           "pixels: resample the slice, or pass --pixel-mm")
        pixel_mm = float(sizes[0])
    init = read_mask(args.init_mask, shape=image.shape, **kw)
    reference = read_mask(args.reference, shape=image.shape, **kw) if args.reference else None
    model = _segment_model(args)
    n_medial = args.n_medial if args.n_medial is not None else (model.n_medial if model is not None
                                                                else DEFAULT_N_MEDIAL)
    if not (np.isfinite(pixel_mm) and pixel_mm > 0):
        raise CLIError(f"--pixel-mm {pixel_mm} must be a positive pixel size in mm")
    options = dict(n_medial=n_medial, pixel_mm=pixel_mm)
    if args.k_ext is not None:
        options["k_ext"] = args.k_ext
    if args.preset != "default" and args.method != "gradient":
        raise CLIError(f"--preset {args.preset} is a gradient-fit preset; add --method gradient or drop --preset")
    if args.method == "gradient":
        options["config"] = _preset(args.preset)
    t0 = time.perf_counter()
    with warnings.catch_warnings():  # the size check's warning is in info.warnings, printed once below
        warnings.filterwarnings("ignore", message=r"init mask is \d+ px long", category=UserWarning)
        mask, mesh, info = jm.segment(image, init, method=args.method, model=model, anterior=args.anterior,
                                      **options)
    elapsed = time.perf_counter() - t0
    side = info.orientation
    line = (f"jaxmesh segment: {info.method} fit in {elapsed:.2f} s ({info.seconds:.2f} s fitting), "
            f"area {int(mask.sum())} px, anterior {side.anterior} ({side.rule})")
    title = f"jaxmesh segment ({info.method}{', shape model' if model is not None else ''})"
    if reference is not None:
        s = summary(mask, reference, pixel_mm=pixel_mm)
        line += f", Dice {s['dice']:.3f}, HD95 {s['hd95_px']:.2f} px ({s['hd95_mm']:.2f} mm)"
        title += f": Dice {s['dice']:.3f}"
    out = Path(args.out)
    m = _write_outputs(out, image, mask, mesh, init=init, reference=reference, title=title,
                       pixel_mm=pixel_mm, anterior=side.anterior,
                       meta=dict(command="segment", method=info.method, image=Path(args.image).name,
                                 image_path=str(Path(args.image).resolve()), slice=args.slice, axis=args.axis,
                                 rot90=args.rot90,
                                 model=(Path(args.model).name if args.model else
                                        f"trained from {args.training_masks}" if args.training_masks else None),
                                 preset=args.preset if args.method == "gradient" else None, n_medial=n_medial,
                                 k_ext=args.k_ext, pixel_mm=pixel_mm, anterior=side.anterior,
                                 anterior_rule=side.rule, warnings=list(info.warnings),
                                 stages=[[st.name, int(st.steps), st.status] for st in info.stages]))
    for w in info.warnings:
        print(f"jaxmesh segment: warning: {w}", file=sys.stderr)
    line += (f"; CC area {m['area_mm2']:.1f} mm2, length {m['length_mm']:.1f} mm, mean thickness "
             f"{m['thickness_mean_mm']:.2f} mm")
    print(line + f"; wrote {out / 'mask.png'}, {out / 'mesh.json'}, {out / 'measures.json'}, {out / 'overlay.png'}")
    return 0


def _progress(done, total, label, width=30):
    bar = "#" * int(width * done / max(total, 1))
    print(f"\r[{bar:<{width}}] {done}/{total} {label}   ", end="" if done < total else "\n", file=sys.stderr,
          flush=True)


def _preset(name):
    """The gradient fit's configuration for ``--preset`` (:data:`jaxmesh.fitting.PRESETS`)."""
    from jaxmesh.fitting import preset_config

    return preset_config(name)


def _cmd_batch(args) -> int:
    from jaxmesh.fitting import fit_batch
    from jaxmesh.io import IMAGE_SUFFIXES, read_image, read_mask

    folder, masks = Path(args.images), Path(args.init_masks)
    for f in (folder, masks):
        if not f.is_dir():
            raise CLIError(f"{str(f)!r} is not a folder; pass a folder of images and one of init masks")
    images = sorted(p for p in folder.iterdir() if any(p.name.lower().endswith(s) for s in IMAGE_SUFFIXES))
    if not images:
        raise CLIError(f"no images in {str(folder)!r} (looked for {', '.join(IMAGE_SUFFIXES)})")
    pairs = []
    for p in images:
        m = masks / p.name
        if not m.exists():
            raise CLIError(f"no init mask {str(m)!r} for image {p.name!r}; masks are matched by file name")
        img = read_image(p)
        pairs.append((p.stem.split(".")[0], img, read_mask(m, shape=img.shape)))
    model = _segment_model(args)
    cfg = _preset(args.preset)
    n_medial = model.n_medial if model is not None else (args.n_medial or DEFAULT_N_MEDIAL)
    cfg = cfg.replace(n_medial=n_medial)
    t0 = time.perf_counter()
    results = fit_batch([a for _, a, _ in pairs], [b for _, _, b in pairs], model=model, progress=_progress,
                        config=cfg)
    elapsed = time.perf_counter() - t0
    out = Path(args.out)
    for (name, img, init), (mask, mesh) in zip(pairs, results):
        _write_outputs(out / name, img, mask, mesh, init=init, title=f"jaxmesh batch: {name}",
                       meta=dict(command="batch", method="gradient", image=name, preset=args.preset,
                                 n_medial=n_medial, model=(Path(args.model).name if args.model else
                                                           f"trained from {args.training_masks}"
                                                           if args.training_masks else None)))
    print(f"jaxmesh batch: fitted {len(pairs)} images in {elapsed:.2f} s ({len(pairs) / elapsed:.2f} per s, "
          f"including compilation); wrote {out}/<name>/{{mask.png,mesh.json,overlay.png}}")
    return 0


def _segment_model(args):
    """The shape model of ``segment``: loaded from --model, trained from --training-masks, or None."""
    from jaxmesh.shape import load_model, mask_files, train_from_masks

    if args.model:
        model = load_model(args.model)
        if args.n_medial is not None and args.n_medial != model.n_medial:
            raise CLIError(f"--n-medial {args.n_medial} does not match the model {args.model!r} (n_medial="
                           f"{model.n_medial}); leave --n-medial out or retrain with --n-medial {args.n_medial}")
        return model
    if args.training_masks:
        n = args.n_medial if args.n_medial is not None else DEFAULT_N_MEDIAL
        model = train_from_masks(mask_files(args.training_masks), n_medial=n)
        _report_skipped(model, "segment")
        return model
    return None


def _report_skipped(model, command):
    for name, reason in model.training.get("skipped", []):
        print(f"jaxmesh {command}: skipped training mask {name}: {reason}", file=sys.stderr)


def _cmd_train(args) -> int:
    from jaxmesh.shape import mask_files, train_from_masks

    out = Path(args.out)
    if out.is_dir():
        raise CLIError(f"--out {str(out)!r} is a folder; give the path of the model file to write")
    files = mask_files(args.masks)
    if any(f.resolve() == out.resolve() for f in files):
        raise CLIError(f"--out {str(out)!r} would overwrite a training mask; write the model elsewhere")
    if args.n_medial < 4:
        raise CLIError(f"--n-medial {args.n_medial} is too small; a shape model needs n_medial >= 4")
    t0 = time.perf_counter()
    model = train_from_masks(files, n_medial=args.n_medial, strict=args.strict)
    _report_skipped(model, "train")
    model.save(out)
    n_skip = len(model.training["skipped"])
    print(f"jaxmesh train: {model.training['n']} of {len(files)} masks meshed"
          + (f" ({n_skip} skipped, listed above)" if n_skip else "")
          + f" in {time.perf_counter() - t0:.2f} s; wrote {out}\n" + model.summary())
    return 0


def _cmd_demo(args) -> int:
    if not args.mni_slice:
        from jaxmesh.volume.demo import run_demo

        print(run_demo(Path(args.out)))
        return 0
    import jaxmesh as jm
    from jaxmesh import data
    from jaxmesh.metrics import summary
    from jaxmesh.transforms import transform_mask

    image, reference, meta = data.load_mni_slice(0)
    # a deliberately offset start: another slice's outline, shifted 9 px, rotated 6 degrees, 5% too small
    other = data.load_mni_slice(6)[1]
    init = transform_mask(other, angle=np.deg2rad(6.0), scale=0.95, translation=(-4.0, -8.0))
    t0 = time.perf_counter()
    mask, mesh, info = jm.segment(image, init)
    elapsed = time.perf_counter() - t0
    warm = jm.segment(image, init)[2].seconds  # the same fit again, now compiled
    s = summary(mask, reference)
    s0 = summary(init, reference)
    out = Path(args.out)
    _write_outputs(out, image, mask, mesh, init=init, reference=reference,
                   title=f"jaxmesh demo: CC on the MNI152 mid-sagittal slice, Dice {s0['dice']:.2f} -> {s['dice']:.3f}",
                   meta=dict(command="demo", source="MNI ICBM152 2009a, x = 0 mm"))
    print(f"jaxmesh demo: corpus callosum on the bundled MNI152 mid-sagittal slice: Dice {s0['dice']:.3f} (init) -> "
          f"{s['dice']:.3f}, HD95 {s['hd95_px']:.2f} px; first fit {elapsed:.2f} s with compilation, "
          f"{warm:.2f} s compiled; wrote {out / 'overlay.png'}, {out / 'mask.png'}, {out / 'mesh.json'}")
    return 0


def _cmd_bench(args) -> int:
    from jaxmesh.bench import main as bench_main

    return bench_main(args.rest)


MESH_JSON_META = """mesh.json written by `jaxmesh mesh` is the versioned jaxmesh mesh file (format "jaxmesh.mesh",
version 1; see jaxmesh.io) whose "meta" object records how it was made:
  "command": "jaxmesh mesh", "jaxmesh_version", "mask" (input path), "mask_shape" [rows, cols],
  "n_medial", "sampling", "start", "dice" (Dice of the mesh rasterized back vs the meshed mask),
  "medial_length_px", "repaired_boundary_nodes",
  "node_order": "medial 0..M-1, left M..2M-1, right 2M..3M-1, each along the medial axis;
                 left = n = (-t_col, t_row)", "coordinates": "(row, col) pixels"."""


def _cmd_mesh(args) -> int:
    import io
    import json

    import matplotlib.pyplot as plt
    import numpy as np

    import jaxmesh as jm
    from jaxmesh.io import atomic_write, mesh_to_dict, read_mask
    from jaxmesh.metrics import dice
    from jaxmesh.viz import plot_mesh

    out = Path(args.out)
    mask_path = Path(args.mask).resolve()
    targets = [out / "mesh.json", out / "overlay.png"]
    if any(t.resolve() == mask_path for t in targets):
        raise CLIError(f"--out {str(out)!r} would overwrite the input mask; choose another folder")
    start = args.start
    if start is not None and "," in start:
        try:
            start = tuple(float(v) for v in start.split(","))
        except ValueError:
            raise CLIError(f"--start {args.start!r} must be a rule name or ROW,COL") from None
    mask = read_mask(args.mask)
    mesh, info = jm.mesh_from_mask(mask, n_medial=args.n_medial, sampling=args.sampling,
                                   start=start if start is not None else "max_col", return_info=True)
    geom = info.geometry
    d = dice(jm.rasterize(mesh, mask.shape), geom.mask)
    meta = {
        "command": "jaxmesh mesh",
        "jaxmesh_version": jm.__version__,
        "mask": str(args.mask),
        "mask_shape": list(mask.shape),
        "n_medial": int(args.n_medial),
        "sampling": args.sampling,
        "start": args.start or "max_col",
        "dice": round(float(d), 6),
        "medial_length_px": round(geom.length, 4),
        "repaired_boundary_nodes": int(info.repaired),
        "node_order": "medial 0..M-1, left M..2M-1, right 2M..3M-1, each along the medial axis; "
                      "left = n = (-t_col, t_row)",
        "coordinates": "(row, col) pixels",
    }
    text = json.dumps(mesh_to_dict(mesh, meta), indent=1)
    fig, ax = plt.subplots(figsize=(7, 7 * mask.shape[0] / max(mask.shape[1], 1) + 0.6))
    ax.imshow(geom.mask, cmap="gray", vmin=0, vmax=1.6, interpolation="nearest")
    plot_mesh(ax, mesh, lw=0.6)
    m0 = np.asarray(mesh.x)[int(mesh.medial[0])]
    ax.plot(m0[1], m0[0], "*", color="orange", ms=9, label="medial[0]")
    ax.legend(loc="lower left", fontsize=6, framealpha=0.9)
    ax.set_xlim(-0.5, mask.shape[1] - 0.5)
    ax.set_ylim(mask.shape[0] - 0.5, -0.5)
    ax.set_title(f"{Path(args.mask).name}: n_medial={args.n_medial}, {args.sampling}, Dice {d:.3f}", fontsize=9)
    buf = io.BytesIO()  # render first, so that either both files are written or neither
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    with atomic_write(out / "mesh.json", "w") as fh:
        fh.write(text)
    with atomic_write(out / "overlay.png", "wb") as fh:
        fh.write(buf.getvalue())
    print(f"jaxmesh mesh: {3 * args.n_medial} nodes, {int(mesh.n_springs)} springs, medial axis "
          f"{geom.length:.1f} px, round-trip Dice {d:.3f}; wrote {out / 'mesh.json'} and {out / 'overlay.png'}")
_DEFORM_OPS = {
    # name: (function name, required keys, optional keys)
    "bulge": ("bulge", ("radius", "amplitude"), ()),
    "stretch": ("stretch", ("radius", "amplitude", "direction"), ()),
    "local_scale": ("local_scale", ("radius", "amplitude"), ()),
    "bend": ("bend", ("radius", "amplitude"), ()),
    "taper": ("taper", ("radius", "amplitude"), ("direction",)),
    "scale": ("scale", ("factor",), ()),
}


def _parse_op(text: str):
    """``"bulge center=128,128 radius=40 amplitude=1.5"`` -> ("bulge", {key: value}); ``at=F`` places C on the axis."""
    words = text.replace(";", " ").split()
    if not words:
        raise CLIError("empty --op; write e.g. --op 'bulge at=0.5 radius=40 amplitude=1.5'")
    name = words[0].replace("-", "_")
    if name not in _DEFORM_OPS:
        raise CLIError(f"unknown operator {words[0]!r} in --op; choose one of {', '.join(_DEFORM_OPS)}")
    _, required, optional = _DEFORM_OPS[name]
    allowed = set(required) | set(optional) | ({"center", "at"} if name != "scale" else set())
    params = {}
    for w in words[1:]:
        key, sep, val = w.partition("=")
        if not sep or key not in allowed:
            raise CLIError(f"--op {name}: bad parameter {w!r}; use key=value with keys {', '.join(sorted(allowed))}")
        try:
            nums = [float(v) for v in val.split(",")]
        except ValueError:
            raise CLIError(f"--op {name}: {key}={val!r} is not a number (vectors are row,col)") from None
        want = 2 if key in ("center", "direction") else 1
        if len(nums) != want:
            raise CLIError(f"--op {name}: {key} takes {want} number{'s' if want > 1 else ''}, got {val!r}")
        params[key] = nums if want == 2 else nums[0]
    missing = [k for k in required if k not in params]
    if name != "scale" and not ({"center", "at"} & set(params)):
        missing.insert(0, "center (or at)")
    if "center" in params and "at" in params:
        raise CLIError(f"--op {name}: give center=row,col or at=FRACTION, not both")
    if missing:
        raise CLIError(f"--op {name}: missing {', '.join(missing)}")
    return name, params


def _cmd_deform(args) -> int:

    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Circle

    import jaxmesh as jm
    from jaxmesh.viz import plot_mesh, save_figure

    ops = [_parse_op(t) for t in (args.op or [])]
    if not ops:
        raise CLIError("no --op given; e.g. --op 'bulge at=0.5 radius=40 amplitude=1.5'")
    if args.mesh:
        mesh = jm.load_mesh(args.mesh)
        source = str(args.mesh)
    elif args.template == "ribbon":
        mesh = jm.ribbon(n_medial=args.n_medial, length=args.length, width=args.width)
        source = "the template ribbon"
    else:
        mesh = jm.templates.arch(n_medial=args.n_medial, length=args.length, width=args.width)
        source = "the template arch"
    if args.steps < 1:
        raise CLIError(f"--steps {args.steps} must be a positive int")
    out = Path(args.out)
    t0 = time.perf_counter()
    start, current, target, regions, applied = mesh, mesh, mesh, [], []
    for name, params in ops:
        kw = dict(params)
        geometry = target if args.compose else current
        if "at" in kw:
            kw["center"] = np.asarray(jm.operators.medial_point(geometry, kw.pop("at")))
        fn = getattr(jm, _DEFORM_OPS[name][0])
        if args.compose:
            # every operator on the initial geometry, one actuation at the end
            target = fn(dataclasses.replace(target, x=start.x), **kw)
        else:
            current = jm.actuate(current, fn(current, **kw), dt=args.dt, steps=args.steps, kv=args.kv, ramp=args.ramp)
        if "center" in kw:
            regions.append((np.asarray(kw["center"], float), float(kw["radius"])))
        applied.append(name + " " + " ".join(f"{k}={v}" for k, v in params.items()))
    if args.compose:
        current = jm.actuate(start, target, dt=args.dt, steps=args.steps, kv=args.kv, ramp=args.ramp)
    speed = float(np.max(np.linalg.norm(np.asarray(current.v), axis=1)))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_mesh(ax, start, by_kind=False, color="0.8", nodes=False, lw=0.7, outline=True)
    plot_mesh(ax, current, lw=0.8, nodes=False, outline=True, legend=True)
    for c, r in regions:
        ax.add_patch(Circle((c[1], c[0]), r, fill=False, ls="--", color="tab:orange"))
    ax.autoscale_view()
    ax.set_title(("then ".join(a + "\n" for a in applied)).strip() + f"\n({source}; grey: before)", fontsize=8)
    jm.save_mesh(out / "mesh.json", current, meta=dict(command="jaxmesh deform", source=source, ops=applied,
                                                          compose=bool(args.compose)))
    save_figure(fig, out / "deform.png")
    print(f"jaxmesh deform: applied {len(applied)} operator(s) to {source} in {time.perf_counter() - t0:.2f} s "
          f"(largest node speed at the end {speed:.2g} px/time); wrote {out / 'mesh.json'} and {out / 'deform.png'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxmesh", description="Physics-based medial deformable models in JAX.",
        epilog="Compiled programs are kept in a persistent cache ($JAXMESH_CACHE_DIR, default "
               "~/.cache/jaxmesh/xla), so a second run starts in seconds; --no-cache (anywhere on the command "
               "line) or JAXMESH_CACHE_DIR=off turns it off.")
    p.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="the whole job on the bundled T1 volume: plane, slice, automatic init, CC fit",
                       description="From the bundled real T1 volume (ITK examples) to OUT/SUBJECT/{midsagittal.nii.gz, "
                                   "cc_mask.nii.gz, mesh.json, measures.json, qc.png}; prints the plane, the CC area "
                                   "and thickness, the Dice against the bundled reference and the time.")
    d.add_argument("--out", default="jaxmesh-demo", help="output folder (default: ./jaxmesh-demo)")
    d.add_argument("--mni-slice", action="store_true",
                   help="the earlier 2-D demo instead: the bundled MNI152 slice from an offset init mask")
    d.set_defaults(func=_cmd_demo)

    sg = sub.add_parser("segment", help="segment an image from a rough initial mask",
                        description="Fit a medial spring-mass mesh to IMG starting from INIT-MASK. Writes "
                                    "DIR/mask.png (0/255, the image's shape), DIR/mesh.json and DIR/overlay.png.")
    sg.add_argument("--image", required=True, help="PNG/TIFF/JPEG (8/16-bit), .npy, or NIfTI (.nii/.nii.gz)")
    sg.add_argument("--init-mask", required=True, help="rough initial mask of the object (same shape as the image)")
    sg.add_argument("--out", required=True, help="output folder (created if missing)")
    sg.add_argument("--reference", help="reference mask: also print Dice and HD95")
    sg.add_argument("--method", default="dynamic", choices=["dynamic", "gradient"],
                    help="dynamic: the paper's physics (default); gradient: autodiff of the boundary energy (optax)")
    sg.add_argument("--n-medial", type=int, default=None,
                    help=f"medial nodes (default {DEFAULT_N_MEDIAL}, or the model's with --model)")
    src = sg.add_mutually_exclusive_group()
    src.add_argument("--model", help="shape model file written by 'jaxmesh train': the fit follows the paper's "
                                     "model-driven schedule (pose, projection onto the regional PCA, relaxation)")
    src.add_argument("--training-masks", metavar="DIR",
                     help="train a shape model on the fly from the masks in DIR (as 'jaxmesh train') and use it")
    sg.add_argument("--preset", default="default", choices=tuple(PRESETS),
                    help="gradient fit schedule: default, fast (jm.GradientConfig.fast()), or operators "
                         "(adds a stage fitting the operator amplitudes)")
    sg.add_argument("--k-ext", type=float, default=None, help="image force strength (default: jm.DynamicConfig)")
    sg.add_argument("--pixel-mm", type=float, default=None,
                    help="pixel size in mm (default: a NIfTI's own, else 1): the fit's smoothing and search lengths "
                         "are in mm (DynamicConfig.pixel_mm); the measures (measures.json) and HD95 are also in mm")
    sg.add_argument("--anterior", choices=["right", "left"], default=None,
                    help="the side of the image the anterior end (the genu) is on; default: inferred from the "
                         "init mask's shape and printed (a left slice is fitted mirrored, then mirrored back)")
    sg.add_argument("--slice", type=int, default=None, help="for volumes: slice index along --axis (default: middle)")
    sg.add_argument("--axis", type=int, default=0, help="for volumes: slicing axis (default 0, sagittal in RAS)")
    sg.add_argument("--rot90", type=int, default=1, help="for volumes: quarter turns applied to the slice (default 1)")
    sg.set_defaults(func=_cmd_segment)

    t = sub.add_parser(
        "train", help="fit a hierarchical regional PCA shape model to a folder of masks; write one model file",
        description="Mesh every mask in DIR (as 'jaxmesh mesh') and fit the hierarchical regional PCA of the "
                    "spring rest lengths (paper sec. 3.4). Writes exactly one file, the versioned model (.npz "
                    "format, whatever its name), at MODEL; 'jaxmesh segment --model MODEL' reads it. A mask that "
                    "cannot be read or meshed is reported by file name and skipped, and the others go on "
                    "(--strict stops instead); at least 2 must mesh.")
    t.add_argument("--masks", required=True, metavar="DIR", help="folder of training masks (nonzero = object)")
    t.add_argument("--out", required=True, metavar="MODEL", help="model file to write")
    t.add_argument("--n-medial", type=int, default=DEFAULT_N_MEDIAL, help=f"medial nodes (default {DEFAULT_N_MEDIAL})")
    t.add_argument("--strict", action="store_true", help="stop at the first bad mask instead of skipping it")
    t.set_defaults(func=_cmd_train)

    bt = sub.add_parser("batch", help="gradient fits of a folder of images (one compiled program for all)",
                        description="Fit every image in --images from the init mask of the same file name in "
                                    "--init-masks (gradient method); writes OUT/<name>/mask.png, mesh.json, "
                                    "overlay.png. Images of different sizes are grouped into size buckets (32, 48, "
                                    "64, 96, 128, 192, 256, ... px), one compiled program per bucket.")
    bt.add_argument("--images", required=True, help="folder of images")
    bt.add_argument("--init-masks", required=True, help="folder of init masks, matched by file name")
    bt.add_argument("--out", required=True, help="output folder")
    bt.add_argument("--model", help="shape model file from `jaxmesh train`")
    bt.add_argument("--training-masks", help="folder of reference masks: train a shape model on the fly")
    bt.add_argument("--preset", default="default", choices=tuple(PRESETS),
                    help="gradient fit schedule: default, fast, or operators (see segment --help)")
    bt.add_argument("--n-medial", type=int, default=None,
                    help=f"medial nodes of the init meshes (default {DEFAULT_N_MEDIAL}, or the model's with "
                         "--model / --training-masks)")
    bt.set_defaults(func=_cmd_batch)

    from jaxmesh.cohort.command import add_cc_parser

    add_cc_parser(sub, presets=tuple(PRESETS))

    b = sub.add_parser("bench", help="dynamics speed/accuracy benchmark (tables to results/bench)", add_help=False)
    b.set_defaults(func=_cmd_bench)
    m = sub.add_parser(
        "mesh", help="build a medial mesh from a segmented mask; write mesh.json and overlay.png",
        description="Build a medial spring-mass mesh from a segmented mask (paper sec. 4) and write "
                    "DIR/mesh.json and DIR/overlay.png.", epilog=MESH_JSON_META,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    m.add_argument("--mask", required=True, help="mask file: PNG/TIFF/JPEG (nonzero = object) or .npy")
    m.add_argument("--n-medial", type=int, default=DEFAULT_N_MEDIAL, help=f"medial nodes (default {DEFAULT_N_MEDIAL})")
    m.add_argument("--out", required=True, help="output folder (created if needed)")
    m.add_argument("--sampling", default="uniform", choices=["uniform", "curvature", "critical", "douglas_peucker"],
                   help="medial sampling method (default uniform)")
    m.add_argument("--start", default=None,
                   help="which tip is medial[0]: max_col (default), min_col, max_row, min_row, or ROW,COL")
    m.set_defaults(func=_cmd_mesh)

    f = sub.add_parser(
        "deform",
        help="apply deformation operators (eq. 5-10, scale) to a template or mesh.json; write mesh.json and a figure",
        description="Apply rest-length operators to a mesh and actuate it to equilibrium (paper sec. 3.2). "
        "Each --op is 'NAME key=value ...' with NAME one of " + ", ".join(_DEFORM_OPS) + "; vectors are "
        "row,col pixels; at=F puts the centre at arclength fraction F of the medial axis. Example: "
        "jaxmesh deform --op 'taper at=0.5 radius=110 amplitude=1.6' --op 'bulge at=0.75 radius=40 "
        "amplitude=1.8' --out deformed",
    )
    src = f.add_mutually_exclusive_group()
    src.add_argument("--mesh", help="input mesh.json (default: a template)")
    src.add_argument("--template", choices=["ribbon", "arch"], default="ribbon",
                     help="template when no --mesh is given (default: ribbon, centred at (128, 128))")
    f.add_argument("--n-medial", type=int, default=21, help="template medial nodes (default 21)")
    f.add_argument("--length", type=float, default=200.0, help="template medial length, px (default 200)")
    f.add_argument("--width", type=float, default=40.0, help="template width, px (default 40)")
    f.add_argument("--op", action="append", metavar="'NAME key=value ...'",
                   help="an operator, e.g. 'bulge center=128,128 radius=40 amplitude=1.5'; repeat to chain")
    f.add_argument("--compose", action="store_true",
                   help="compose all operators on the initial geometry and actuate once (default: actuate "
                        "after each, the next acting on the previous equilibrium)")
    f.add_argument("--steps", type=int, default=4000, help="simulation steps per actuation (default 4000)")
    f.add_argument("--dt", type=float, default=0.05, help="time step (default 0.05)")
    f.add_argument("--kv", type=float, default=0.5, help="viscous drag (default 0.5)")
    f.add_argument("--ramp", type=float, default=20.0, help="rest-length ramp duration, time units (default 20)")
    f.add_argument("--out", required=True, help="output folder for mesh.json and deform.png")
    f.set_defaults(func=_cmd_deform)

    from jaxmesh.morphometry.command import add_parsers  # jaxmesh measure, jaxmesh report

    add_parsers(sub)

    from jaxmesh.studio.command import add_parser as add_studio_parser

    add_studio_parser(sub)
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    use_cache = "--no-cache" not in argv  # anywhere on the line: jaxmesh segment ... --no-cache
    argv = [a for a in argv if a != "--no-cache"]
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if use_cache:
        from jaxmesh.cache import enable_compilation_cache

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            enable_compilation_cache()
        for w in caught:
            print(f"jaxmesh: warning: {w.message}", file=sys.stderr)
    else:
        os.environ["JAXMESH_CACHE_DIR"] = "off"  # for the processes this one starts too (cohort workers)
    if args.command != "bench" and rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    args.rest = rest
    try:
        return int(args.func(args) or 0)
    except CLIError as e:
        print(f"jaxmesh {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, OSError, FloatingPointError) as e:  # FloatingPointError: jm.NonFiniteError
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"jaxmesh {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
