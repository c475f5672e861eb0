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


MESH_JSON_META = """mesh.json written by `jaxmesh mesh` is the versioned jaxmesh mesh file (format "jaxmesh.mesh",
version 1; see jaxmesh.io) whose "meta" object records how it was made:
  "command": "jaxmesh mesh", "jaxmesh_version", "mask" (input path), "mask_shape" [rows, cols],
  "n_medial", "sampling", "start", "dice" (Dice of the mesh rasterized back vs the meshed mask),
  "medial_length_px", "repaired_boundary_nodes",
  "node_order": "medial 0..M-1, left M..2M-1, right 2M..3M-1, each along the medial axis;
                 left = n = (-t_col, t_row)", "coordinates": "(row, col) pixels"."""


def _read_mask(path):
    """A 2D mask from .npy or an image file (PNG/TIFF/JPEG); RGB(A) only if all colour channels are equal."""
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise CLIError(f"mask file {str(path)!r} does not exist; check the path")
    if path.suffix.lower() == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as e:
            raise CLIError(f"cannot read {str(path)!r} as a numpy array ({e})") from e
    else:
        import cv2

        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise CLIError(f"cannot read {str(path)!r} as an image; pass a PNG, TIFF, JPEG or .npy mask")
        if arr.ndim == 3:
            color = arr[..., :3]
            if not (np.all(color == color[..., :1])):
                raise CLIError(f"mask {str(path)!r} is a colour image; pass a single-channel (grayscale) mask")
            arr = color[..., 0]
    if arr.ndim != 2:
        raise CLIError(f"mask {str(path)!r} has shape {arr.shape}; pass a 2D mask")
    return arr


def _cmd_mesh(args) -> int:
    import io
    import json

    import matplotlib.pyplot as plt
    import numpy as np

    import jaxmesh as jm
    from jaxmesh.io import atomic_write, mesh_to_dict
    from jaxmesh.meshing import dice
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
    mask = _read_mask(args.mask)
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
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxmesh", description="Physics-based medial deformable models in JAX.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="run the main job on the embedded default data and write a figure")
    d.add_argument("--out", default="jaxmesh-demo", help="output folder (default: ./jaxmesh-demo)")
    d.set_defaults(func=_cmd_demo)

    m = sub.add_parser(
        "mesh", help="build a medial mesh from a segmented mask; write mesh.json and overlay.png",
        description="Build a medial spring-mass mesh from a segmented mask (paper sec. 4) and write "
                    "DIR/mesh.json and DIR/overlay.png.", epilog=MESH_JSON_META,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    m.add_argument("--mask", required=True, help="mask file: PNG/TIFF/JPEG (nonzero = object) or .npy")
    m.add_argument("--n-medial", type=int, default=30, help="number of medial nodes (default 30)")
    m.add_argument("--out", required=True, help="output folder (created if needed)")
    m.add_argument("--sampling", default="uniform", choices=["uniform", "curvature", "critical", "douglas_peucker"],
                   help="medial sampling method (default uniform)")
    m.add_argument("--start", default=None,
                   help="which tip is medial[0]: max_col (default), min_col, max_row, min_row, or ROW,COL")
    m.set_defaults(func=_cmd_mesh)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
