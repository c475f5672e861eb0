"""The ``jaxmesh`` command (``python -m jaxmesh`` is the same).

Each subcommand is a ``_cmd_<name>(args)`` function registered in :func:`build_parser`.
Errors in user input are reported as one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["build_parser", "main"]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _cmd_demo(args) -> int:
    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    import numpy as np

    import jaxmesh as jm
    from jaxmesh.viz import plot_mesh, save_figure

    out = Path(args.out)
    t0 = time.perf_counter()
    mesh = jm.ribbon(n_medial=21, length=200.0, width=40.0, center=(128.0, 128.0))
    tip = int(mesh.medial[-1])
    start = np.asarray(mesh.x[tip])
    pts = np.stack([start, start + np.array([-60.0, 0.0]), start + np.array([-60.0, -20.0])])
    drag = jm.user_force(tip, pts, times=[0.0, 15.0, 25.0], stiffness=2.0)
    final, info = jm.simulate(mesh, dt=0.05, steps=800, kv=0.5, forces=(drag,), record_every=20,
                              return_info=True)
    elapsed = time.perf_counter() - t0
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_mesh(ax, mesh, by_kind=False, color="0.7", nodes=False)
    plot_mesh(ax, final, legend=True)
    traj = np.asarray(info.trajectory[:, tip])
    ax.plot(traj[:, 1], traj[:, 0], "k:", lw=1, label="dragged node")
    ax.plot(pts[:, 1], pts[:, 0], "x-", color="orange", lw=1, label="mouse")
    ax.set_title("jaxmesh demo: dragging a ribbon by its tip (user force)")
    save_figure(fig, out / "demo.png")
    moved = float(jnp.linalg.norm(final.x[tip] - mesh.x[tip]))
    print(f"jaxmesh demo: tip moved {moved:.1f} px in {elapsed:.2f} s (status {jm.Status(int(info.status)).name}); "
          f"wrote {out / 'demo.png'}")
    return 0


def _cmd_bench(args) -> int:
    from jaxmesh.bench import main as bench_main

    return bench_main(args.rest)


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
    import dataclasses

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
        mesh = jm.arch(n_medial=args.n_medial, length=args.length, width=args.width)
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
            kw["center"] = np.asarray(jm.medial_point(geometry, kw.pop("at")))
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
    p = argparse.ArgumentParser(prog="jaxmesh", description="Physics-based medial deformable models in JAX.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="run the main job on the embedded default data and write a figure")
    d.add_argument("--out", default="jaxmesh-demo", help="output folder (default: ./jaxmesh-demo)")
    d.set_defaults(func=_cmd_demo)

    b = sub.add_parser("bench", help="dynamics speed/accuracy benchmark (tables to results/bench)", add_help=False)
    b.set_defaults(func=_cmd_bench)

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
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if args.command != "bench" and rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    args.rest = rest
    try:
        return int(args.func(args) or 0)
    except CLIError as e:
        print(f"jaxmesh {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, OSError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"jaxmesh {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
