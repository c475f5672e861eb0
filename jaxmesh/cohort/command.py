"""``jaxmesh cc``: the command line of a cohort run (registered by :func:`jaxmesh.cli.build_parser`)."""

from __future__ import annotations

import argparse
import sys

__all__ = ["add_cc_parser", "cmd_cc"]

DESCRIPTION = """\
Find the corpus callosum in T1 volumes and measure it: for each INPUT (a NIfTI file, a folder
searched recursively, or the paths in --list FILE) write DIR/SUBJECT/{midsagittal.nii.gz,
cc_mask.nii.gz, mesh.json, measures.json, qc.png} and a completion marker DIR/SUBJECT/done.json
written last; then DIR/measures.csv (one row per input, in input order: subject, input, status,
error, fit_status, qc_flags, confidence, corrected, seconds, the scalar measures) and
DIR/thickness.csv (subject, thickness_001..thickness_100).

SUBJECT is the file name without .nii/.nii.gz; inputs sharing it are named by their path relative
to their common parent with '/' replaced by '_' (sub-01/anat/T1w.nii.gz -> sub-01_anat_T1w).

Subjects run as Dask tasks: on a local cluster of --workers processes (default: one per core; a
single input runs in this process), or on an existing cluster with --scheduler (dask scheduler /
dask worker, or dask-jobqueue on SLURM/PBS). A rerun skips subjects whose outputs are complete
and valid for the same input and options, and redoes half-written ones; --force redoes all.
Studio corrections (*_corrected with an edit record) are kept and their measures reported.
With --time-limit SECONDS the subjects still unfinished then are cancelled and reported as error
rows, the tables are written, and a rerun resumes them.

Exit status: 0 when the run finished (error rows are counted in the summary line); 2 when the
arguments are bad or every input failed."""


def add_cc_parser(sub, *, presets=("default",)) -> argparse.ArgumentParser:
    """Add the ``cc`` subcommand to ``sub`` (the subparsers of the jaxmesh command)."""
    p = sub.add_parser("cc", help="T1 volumes -> corpus callosum masks, meshes and measures (one or many, on Dask)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="*", metavar="INPUT", help="NIfTI T1 volume (.nii/.nii.gz) or folder of them")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.add_argument("--list", dest="list_file", metavar="FILE",
                   help="text file of further inputs, one path a line (# comments; relative to the file's folder)")
    p.add_argument("--model", help="shape model file from 'jaxmesh train'")
    p.add_argument("--method", default="dynamic", choices=["dynamic", "gradient"],
                   help="dynamic: the paper's physics (default); gradient: autodiff of the boundary energy")
    p.add_argument("--preset", default="default", choices=list(presets), help="gradient fit schedule (default)")
    p.add_argument("--pixel-mm", type=float, default=1.0, help="pixel size of the extracted slice in mm (default 1)")
    p.add_argument("--init-mask", help="override the automatic initialisation with this mask (every input)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="local worker processes (default: one per core, at most one per subject; 0: in process)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this existing Dask scheduler")
    p.add_argument("--force", action="store_true", help="refit every subject, even complete ones")
    p.add_argument("--retries", type=int, default=2,
                   help="scheduler retries of a task that raised an unexpected error (default 2)")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop after this long: unfinished subjects become error rows, the tables are written, and a "
                        "rerun resumes them (default: no limit)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_cc)
    return p


def cmd_cc(args) -> int:
    """Run ``jaxmesh cc``; ValueError (printed by jaxmesh.cli.main as one line, exit 2) for bad arguments
    and for a run in which every input failed."""
    from .runner import run_cohort

    if args.preset != "default" and args.method != "gradient":
        raise ValueError(f"--preset {args.preset} is a gradient-fit preset; add --method gradient or drop --preset")
    if args.retries < 0:
        raise ValueError(f"--retries {args.retries} must be >= 0")
    result = run_cohort(args.inputs, args.out, list_file=args.list_file, model=args.model, method=args.method,
                        preset=args.preset, pixel_mm=args.pixel_mm, init_mask=args.init_mask, workers=args.workers,
                        scheduler=args.scheduler, force=args.force, retries=args.retries,
                        progress=not args.no_progress, time_limit=args.time_limit)
    if result.n_ok == 0:
        first = next(r for r in result.records if not r.ok)
        if len(result.records) == 1:
            raise ValueError(first.error)
        print(result.summary())
        raise ValueError(f"every input failed ({len(result.records)}); the first, {first.subject}: {first.error}")
    print(result.summary())
    for r in result.records:
        if not r.ok:
            print(f"jaxmesh cc: {r.subject}: {r.error}", file=sys.stderr)
    return 0
