"""What the studio opens: an image, a result folder, or a cohort folder (numpy and files, no server).

- **IMAGE** (PNG/TIFF/JPEG, ``.npy``, NIfTI): the page opens on a fit,
  ``jm.segment(image, init)``, with the start from :func:`initial_mask`.
- **RESULT_DIR**: a folder written by ``jaxmesh segment --out DIR`` (``mask.png``,
  ``mesh.json``, ``overlay.png``) or by ``jaxmesh cc`` (a ``DIR/SUBJECT``). The
  image is the one ``mesh.json``'s meta records (``image_path``, absolute), else
  ``midsagittal.nii.gz`` in the folder. A saved correction
  (``mesh_corrected.json``) is opened instead of the original when there is one.
- **Cohort DIR**: a folder with ``measures.csv`` (one row per subject, the
  columns of the cohort runner: ``subject``, ``input``, ``status``, ``error``,
  ``fit_status``, ``qc_flags``, ``confidence``, ...) and a result folder
  ``DIR/SUBJECT`` per row; :func:`order_subjects` puts the worst first.

Every problem with an input is a ValueError or FileNotFoundError with a
one-line message that names the file and the fix.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CORRECTED_SUFFIX", "Document", "Subject", "initial_mask", "is_nifti", "is_result_dir", "open_image",
           "open_result", "order_subjects", "read_cohort", "read_slice", "stage_record"]

#: Suffix of the files of a saved correction, beside the original ones (``mesh_corrected.json``, ...).
CORRECTED_SUFFIX = "_corrected"

#: The bundled MNI slices whose CC masks make the blind start of :func:`initial_mask` (x = 0 is held out).
INIT_TEMPLATE_SLICES = (1, 2, 3, 4, 5, 6)


@dataclasses.dataclass
class Document:
    """One thing open in the studio: an image and the mesh on it.

    Attributes
    ----------
    kind : str
        ``"image"`` (a new fit) or ``"result"`` (a result folder being corrected).
    image : (H, W) float64
    image_path : Path
        Absolute path of the image file.
    image_options : dict
        ``slice_index``, ``axis``, ``rot90`` of :func:`jaxmesh.io.read_image` (volumes).
    mesh : jm.Mesh
        The mesh the page opens on.
    dest : Path
        Folder the export writes to.
    suffix : str
        ``""`` for a new result, :data:`CORRECTED_SUFFIX` for a correction beside the original.
    title : str
    opened : dict
        The first entry of the edit record: how the mesh was obtained.
    original : jm.Mesh or None
        The original fit of a result folder (drawn dashed for comparison).
    reference : (H, W) bool or None
        A reference mask to draw.
    pixel_mm : float or None
    subject : str or None
    source_files : dict
        ``{name: absolute path}`` of the files read (recorded with an export).
    """

    kind: str
    image: np.ndarray
    image_path: Path
    image_options: dict
    mesh: Any
    dest: Path
    suffix: str
    title: str
    opened: dict
    original: Any = None
    reference: Any = None
    pixel_mm: float | None = None
    subject: str | None = None
    source_files: dict = dataclasses.field(default_factory=dict)


def _template_mask():
    from jaxmesh import data

    masks = [data.load_mni_slice(x)[1].astype(np.float64) for x in INIT_TEMPLATE_SLICES]
    mean = np.mean(masks, axis=0) >= 0.5
    rr, cc = np.nonzero(mean)
    return mean[rr.min():rr.max() + 1, cc.min():cc.max() + 1]


def initial_mask(image, *, init_mask=None, pixel_mm: float | None = None) -> np.ndarray:
    """The start of the first fit on an image.

    With ``init_mask`` (a user's rough outline) that mask is used. Otherwise the automatic
    initialisation of :func:`jaxmesh.volume.locate_cc` (the bundled MNI152 slice registered to the image,
    its CC carried over; the image is then read as a mid-sagittal T1 slice, superior up, anterior
    right). Where that finds no CC (a slice that is not a T1 head, a small synthetic image), a
    start blind to the answer: the mean corpus callosum of the bundled MNI152
    slices x = 1..6 mm (their CC masks averaged, >= 0.5; x = 0 is held out, so
    that the bundled mid-sagittal slice never starts from its own reference),
    at the image's pixel size (1 mm per px unless ``pixel_mm`` is given), with
    its centroid on the image centre. The fit's pose grid (+-16 px, +-10 deg,
    scale 0.9-1.25) takes it from there; on the bundled x = 0 slice (189 x 233)
    and on 96 x 144 phantoms it reaches Dice 0.90-0.96.

    Parameters
    ----------
    image : (H, W) array
    init_mask : (H, W) bool array or None
    pixel_mm : float or None
        Pixel size of ``image``, mm.

    Returns
    -------
    (H, W) bool
    """
    from scipy import ndimage as ndi

    shape = np.asarray(image).shape
    if init_mask is not None:
        m = np.asarray(init_mask, bool)
        if m.shape != shape:
            raise ValueError(f"--init-mask has shape {m.shape} but the image has shape {shape}; pass a mask of "
                             "the image's shape")
        return m
    import jaxmesh as jm

    try:
        pix = 1.0 if pixel_mm is None else float(pixel_mm)
        return jm.volume.locate_cc(np.asarray(image, np.float64), pix).init_mask
    except ValueError:
        pass  # no CC found by registration: the centred template below
    tmpl = _template_mask()
    scale = 1.0 if pixel_mm is None else 1.0 / float(pixel_mm)
    if scale != 1.0:
        tmpl = ndi.zoom(tmpl.astype(np.float64), scale, order=1) >= 0.5
    rr, cc = np.nonzero(tmpl)
    r0 = int(round(shape[0] / 2 - rr.mean()))
    c0 = int(round(shape[1] / 2 - cc.mean()))
    out = np.zeros(shape, bool)
    rows, cols = rr + r0, cc + c0
    ok = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    out[rows[ok], cols[ok]] = True
    if not out.any():
        raise ValueError(f"the image ({shape[0]} x {shape[1]} px) is too small for the bundled CC start; pass "
                         "--init-mask with a rough outline")
    return out


def _suffix(path: Path) -> str:
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


def is_nifti(path) -> bool:
    """True for ``.nii`` and ``.nii.gz`` files."""
    return _suffix(Path(path)) in (".nii", ".nii.gz")


def read_slice(path, options: dict):
    """(image, options, pixel_mm) of an image file; options as :func:`jaxmesh.io.read_image`."""
    from jaxmesh.io import image_pixel_mm, read_image

    path = Path(path)
    opts = dict(slice_index=options.get("slice_index"), axis=int(options.get("axis", 0)),
                rot90=int(options.get("rot90", 1)))
    pixel_mm = None
    if is_nifti(path) and path.is_file():
        sizes = image_pixel_mm(path, axis=opts["axis"], rot90=opts["rot90"])
        pixel_mm = sizes[0] if math.isclose(sizes[0], sizes[1], rel_tol=1e-4) else None
    return read_image(path, **opts), opts, pixel_mm


def open_image(path, *, init_mask=None, model=None, out=None, reference=None, pixel_mm=None, options=None,
               progress=print) -> Document:
    """Fit a mesh on an image (``jm.segment`` from :func:`initial_mask`) and open it.

    Parameters
    ----------
    path : str or Path
        The image.
    init_mask : str, Path or None
        A rough outline to start from (a mask file of the image's shape).
    model : jm.ShapeModel or None
        Used by the fit (the paper's model-driven schedule), as ``jaxmesh segment --model``.
    out : str, Path or None
        Export folder (default: ``IMAGESTEM_studio`` beside the image).
    reference : str, Path or None
        A reference mask to draw.
    pixel_mm : float or None
        Pixel size (default: from a NIfTI header, else unknown).
    options : dict or None
        ``slice_index``, ``axis``, ``rot90`` for volumes.
    """
    import jaxmesh as jm
    from jaxmesh.io import read_mask

    path = Path(path).resolve()
    image, opts, header_mm = read_slice(path, options or {})
    pixel_mm = pixel_mm if pixel_mm is not None else header_mm
    init = read_mask(init_mask, shape=image.shape, **opts) if init_mask else None
    start = initial_mask(image, init_mask=init, pixel_mm=pixel_mm)
    ref = read_mask(reference, shape=image.shape, **opts) if reference else None
    kw = {} if model is None else {"model": model}
    if pixel_mm is not None:  # the units contract: the fit's lengths are in mm
        kw["pixel_mm"] = float(pixel_mm)
    progress(f"jaxmesh studio: fitting the mesh on {path.name} ({image.shape[0]} x {image.shape[1]} px; the first "
             "fit compiles, about 20-40 s on 2 cores)")
    _, mesh, info = jm.segment(image, start, **kw)
    stem = path.name[:-len(_suffix(path))] if _suffix(path) else path.name
    dest = Path(out).resolve() if out else path.parent / f"{stem}_studio"
    opened = dict(op="open", what="image", image=str(path), start=("--init-mask " + str(Path(init_mask).resolve()))
                  if init_mask else "the bundled MNI mean CC (x = 1..6 mm) centred on the image",
                  fit=info.method, fit_seconds=round(float(info.seconds), 3),
                  stages=[stage_record(s) for s in info.stages])
    files = {"image": str(path)}
    if init_mask:
        files["init_mask"] = str(Path(init_mask).resolve())
    return Document(kind="image", image=image, image_path=path, image_options=opts, mesh=mesh.at_rest(), dest=dest,
                    suffix="", title=path.name, opened=opened, reference=ref, pixel_mm=pixel_mm, source_files=files)


def stage_record(s) -> dict:
    """A fit stage (an ``info.stages`` entry: a ``Stage`` record, or a dict) as JSON-able values.

    ``{"stage": name, "sigma", "steps", "status", "energy", "dt", **details}``; non-finite numbers and
    None are dropped, other values become strings.
    """
    if dataclasses.is_dataclass(s):
        fields = {f.name: getattr(s, f.name) for f in dataclasses.fields(s)}
        details = fields.pop("details", None) or {}
        fields["stage"] = fields.pop("name", "")
        s = {**fields, **details}
    out = {}
    for k, v in s.items():
        if v is None:
            continue
        if isinstance(v, (float, np.floating)):
            v = float(v)
            if not np.isfinite(v):
                continue
        elif isinstance(v, (np.integer,)):
            v = int(v)
        elif not isinstance(v, (str, int, bool)):
            v = str(v)
        out[k] = v
    return out


def is_result_dir(path) -> bool:
    """True for a folder holding ``mesh.json`` (a ``segment``/``cc`` result)."""
    return Path(path).is_dir() and (Path(path) / "mesh.json").is_file()


def _read_meta(mesh_json: Path) -> dict:
    try:
        meta = json.loads(mesh_json.read_text()).get("meta") or {}
    except (OSError, ValueError, AttributeError):
        meta = {}
    return meta if isinstance(meta, dict) else {}


def open_result(folder, *, image=None, reference=None, pixel_mm=None, options=None, subject=None) -> Document:
    """Open a result folder for correction (see the module docstring).

    Parameters
    ----------
    folder : str or Path
        Holds ``mesh.json`` (and ``mask.png`` or ``cc_mask.nii.gz``).
    image : str, Path or None
        The image, when ``mesh.json`` does not record it.
    reference, pixel_mm, options
        As :func:`open_image`.
    subject : str or None
        The subject's name in a cohort.
    """
    import jaxmesh as jm

    folder = Path(folder).resolve()
    if not folder.is_dir():
        raise FileNotFoundError(f"result folder {str(folder)!r} does not exist; pass a folder written by "
                                "'jaxmesh segment --out DIR'")
    original = folder / "mesh.json"
    if not original.is_file():
        raise ValueError(f"{str(folder)!r} holds no mesh.json; pass a folder written by 'jaxmesh segment --out DIR' "
                         "or 'jaxmesh cc', or an image")
    corrected = folder / f"mesh{CORRECTED_SUFFIX}.json"
    orig_mesh = jm.load_mesh(original)
    mesh = jm.load_mesh(corrected) if corrected.is_file() else orig_mesh
    meta = _read_meta(original)
    opts = dict(options or {})
    for key, name in (("slice_index", "slice"), ("axis", "axis"), ("rot90", "rot90")):
        if key not in opts and meta.get(name) is not None:
            opts[key] = meta[name]
    if image is not None:
        img_path = Path(image).resolve()
    elif meta.get("image_path"):
        img_path = Path(meta["image_path"])
    elif (folder / "midsagittal.nii.gz").is_file():
        img_path = folder / "midsagittal.nii.gz"
    elif meta.get("image") and Path(meta["image"]).is_absolute():
        img_path = Path(meta["image"])
    else:
        raise ValueError(f"{str(original)!r} does not record the image's path (meta.image_path) and the folder has "
                         "no midsagittal.nii.gz; rerun 'jaxmesh segment' with this version, or pass --image IMG")
    if not img_path.is_file():
        raise FileNotFoundError(f"the image {str(img_path)!r} recorded in {str(original)!r} does not exist; pass "
                                "--image IMG")
    img, opts, header_mm = read_slice(img_path, opts)
    x = np.asarray(mesh.x)
    h, w = img.shape
    if x[:, 0].max() < 0 or x[:, 0].min() > h or x[:, 1].max() < 0 or x[:, 1].min() > w:
        raise ValueError(f"the mesh in {str(original)!r} lies outside the image {img_path.name} "
                         f"({img.shape[0]} x {img.shape[1]} px); pass the image it was fitted on with --image")
    ref = None
    if reference:
        from jaxmesh.io import read_mask

        ref = read_mask(reference, shape=img.shape, **opts)
    files = {"image": str(img_path), "mesh": str(original)}
    if corrected.is_file():
        files["mesh_corrected"] = str(corrected)
    opened = dict(op="open", what="result", folder=str(folder), mesh=(corrected if corrected.is_file()
                                                                    else original).name)
    return Document(kind="result", image=img, image_path=img_path, image_options=opts, mesh=mesh.at_rest(),
                    dest=folder, suffix=CORRECTED_SUFFIX, title=(subject or folder.name), opened=opened,
                    original=orig_mesh, reference=ref, pixel_mm=pixel_mm if pixel_mm is not None else header_mm,
                    subject=subject, source_files=files)


@dataclasses.dataclass(frozen=True)
class Subject:
    """One row of a cohort's ``measures.csv``."""

    subject: str
    folder: Path
    status: str
    error: str
    flags: tuple
    confidence: float | None
    corrected: bool

    @property
    def openable(self) -> bool:
        """Status ok and a result folder (mesh.json) to open."""
        return self.status == "ok" and is_result_dir(self.folder)

    def to_json(self) -> dict:
        """The row for the page's subject list."""
        return dict(subject=self.subject, status=self.status, error=self.error, flags=list(self.flags),
                    confidence=self.confidence, corrected=self.corrected, openable=self.openable)


_NO_FLAG = {"", "ok", "none", "-", "[]", "nan"}


def _flags(text: str) -> tuple:
    return tuple(f for f in (p.strip() for p in re.split(r"[;,|\s]+", text or "")) if f.lower() not in _NO_FLAG)


def _float(text):
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def read_cohort(folder) -> list[Subject]:
    """The subjects of a cohort folder, from ``DIR/measures.csv``, in file order.

    Rows need ``subject`` and ``status``; ``error``, ``qc_flags`` (flag names separated by ``;``, ``,``,
    ``|`` or spaces; empty, ``ok`` or ``none`` for no flag), ``confidence`` (a number in [0, 1]) and
    ``corrected`` are read when present.
    """
    folder = Path(folder).resolve()
    csv_path = folder / "measures.csv"
    try:
        with open(csv_path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise ValueError(f"cannot read the cohort table {str(csv_path)!r}: {e}") from e
    if not rows or "subject" not in rows[0] or "status" not in rows[0]:
        raise ValueError(f"{str(csv_path)!r} has no rows with the columns subject and status; pass the DIR of "
                         "'jaxmesh cc INPUT... --out DIR'")
    out = []
    for row in rows:
        name = (row.get("subject") or "").strip()
        sub = (folder / name).resolve()
        if not name or folder not in sub.parents:
            raise ValueError(f"{str(csv_path)!r}: subject {name!r} is not a folder name inside {str(folder)!r}")
        corrected = (sub / f"mesh{CORRECTED_SUFFIX}.json").is_file() or str(row.get("corrected", "")).lower() in (
            "true", "1", "yes")
        out.append(Subject(subject=name, folder=sub, status=(row.get("status") or "").strip().lower(),
                           error=(row.get("error") or "").strip(), flags=_flags(row.get("qc_flags", "")),
                           confidence=_float(row.get("confidence")), corrected=corrected))
    return out


def order_subjects(subjects) -> list:
    """Worst first: openable subjects by confidence (lowest first; a missing confidence counts as 0), then
    number of QC flags (most first), then name; subjects that cannot be opened (status not ``ok``, or no
    result folder) come last, by name."""
    def key(s):
        conf = s.confidence if s.confidence is not None else 0.0
        return (0, conf, -len(s.flags), s.subject) if s.openable else (1, 0.0, 0, s.subject)

    return sorted(subjects, key=key)
