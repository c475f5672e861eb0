"""The record of one subject (one CSV row), built from the subject function's result, and studio corrections.

The subject function (``jaxmesh.volume.pipeline.run_subject``) returns a JSON-able dict:
``{"fit_status", "qc_flags", "seconds", "plane", "energy", ...scalar measures..., "thickness_mm"?,
"confidence"?}`` and writes ``measures.json``. :func:`record_from_result` turns the two into a typed
:class:`SubjectRecord`: the scalar measures come from ``measures.json`` with the returned dict's
values on top, the 100-point thickness profile from the dict or else from ``measures.json``, and
the ``subdivisions`` dict of 5-area lists is flattened to ``<scheme>_<k>_mm2`` (k = 1..5, anterior
first).

Studio corrections (issue 17) sit beside a subject's outputs; :func:`find_correction` documents
where. A corrected subject's measures in the CSV are the corrected ones.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

__all__ = [
    "N_THICKNESS",
    "SubjectRecord",
    "apply_correction",
    "error_record",
    "find_correction",
    "one_line",
    "record_from_result",
]

#: Points of the thickness profile (issue 15: the k-th at arc length (k + 1/2)/100, anterior first).
N_THICKNESS = 100

# keys of the result dict / measures.json that are fit bookkeeping, not scalar measures
_FIT_KEYS = {"fit_status", "qc_flags", "seconds", "confidence", "energy", "thickness_mm", "plane", "subdivisions",
             "version", "method", "pixel_mm", "anterior", "status", "error", "meshing_fallback", "fit_warnings"}


@dataclasses.dataclass(frozen=True)
class SubjectRecord:
    """One subject of a cohort run: the row of ``measures.csv`` and of ``thickness.csv``.

    Attributes
    ----------
    subject, input : str
        The SUBJECT name and the input's absolute path.
    status : str
        ``"ok"`` or ``"error"``.
    error : str
        One line; empty when ``status == "ok"``.
    fit_status, qc_flags, confidence, energy, seconds
        From the subject function's result (``confidence`` None when it gave none; ``seconds`` the
        fit's own time, or the task's wall time when the result has none).
    measures : dict
        Scalar measures, name -> number (``area_mm2``, ``length_mm``, ``witelson_1_mm2``, ...).
    thickness : tuple of float or None
        The 100-point thickness profile in mm, anterior -> posterior.
    corrected : bool
        A studio correction was found; ``measures`` and ``thickness`` are then the corrected ones.
    resumed : bool
        Taken from a completed earlier run instead of fitted now.
    """

    subject: str
    input: str
    status: str
    error: str = ""
    fit_status: str = ""
    qc_flags: tuple = ()
    confidence: float | None = None
    energy: float | None = None
    seconds: float | None = None
    measures: dict = dataclasses.field(default_factory=dict)
    thickness: tuple | None = None
    corrected: bool = False
    resumed: bool = False

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict:
        """A JSON-able dict (lists for tuples), the form stored in the completion marker."""
        d = dataclasses.asdict(self)
        d["qc_flags"] = list(self.qc_flags)
        d["thickness"] = None if self.thickness is None else list(self.thickness)
        return d

    @classmethod
    def from_dict(cls, d: dict, **changes) -> SubjectRecord:
        """The inverse of :meth:`to_dict`; ``changes`` replace fields (e.g. ``resumed=True``)."""
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        kw["qc_flags"] = tuple(kw.get("qc_flags") or ())
        if kw.get("thickness") is not None:
            kw["thickness"] = tuple(kw["thickness"])
        kw.update(changes)
        return cls(**kw)


def one_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message; the type's name is kept unless it is a ValueError."""
    text = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
    if isinstance(exc, ValueError) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def error_record(subject: str, input: str, error: str) -> SubjectRecord:
    return SubjectRecord(subject=subject, input=input, status="error", error=error)


def _plain(v):
    """numpy scalars and arrays -> Python numbers and lists (JSON-able)."""
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def scalar_measures(d: dict) -> dict:
    """The scalar measures of a result dict or measures.json: numbers outside the fit keys, plus the
    flattened subdivisions (``witelson_1_mm2`` .. ``witelson_5_mm2`` and the other schemes)."""
    d = _plain(d)
    out = {k: v for k, v in d.items() if k not in _FIT_KEYS and _number(v)}
    subs = d.get("subdivisions")
    if isinstance(subs, dict):
        for scheme, areas in subs.items():
            if isinstance(areas, list):
                out.update({f"{scheme}_{k}_mm2": a for k, a in enumerate(areas, 1) if _number(a)})
    return out


def _thickness(values, where: str):
    if values is None:
        return None
    values = _plain(values)
    if not isinstance(values, list) or len(values) != N_THICKNESS or not all(_number(v) for v in values):
        n = len(values) if isinstance(values, list) else type(values).__name__
        raise ValueError(f"{where}: thickness_mm must be a list of {N_THICKNESS} numbers, got {n}")
    return tuple(float(v) for v in values)


def _optional_float(v, name: str):
    if v is None:
        return None
    v = _plain(v)
    if not _number(v):
        raise ValueError(f"the subject function's {name!r} must be a number, got {v!r}")
    return float(v)


def record_from_result(subject: str, input: str, result, measures_json: dict, wall_seconds: float) -> SubjectRecord:
    """The ok record of a subject from the subject function's returned dict and its measures.json.

    Raises ValueError (one line) when the result breaks the subject function's contract (not a
    dict, a thickness profile of the wrong length, a non-numeric confidence).
    """
    if not isinstance(result, dict):
        raise ValueError(f"the subject function returned {type(result).__name__}, not a dict record")
    result = _plain(result)
    measures = {**scalar_measures(measures_json), **scalar_measures(result)}
    thickness = _thickness(result.get("thickness_mm"), "the subject function's record")
    if thickness is None:
        thickness = _thickness(measures_json.get("thickness_mm"), "measures.json")
    flags = result.get("qc_flags", measures_json.get("qc_flags", [])) or []
    if isinstance(flags, str):
        flags = [flags]
    seconds = _optional_float(result.get("seconds"), "seconds")
    return SubjectRecord(
        subject=subject, input=input, status="ok",
        fit_status=str(result.get("fit_status", measures_json.get("fit_status", ""))),
        qc_flags=tuple(str(f) for f in flags),
        confidence=_optional_float(result.get("confidence", measures_json.get("confidence")), "confidence"),
        energy=_optional_float(result.get("energy", measures_json.get("energy")), "energy"),
        seconds=round(seconds if seconds is not None else wall_seconds, 3),
        measures=measures, thickness=thickness,
    )


#: The edit record that makes a studio export a correction (any one of these names).
EDIT_RECORDS = ("edits.json", "edits_corrected.json")


def find_correction(subject_dir) -> Path | None:
    """The measures file of a studio correction of this subject, or None.

    A correction (issue 17: "a corrected result goes beside the original as ``*_corrected`` with a
    record of the edits") is recognised in either form:

    - files in ``DIR/SUBJECT/``: ``measures_corrected.json`` with an edit record
      (``edits.json`` or ``edits_corrected.json``) in the same folder;
    - a folder named ``*_corrected`` inside ``DIR/SUBJECT/``, or ``DIR/SUBJECT_corrected/`` beside
      it, holding ``measures.json`` and an edit record.

    A measures file without an edit record is not a correction (an export cut short). Where there
    are several, the most recently written wins. A cohort run never writes, moves or deletes any of
    these files, with or without ``--force``.
    """
    d = Path(subject_dir)
    found = []
    if (d / "measures_corrected.json").is_file() and any((d / e).is_file() for e in EDIT_RECORDS):
        found.append(d / "measures_corrected.json")
    folders = [d.parent / f"{d.name}_corrected"] + (sorted(d.glob("*_corrected")) if d.is_dir() else [])
    for f in folders:
        if f.is_dir() and (f / "measures.json").is_file() and any((f / e).is_file() for e in EDIT_RECORDS):
            found.append(f / "measures.json")
    return max(found, key=lambda p: p.stat().st_mtime_ns) if found else None


def apply_correction(record: SubjectRecord, measures_path) -> SubjectRecord:
    """The record with the corrected measures and thickness profile (the fit's own fields kept).

    An unreadable correction is an error row that names it: a person's correction is never
    silently replaced by the automatic fit.
    """
    measures_path = Path(measures_path)
    try:
        m = json.loads(measures_path.read_text())
        if not isinstance(m, dict):
            raise ValueError("not a JSON object")
        thickness = _thickness(m.get("thickness_mm"), str(measures_path))
    except (OSError, ValueError) as e:
        return error_record(record.subject, record.input,
                            f"the studio correction {str(measures_path)!r} is unreadable ({one_line(e)}); "
                            "re-export it from jaxmesh studio or remove it")
    return dataclasses.replace(record, measures=scalar_measures(m), thickness=thickness, corrected=True)
