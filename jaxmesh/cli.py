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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxmesh", description="Physics-based medial deformable models in JAX.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="run the main job on the embedded default data and write a figure")
    d.add_argument("--out", default="jaxmesh-demo", help="output folder (default: ./jaxmesh-demo)")
    d.set_defaults(func=_cmd_demo)

    b = sub.add_parser("bench", help="dynamics speed/accuracy benchmark (tables to results/bench)", add_help=False)
    b.set_defaults(func=_cmd_bench)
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
