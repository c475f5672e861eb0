"""The inputs of a cohort run: NIfTI files, folders searched recursively, ``--list`` files; SUBJECT names.

Paths are made absolute with :func:`os.path.abspath`, never resolved through symlinks: a BIDS or
DataLad tree whose files are links into an annex keeps its own names (``sub-01/anat/T1w.nii.gz``),
both in the CSV and in the SUBJECT names derived from them.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

__all__ = ["NIFTI_SUFFIXES", "discover_inputs", "is_nifti", "read_list", "strip_nifti_suffix", "subject_names"]

#: File names that :func:`discover_inputs` takes as T1 volumes (compared case-insensitively).
NIFTI_SUFFIXES = (".nii.gz", ".nii")


def is_nifti(path) -> bool:
    """True if the file name ends in .nii or .nii.gz (any case)."""
    return Path(path).name.lower().endswith(NIFTI_SUFFIXES)


def strip_nifti_suffix(name: str) -> str:
    """``"T1w.nii.gz"`` -> ``"T1w"``; ``"a.b.nii"`` -> ``"a.b"``; other names are returned unchanged."""
    low = name.lower()
    for s in NIFTI_SUFFIXES:
        if low.endswith(s):
            return name[: len(name) - len(s)]
    return name


def read_list(path) -> list[str]:
    """The paths in a ``--list`` file: one a line; blank lines and lines starting with ``#`` are skipped.

    A relative path in the file is taken relative to the folder of the list file, so a list kept
    beside a dataset works from any working directory.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--list {str(path)!r} is not a file; pass a text file with one input path a line")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"cannot read --list {str(path)!r} ({e}); pass a text file with one input path a line") \
            from None
    base = path.parent
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            out.append(line if os.path.isabs(line) else str(base / line))
    return out


def discover_inputs(inputs=(), list_file=None, *, exclude=None) -> list[Path]:
    """Expand the command line's inputs into an ordered list of distinct NIfTI files.

    Parameters
    ----------
    inputs : iterable of str or Path
        NIfTI files (.nii, .nii.gz) and folders; a folder contributes every NIfTI file below it,
        recursively, in sorted path order (hidden files and folders are skipped).
    list_file : str or Path or None
        A text file with one path a line (see :func:`read_list`), appended after ``inputs``.
    exclude : str or Path or None
        A folder that folder scans do not enter: the run's output folder, so that a BIDS
        ``derivatives/`` output inside the dataset is never read back as input.

    Returns
    -------
    list of Path
        Absolute paths, in the order given, each once (a file reached twice keeps its first place).

    Raises
    ------
    ValueError
        If a path does not exist, a file is not NIfTI, a folder holds no NIfTI file, an input folder
        is ``exclude`` itself, or nothing at all was given. The message names the path and the fix.
    """
    given = [str(p) for p in inputs] + (read_list(list_file) if list_file is not None else [])
    if not given:
        raise ValueError("no input given; pass NIfTI files (.nii/.nii.gz), folders of them, or --list FILE")
    missing = [p for p in given if not os.path.exists(p)]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise ValueError(f"input {missing[0]!r} does not exist{more}; check the path"
                         + (" and the --list file" if list_file is not None else ""))
    skip = Path(os.path.abspath(exclude)) if exclude is not None else None
    found, seen = [], set()
    for p in given:
        path = Path(os.path.abspath(p))
        if path.is_dir():
            if path == skip:
                raise ValueError(f"input folder {p!r} is also the output folder; give --out a folder of its own "
                                 "(inside the input folder is fine, e.g. derivatives/jaxmesh)")
            files = _nifti_below(path, skip)
            if not files:
                raise ValueError(f"folder {p!r} holds no NIfTI file (.nii/.nii.gz), searched recursively; "
                                 "pass a folder of T1 volumes")
        elif is_nifti(path):
            files = [path]
        else:
            raise ValueError(f"input {p!r} is not a NIfTI file; pass .nii or .nii.gz T1 volumes (or folders of them)")
        for f in files:
            if f not in seen:
                seen.add(f)
                found.append(f)
    return found


def _nifti_below(folder: Path, skip: Path | None) -> list[Path]:
    out = []
    for root, dirs, files in os.walk(folder, followlinks=True):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and Path(root, d) != skip)
        out.extend(Path(root) / f for f in sorted(files) if not f.startswith(".") and is_nifti(f))
    return sorted(out)


def subject_names(paths) -> list[str]:
    """The SUBJECT name of each input: its file name without .nii/.nii.gz.

    Where two or more inputs share that name (BIDS: ``sub-01/anat/T1w.nii.gz`` and
    ``sub-02/anat/T1w.nii.gz``), each of them is named by its path relative to the common parent
    folder of those inputs, without the suffix, with ``/`` replaced by ``_``: ``sub-01_anat_T1w``,
    ``sub-02_anat_T1w``. Inputs with a unique file name keep the short name. A name still taken
    twice after that (``a_b/T1w.nii`` beside ``a/b_T1w.nii`` beside a file ``a_b_T1w.nii``) is an
    error, since two subjects would write to one folder.

    The names depend on the set of inputs of the run: adding a second ``T1w.nii.gz`` renames the
    first, and its earlier outputs are not found for resume. Keep a cohort's input set fixed.

    Parameters
    ----------
    paths : sequence of str or Path
        Absolute paths (as from :func:`discover_inputs`).

    Returns
    -------
    list of str, in the order of ``paths``.
    """
    paths = [Path(p) for p in paths]
    stems = [strip_nifti_suffix(p.name) for p in paths]
    groups = defaultdict(list)
    for i, s in enumerate(stems):
        groups[s].append(i)
    names = list(stems)
    for idx in groups.values():
        if len(idx) < 2:
            continue
        parent = os.path.commonpath([str(paths[i].parent) for i in idx])
        for i in idx:
            rel = Path(os.path.relpath(paths[i], parent))
            names[i] = "_".join(rel.parts[:-1] + (strip_nifti_suffix(rel.name),))
    taken = {}
    for i, n in enumerate(names):
        if n in taken:
            raise ValueError(f"inputs {str(paths[taken[n]])!r} and {str(paths[i])!r} both get the SUBJECT name "
                             f"{n!r}; rename one of the files")
        if n.startswith(".") or not n:
            raise ValueError(f"input {str(paths[i])!r} gives the SUBJECT name {n!r}, which is not a usable folder "
                             "name; rename the file")
        taken[n] = i
    return names
