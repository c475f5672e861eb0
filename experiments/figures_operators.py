"""Figures of the deformation operators (paper Figs. 5 and 8), bending curvature, the safe amplitude
range, and affine transforms through forces (paper Figs. 10 and 11).

Usage::

    python experiments/figures_operators.py [--out results/operators] [--quick]

Writes ``fig8_operators.png`` (paper Fig. 8 a-g), ``fig8_more_operators.png`` (stretch, local and
global scale, bend with K and 1/K), ``bend_curvature.png``, ``fig5_coefficient_map.png``,
``fig10_force_fields.png``, ``fig11_affine.png`` and ``safe_range.md`` / ``safe_range.json``.
``--quick`` uses a coarser mesh, fewer steps and fewer amplitudes (for the tests).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import warnings
from pathlib import Path

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle

import jaxmesh as jm
from jaxmesh.io import atomic_write
from jaxmesh.operators import eq5_factor
from jaxmesh.viz import plot_mesh, save_figure

CENTER = (128.0, 128.0)


def base_mesh(quick: bool):
    """The synthetic object of paper Fig. 8a: a straight ribbon, 200 x 40 px."""
    return jm.ribbon(n_medial=11 if quick else 21, length=200.0, width=40.0, center=CENTER)


def settle(mesh, target, quick):
    return jm.actuate(mesh, target, steps=1500 if quick else 4000, ramp=20.0, tol=None if quick else 1e-3)


def limits(meshes, regions=(), pad=12.0):
    """Common (col, row) view limits covering every mesh and region."""
    pts = np.concatenate([np.asarray(m.x) for m in meshes]
                         + [np.asarray(c)[None] + r * np.array([[1, 1], [-1, -1]]) for c, r in regions])
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    return (lo[1], hi[1]), (hi[0], lo[0])


def draw(ax, before, after, title, regions=(), view=None):
    plot_mesh(ax, before, by_kind=False, color="0.82", nodes=False, lw=0.8)
    plot_mesh(ax, after, lw=0.8, nodes=False)
    poly = np.asarray(after.boundary_polygon())
    poly = np.vstack([poly, poly[:1]])
    ax.plot(poly[:, 1], poly[:, 0], "k-", lw=1.4)
    if after is not before:
        ghost = np.asarray(before.boundary_polygon())
        ghost = np.vstack([ghost, ghost[:1]])
        ax.plot(ghost[:, 1], ghost[:, 0], "--", color="0.45", lw=0.8)
    for c, r in regions:
        ax.add_patch(Circle((c[1], c[0]), r, fill=False, ls="--", lw=1.0, color="tab:orange"))
        ax.plot(c[1], c[0], "+", color="tab:orange", ms=8)
    ax.set_title(title, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_aspect("equal")
    xl, yl = view if view is not None else limits([before, after], regions)
    ax.set_xlim(*xl)
    ax.set_ylim(*yl)


def fig8(out: Path, quick: bool):
    """Paper Fig. 8 a-g on the synthetic object; f and g apply each operator to the previous equilibrium."""
    mesh = base_mesh(quick)
    c0 = np.asarray(jm.operators.medial_point(mesh, 0.5))
    c1 = np.asarray(jm.operators.medial_point(mesh, 0.8))
    panels = [("(a) initial synthetic object", mesh, [])]
    b = settle(mesh, jm.bulge(mesh, center=c0, radius=50.0, amplitude=2.0), quick)
    panels.append(("(b) bulge: K=2, R=50 at the middle", b, [(c0, 50.0)]))
    c = settle(mesh, jm.bend(mesh, center=c0, radius=45.0, amplitude=1.3), quick)
    panels.append(("(c) bend: K=1.3, R=45 at the middle", c, [(c0, 45.0)]))
    d = settle(mesh, jm.bend(mesh, center=c1, radius=40.0, amplitude=1 / 1.4), quick)
    panels.append(("(d) bend at another location: K=1/1.4, R=40", d, [(c1, 40.0)]))
    e = settle(mesh, jm.taper(mesh, center=c0, radius=110.0, amplitude=1.6), quick)
    panels.append(("(e) taper: K=1.6, R=110, D = medial tangent", e, [(c0, 110.0)]))
    cf = np.asarray(jm.operators.medial_point(e, 0.75))
    f = settle(e, jm.bulge(e, center=cf, radius=40.0, amplitude=1.8), quick)
    panels.append(("(f) taper, then bulge K=1.8, R=40", f, [(cf, 40.0)]))
    cg = np.asarray(jm.operators.medial_point(f, 0.3))
    g = settle(f, jm.bend(f, center=cg, radius=45.0, amplitude=1.35), quick)
    panels.append(("(g) taper, bulge, then bend K=1.35, R=45", g, [(cg, 45.0)]))
    view = limits([p[1] for p in panels], [r for p in panels for r in p[2] if r[1] < 100])
    fig, axes = plt.subplots(4, 2, figsize=(9, 8.5))
    for ax, (title, after, regions) in zip(axes.flat, panels):
        draw(ax, mesh, after, title, regions, view)
    ax = axes.flat[-1]
    ax.axis("off")
    ax.text(0.0, 0.9, "grey (dashed outline): initial mesh\ncoloured: equilibrium after actuation\n"
            "(rest lengths ramped over t = 0..20,\n eq. 4, dt = 0.05, kv = 0.5)\n"
            "dashed: deformation region (C, R)\n\nf, g: each operator acts on the\nprevious equilibrium",
            va="top", fontsize=8, transform=ax.transAxes)
    fig.suptitle("Paper Fig. 8: localized operator-based deformations (jm.bulge, jm.bend, jm.taper)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out / "fig8_operators.png", dpi=100), dict(bend=c, bend_other=d)


def fig8_more(out: Path, quick: bool):
    mesh = base_mesh(quick)
    c0 = np.asarray(jm.operators.medial_point(mesh, 0.5))
    c1 = np.asarray(jm.operators.medial_point(mesh, 0.75))
    cases = [
        ("stretch along the axis: K=1.8, R=60, D=(0, 1)",
         jm.stretch(mesh, center=c0, radius=60.0, amplitude=1.8, direction=(0.0, 1.0)), [(c0, 60.0)]),
        ("stretch across the axis: K=1.8, R=60, D=(1, 0)",
         jm.stretch(mesh, center=c0, radius=60.0, amplitude=1.8, direction=(1.0, 0.0)), [(c0, 60.0)]),
        ("local scale (eq. 6): K=1.8, R=50", jm.local_scale(mesh, center=c1, radius=50.0, amplitude=1.8),
         [(c1, 50.0)]),
        ("global scale (sec. 3.3): S=0.7", jm.scale(mesh, factor=0.7), []),
        ("bend K=1.5 (left side lengthened)", jm.bend(mesh, center=c0, radius=50.0, amplitude=1.5), [(c0, 50.0)]),
        ("bend K=1/1.5: the mirror image", jm.bend(mesh, center=c0, radius=50.0, amplitude=1 / 1.5), [(c0, 50.0)]),
    ]
    results = [(title, settle(mesh, target, quick), regions) for title, target, regions in cases]

    def axis_length(m):
        med = np.asarray(m.x[m.medial])
        return float(np.linalg.norm(np.diff(med, axis=0), axis=1).sum())

    def mid_width(m):
        k = m.layout.n_medial // 2
        return float(np.linalg.norm(np.asarray(m.x[m.left[k]]) - np.asarray(m.x[m.right[k]])))

    results[0] = (results[0][0] + f"\naxis length {axis_length(mesh):.0f} -> {axis_length(results[0][1]):.0f} px",
                  *results[0][1:])
    results[1] = (results[1][0] + f"\nwidth at C {mid_width(mesh):.0f} -> {mid_width(results[1][1]):.0f} px",
                  *results[1][1:])
    view = limits([mesh] + [r[1] for r in results], [g for r in results for g in r[2]])
    fig, axes = plt.subplots(3, 2, figsize=(9, 7))
    for ax, (title, eq, regions) in zip(axes.flat, results):
        draw(ax, mesh, eq, title, regions, view)
    fig.suptitle("More operators: jm.stretch, jm.local_scale, jm.scale, jm.bend", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out / "fig8_more_operators.png", dpi=100)


def medial_curvature(mesh):
    """Arclength s (px) at the interior medial nodes and the signed curvature there (1/px, CCW > 0)."""
    med = np.asarray(mesh.x[mesh.medial], np.float64)
    t = np.diff(med, axis=0)
    seg = np.linalg.norm(t, axis=1)
    turn = np.arctan2(t[:-1, 0] * t[1:, 1] - t[:-1, 1] * t[1:, 0], np.sum(t[:-1] * t[1:], axis=1))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return s[1:-1], turn / (0.5 * (seg[:-1] + seg[1:]))


def bend_curvature(out: Path, quick: bool):
    mesh = base_mesh(quick)
    c0 = np.asarray(jm.operators.medial_point(mesh, 0.5))
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.6), gridspec_kw=dict(width_ratios=[1.3, 1]))
    rows = []
    s0, k0 = medial_curvature(mesh)
    ax1.plot(s0, k0 * 1e3, "k:", label="initial (straight)")
    for k, color in [(1.2, "tab:blue"), (1.5, "tab:green"), (1 / 1.5, "tab:red")]:
        eq = settle(mesh, jm.bend(mesh, center=c0, radius=50.0, amplitude=k), quick)
        s, kap = medial_curvature(eq)
        total = float(np.sum(kap * np.gradient(s)))
        rows.append((k, total))
        ax1.plot(s, kap * 1e3, "o-", ms=3, color=color, label=f"K={k:.3g}: total turn {np.degrees(total):.0f} deg")
        med = np.asarray(eq.x[eq.medial])
        ax0.plot(med[:, 1], med[:, 0], "-", color=color, lw=2, label=f"medial axis, K={k:.3g}")
        poly = np.asarray(eq.boundary_polygon())
        poly = np.vstack([poly, poly[:1]])
        ax0.plot(poly[:, 1], poly[:, 0], "-", color=color, lw=0.7)
    plot_mesh(ax0, mesh, by_kind=False, color="0.8", nodes=False, lw=0.6)
    ax0.add_patch(Circle((c0[1], c0[0]), 50.0, fill=False, ls="--", color="tab:orange"))
    ax0.set_title("bend (eq. 7-8) at the middle, R=50: medial axes and outlines", fontsize=9)
    ax0.legend(fontsize=7, loc="lower center", frameon=False)
    ax0.set_aspect("equal")
    ax0.set_ylim(265, 30)
    s_c = float(np.interp(0.5, [0, 1], [0, s0[-1] + s0[0]]))
    ax1.axvspan(s_c - 50, s_c + 50, color="tab:orange", alpha=0.12, label="|x - C| <= R (axis)")
    ax1.axhline(0, color="0.5", lw=0.5)
    ax1.set_xlabel("arclength along the medial axis, px")
    ax1.set_ylabel("signed curvature, 1e-3 / px (CCW > 0)")
    ax1.set_title("curvature change: K > 1 turns clockwise (toward the shortened\nright side), 1/K mirrors it",
                  fontsize=9)
    ax1.legend(fontsize=6, frameon=True, framealpha=0.9, loc="lower left")
    fig.tight_layout()
    return save_figure(fig, out / "bend_curvature.png", dpi=100), rows


def fig5(out: Path):
    radius, k = 1.0, 2.0
    theta = np.linspace(0.0, np.pi / 2, 181)
    d = np.linspace(0.0, 1.2 * radius, 241)
    tt, dd = np.meshgrid(theta, d)
    coef = np.asarray(eq5_factor(dd, tt, radius, k))
    fig, ax = plt.subplots(figsize=(6, 4.2))
    im = ax.imshow(coef, cmap="gray", vmin=1.0, vmax=k, origin="lower", aspect="auto",
                   extent=(0, 90, 0, 1.2 * radius))
    ax.axhline(radius, color="tab:orange", ls="--", lw=1)
    ax.text(2, radius + 0.03, "d = R: (1 - d/R) clamps at 0 beyond", color="tab:orange", fontsize=7)
    ax.set_xlabel("theta, degrees (angle between the spring and L, or D)")
    ax.set_ylabel("d / R (spring midpoint to C)")
    cb = fig.colorbar(im, ax=ax)
    cb.set_label("coefficient multiplying r_old")
    ax.set_title(f"Paper Fig. 5: coefficient of eq. 5 (K = {k:g}; white = K, black = 1)", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, out / "fig5_coefficient_map.png", dpi=100)


def cc_like(quick: bool):
    """A corpus-callosum-like arch (genu on the right, splenium on the left, thicker splenium)."""
    return jm.templates.arch(n_medial=11 if quick else 17, length=220.0, width=34.0, bend=2.2, angle=np.pi,
                   center=(120.0, 130.0))


def fig10(out: Path, quick: bool):
    mesh = cc_like(quick)
    x = mesh.x.T
    c = np.asarray(jm.forces.center_of_mass(x, mesh.mass))[:, 0]
    rot = jm.RotationForce(0.02)(x, np.zeros_like(x), 0.0, mesh)
    tr = jm.TranslationForce(np.array([0.0, 1.2]))(x, np.zeros_like(x), 0.0, mesh)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, f, title in [(axes[0], rot, "(a) rotation forces: normal to the line to the centre of mass,\n"
                                         "one sense (here counterclockwise)"),
                         (axes[1], tr, "(b) translation forces: along the desired translation")]:
        plot_mesh(ax, mesh, by_kind=False, color="0.7", nodes=True, lw=0.6)
        f = np.asarray(f)
        xn = np.asarray(x)
        ax.quiver(xn[1], xn[0], f[1], -f[0], color="tab:red", angles="xy", scale_units="xy", scale=0.12,
                  width=0.004)
        ax.add_patch(Circle((c[1], c[0]), 6.0, color="0.75", zorder=5))
        tips = np.concatenate([xn.T, (xn + f / 0.12).T])
        lo, hi = tips.min(0) - 8.0, tips.max(0) + 8.0
        ax.set_xlim(lo[1], hi[1])
        ax.set_ylim(hi[0], lo[0])
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Paper Fig. 10: external forces for affine transforms (jm.RotationForce, jm.TranslationForce)",
                 fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out / "fig10_force_fields.png", dpi=100)


def _angle(x0, x1):
    a, b = x0 - x0.mean(0), x1 - x1.mean(0)
    return float(np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b)))


def fig11(out: Path, quick: bool):
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    stats = {}
    jobs = [
        (axes[0], "cc", cc_like(quick), dict(angle=-np.pi / 3)),
        (axes[1], "ribbon", jm.ribbon(n_medial=11 if quick else 15, length=120.0, width=30.0, center=(128.0, 128.0)),
         dict(angle=np.pi / 2, scale=1.5)),
    ]
    for ax, name, mesh, kw in jobs:
        final, info = jm.pose.transform_by_forces(mesh, record_every=40, return_info=True, **kw)
        traj = np.asarray(info.trajectory)
        frames = np.linspace(0, len(traj) // 2, 5).astype(int)
        for i, k in enumerate(frames):
            snap = dataclasses.replace(mesh, x=jnp.asarray(traj[k], mesh.x.dtype))
            shade = 0.85 - 0.6 * i / (len(frames) - 1)
            plot_mesh(ax, snap, by_kind=False, color=str(shade), nodes=False, lw=0.6, outline=True)
        plot_mesh(ax, final, lw=0.8, nodes=False, outline=True)
        x0, x1 = np.asarray(mesh.x), np.asarray(final.x)
        got = _angle(x0, x1)
        size = float(np.linalg.norm(x1 - x1.mean(0)) / np.linalg.norm(x0 - x0.mean(0)))
        strain = float(np.max(np.abs(np.asarray(final.lengths()) / np.asarray(final.rest) - 1)))
        stats[name] = dict(requested_angle_deg=float(np.degrees(kw["angle"])), reached_angle_deg=np.degrees(got),
                           requested_scale=kw.get("scale", 1.0), reached_scale=size, max_strain=strain,
                           time=float(info.times[-1]))
        what = "rotating a CC-like arch" if "scale" not in kw else "rotating and scaling a ribbon"
        ax.set_title(f"({'a' if name == 'cc' else 'b'}) {what}: asked {np.degrees(kw['angle']):.0f} deg"
                     + (f", S={kw['scale']}" if "scale" in kw else "")
                     + f"\nreached {np.degrees(got):.2f} deg" + (f", size x{size:.3f}" if "scale" in kw else "")
                     + f"; max spring strain {100 * strain:.2g} %", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Paper Fig. 11: affine transforms via external forces (jm.pose.transform_by_forces); grey: frames "
                 "during the turn, light to dark", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, out / "fig11_affine.png", dpi=100), stats


def _simple(poly) -> bool:
    """True when the closed polygon has no two non-adjacent edges that cross."""
    p = np.asarray(poly, np.float64)
    n = len(p)
    a, b = p, np.roll(p, -1, axis=0)

    def orient(o, q, r):
        return (q[..., 0] - o[..., 0]) * (r[..., 1] - o[..., 1]) - (q[..., 1] - o[..., 1]) * (r[..., 0] - o[..., 0])

    for i in range(n):
        j = np.arange(i + 2, n)
        if i == 0:
            j = j[j != n - 1]
        if not len(j):
            continue
        d1 = orient(a[j], b[j], a[i])
        d2 = orient(a[j], b[j], b[i])
        d3 = orient(a[i], b[i], a[j])
        d4 = orient(a[i], b[i], b[j])
        if np.any((d1 * d2 < 0) & (d3 * d4 < 0)):
            return False
    return True


def safe_range(out: Path, quick: bool):
    mesh = base_mesh(quick)
    c0 = np.asarray(jm.operators.medial_point(mesh, 0.5))
    ops = {
        "bulge (R=40)": lambda k: jm.bulge(mesh, center=c0, radius=40.0, amplitude=k),
        "stretch (R=50, D along the axis)": lambda k: jm.stretch(mesh, center=c0, radius=50.0, amplitude=k,
                                                                  direction=(0.0, 1.0)),
        "local_scale (R=50)": lambda k: jm.local_scale(mesh, center=c0, radius=50.0, amplitude=k),
        "bend (R=50)": lambda k: jm.bend(mesh, center=c0, radius=50.0, amplitude=k),
        "taper (R=110)": lambda k: jm.taper(mesh, center=c0, radius=110.0, amplitude=k),
    }
    amps = [0.01, 0.5, 2.0, 100.0] if quick else [0.01, 0.05, 0.2, 0.33, 0.5, 0.67, 1.5, 2.0, 3.0, 5.0, 20.0, 100.0]
    steps = 1500 if quick else 8000
    table = {}
    for name, op in ops.items():
        table[name] = {}
        for k in amps:
            target = op(k)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                eq, info = jm.actuate(mesh, target, steps=steps, return_info=True)
            x = np.asarray(eq.x)
            ratio = np.asarray(target.rest) / np.asarray(mesh.rest)
            table[name][str(k)] = dict(
                finite=bool(np.all(np.isfinite(x))),
                min_factor=float(ratio.min()),
                max_factor=float(ratio.max()),
                max_speed=float(info.max_speed),
                simple_outline=_simple(eq.boundary_polygon()),
            )
    lines = ["# Safe amplitude range of the operators", "",
             f"Template ribbon, {mesh.layout.n_medial} medial nodes, 200 x 40 px; each operator at the middle, "
             f"actuated for {steps} steps (dt = 0.05, kv = 0.5, ramp 20). Cell: `ok` = finite equilibrium with a "
             "simple (non-self-intersecting) outline; `folds` = finite, but the outline crosses itself; "
             "`(v=...)` = the largest node speed at the end when above 1e-3 (not fully settled).", "",
             "| operator | " + " | ".join(f"K={k:g}" for k in amps) + " |",
             "|---" * (len(amps) + 1) + "|"]
    for name, row in table.items():
        cells = []
        for k in amps:
            r = row[str(k)]
            cell = ("ok" if r["simple_outline"] else "folds") if r["finite"] else "NaN"
            if r["max_speed"] > 1e-3:
                cell += f" (v={r['max_speed']:.1g})"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "Every rest-length factor lies in [min(K, 1/K), max(K, 1/K)]: rest lengths stay finite and > 0."]
    with atomic_write(out / "safe_range.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    with atomic_write(out / "safe_range.json", "w") as fh:
        json.dump(dict(steps=steps, amplitudes=amps, table=table), fh, indent=1)
    return table


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/operators", help="output folder (default: results/operators)")
    p.add_argument("--quick", action="store_true", help="coarse and fast (for the tests)")
    args = p.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    fig5(out)
    fig8(out, args.quick)
    fig8_more(out, args.quick)
    _, curv = bend_curvature(out, args.quick)
    fig10(out, args.quick)
    _, stats = fig11(out, args.quick)
    safe_range(out, args.quick)
    for k, total in curv:
        print(f"bend K={k:.4g}: total turning of the medial axis {np.degrees(total):+.1f} deg")
    for name, st in stats.items():
        print(f"fig11 {name}: " + ", ".join(f"{key}={val:.4g}" for key, val in st.items()))
    print((out / "safe_range.md").read_text())
    print(f"wrote figures to {out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
