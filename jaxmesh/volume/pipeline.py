"""From a T1 volume to the corpus callosum: plane, slice, automatic init, fit, files.

:func:`segment_volume` runs the job in memory and returns a :class:`VolumeResult`;
:func:`run_subject` runs it for one input file and writes the subject's folder (the function
the ``jaxmesh cc`` runner calls once per input). The steps, in world mm throughout:

1. :func:`~jaxmesh.volume.load_volume` (RAS+, the input's world kept in the affine);
2. :func:`~jaxmesh.volume.detect_midsagittal_plane`;
3. :func:`~jaxmesh.volume.extract_slice` (square ``pixel_mm`` pixels, superior up, anterior +col);
4. :func:`~jaxmesh.volume.locate_cc` (or a given init mask);
5. ``jm.segment`` on a fixed-size window around the init (:data:`FIT_WINDOW_MM`: every subject
   reuses the same compiled programs), the mesh moved back to slice pixels;
6. checks: a fit that leaves the init far behind or has an implausible area is not a CC;
7. the measures (:func:`jaxmesh.measure`, in the CC's anatomical frame), the fit's evidence and its
   confidence (:mod:`jaxmesh.morphometry.confidence`), and QC flags that name what to look at.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..fitting import PRESETS, preset_config, segment
from ..geometry import crop_window
from ..io import atomic_write, save_mesh
from ..meshing import rasterize
from ..metrics import dice
from ..morphometry import measure
from ..morphometry.confidence import confidence, fit_evidence
from ..version import __version__
from .autoinit import AutoInit, locate_cc
from .nifti import Volume, load_volume, save_nifti
from .plane import Plane, detect_midsagittal_plane
from .slicing import Slice, extract_slice, resample_mask

__all__ = ["BAD_STATUS", "FIT_WINDOW_MM", "VolumeResult", "fit_status", "qc_figure", "run_subject", "segment_volume",
           "subject_measures", "write_subject"]

#: The fit runs on this window of the slice (rows, cols mm) centred on the init: it holds a CC 1.3x the
#: template's plus the pose search's +-16 px, at every pixel size.
FIT_WINDOW_MM = (112.0, 160.0)
#: Plausible mid-sagittal CC areas, mm^2 (adult CCs are about 450-900 mm^2); outside: no CC was found.
AREA_RANGE_MM2 = (150.0, 2000.0)
#: qc_flags thresholds. Dev: posed and perturbed MNI152 volumes (experiments/volume_poses.py):
#: symmetry score there is 0.9-1.0 and about 0.5 in real heads with skull; template correlation >= 0.6.
WEAK_SYMMETRY, WEAK_MATCH, AREA_QC_MM2 = 0.3, 0.5, (300.0, 1300.0)
#: A fit whose confidence (the probability that its Dice is at least 0.90) is below this is flagged.
LOW_CONFIDENCE = 0.5
#: Below this Dice between fit and init the fit has left the CC: an error, not a mask.
FIT_LOST = 0.3


@dataclasses.dataclass(frozen=True, eq=False)
class VolumeResult:
    """Everything :func:`segment_volume` found.

    Attributes
    ----------
    volume : Volume
    plane : Plane
        The mid-sagittal plane, world mm.
    slice : Slice
        The extracted slice with its pixel-to-world affine.
    init_mask : (H, W) bool
        The start of the fit, slice pixels.
    autoinit : AutoInit or None
        How the CC was located (None when an init mask was given).
    mask : (H, W) bool
        ``jm.rasterize(mesh, slice.shape)``.
    mesh : Mesh
        Fitted mesh, (row, col) pixels of the slice.
    info : SegmentInfo
        The fit's report (``jm.segment``).
    method : str
    fit_status : str
        ``"ok"``, or what went wrong in a fit stage.
    qc_flags : tuple of str
        What a reader should look at: a weak plane symmetry or template match, a low confidence, an unusual
        area, an implausible measure, a CC reaching outside the volume, a fit stage that did not end well.
    measures : jaxmesh.Measures
        The fitted mesh measured (:func:`jaxmesh.measure`, slice pixels).
    evidence : dict
        The fit's evidence (:func:`jaxmesh.morphometry.confidence.fit_evidence`).
    confidence : float
        The probability that the fit's Dice against a reference would be at least 0.90
        (:func:`jaxmesh.morphometry.confidence.confidence`).
    seconds : dict
        Wall time of each step, s.
    """

    volume: Volume
    plane: Plane
    slice: Slice
    init_mask: np.ndarray
    autoinit: AutoInit | None
    mask: np.ndarray
    mesh: object
    info: object
    method: str
    fit_status: str
    qc_flags: tuple
    measures: object
    evidence: dict
    confidence: float
    seconds: dict

    @property
    def area_mm2(self) -> float:
        """CC area: mask pixels x pixel area, mm^2."""
        return float(self.mask.sum()) * self.slice.pixel_mm ** 2

    @property
    def energy(self) -> float:
        return float(self.info.energy)


def _preset_config(method, preset):
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is unknown; choose one of {sorted(PRESETS)}")
    if method == "dynamic":
        if preset != "default":
            raise ValueError(f"preset={preset!r} is a gradient-fit preset; use method='gradient' or preset='default'")
        return None
    if method != "gradient":
        raise ValueError(f"method={method!r} is unknown; use method='dynamic' or 'gradient'")
    return preset_config(preset)


def _window(mask, shape, pixel_mm):
    """Top-left (r0, c0) and size (h, w) of the fit window centred on ``mask``."""
    h = int(round(FIT_WINDOW_MM[0] / pixel_mm))
    w = int(round(FIT_WINDOW_MM[1] / pixel_mm))
    rr, cc = np.nonzero(mask)
    return int(round(rr.mean() - h / 2)), int(round(cc.mean() - w / 2)), h, w


def _init_from(init_mask, slc: Slice):
    """A given init mask as slice pixels: an (H, W) array on the slice grid, a 3-D mask Volume or a NIfTI path."""
    if isinstance(init_mask, (str, Path)):
        init_mask = load_volume(init_mask)
    if isinstance(init_mask, Volume):
        m = resample_mask(init_mask.data, init_mask.affine, slc)
    else:
        m = np.asarray(init_mask)
        if m.ndim == 3 and m.shape[2] == 1:
            m = m[..., 0]
        if m.shape != slc.shape:
            raise ValueError(f"init_mask has shape {m.shape} but the slice is {slc.shape}; pass a mask on the slice "
                             "grid (e.g. a cc_mask.nii.gz of an earlier run) or a 3-D NIfTI mask in the input's world")
        m = m > 0
    if not m.any():
        raise ValueError("init_mask is empty on the mid-sagittal slice; pass a mask that covers the CC")
    return m


#: Stage statuses that mean a stage did not end well (the others are OK, CONVERGED, or a decision: a refit kept or
#: not, a pose reverted to the grid's).
BAD_STATUS = ("NONFINITE", "DIVERGED", "ENERGY_GAIN", "UNSTABLE_DT", "EQUILIBRIUM NOT CONVERGED",
              "REVERTED to the round before")


def fit_status(info) -> str:
    """``"ok"``, or ``"stage status: "`` and each stage of ``info`` whose status is in :data:`BAD_STATUS`."""
    bad = [f"{st.name}: {st.status}" for st in getattr(info, "stages", []) if str(st.status).startswith(BAD_STATUS)]
    return "ok" if not bad else "stage status: " + "; ".join(bad)


def segment_volume(volume, *, model=None, method: str = "dynamic", preset: str = "default", pixel_mm: float = 1.0,
                   init_mask=None, plane: Plane | None = None) -> VolumeResult:
    """Segment the corpus callosum of a T1 head volume on its mid-sagittal plane, with no init mask needed.

    Parameters
    ----------
    volume : Volume, str or Path
        The T1 volume (a path is read with :func:`load_volume`; it is never modified).
    model : jm.ShapeModel, path or None
        Shape model for the fit (``jm.segment``'s ``model``).
    method : {"dynamic", "gradient"}
    preset : {"default", "fast", "operators"}
        Gradient-fit schedule (:data:`jaxmesh.fitting.PRESETS`).
    pixel_mm : float
        Pixel size of the extracted slice, mm (default 1).
    init_mask : None, (H, W) array on the slice grid, 3-D mask Volume or NIfTI path
        Overrides the automatic initialisation.
    plane : Plane or None
        Overrides the plane detection.

    Returns
    -------
    VolumeResult

    Raises
    ------
    ValueError
        For bad volumes (see :func:`load_volume`, :func:`detect_midsagittal_plane`), bad options, or when no
        corpus callosum is found.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> res = jm.segment_volume(jm.volume.itk_subject_path())   # doctest: +SKIP
    >>> res.plane.normal, res.area_mm2                          # doctest: +SKIP
    """
    t = {"start": time.perf_counter()}
    config = _preset_config(method, preset)
    vol = volume if isinstance(volume, Volume) else load_volume(volume)
    t["load"] = time.perf_counter()
    if plane is None:
        plane = detect_midsagittal_plane(vol)
    t["plane"] = time.perf_counter()
    slc = extract_slice(vol, plane, pixel_mm)
    t["slice"] = time.perf_counter()
    if init_mask is None:
        ai = locate_cc(slc.image, pixel_mm)
        init = ai.init_mask
    else:
        ai, init = None, _init_from(init_mask, slc)
    t["init"] = time.perf_counter()
    r0, c0, h, w = _window(init, slc.shape, pixel_mm)
    opts = {} if config is None else {"config": config}
    # the slice's pixel size goes to the fit, whose lengths (sigmas, shifts, the size check) are in mm
    _, mesh_w, info = segment(crop_window(slc.image, r0, c0, h, w), crop_window(init, r0, c0, h, w), method=method,
                              model=model, pixel_mm=pixel_mm, **opts)
    mesh = dataclasses.replace(
        mesh_w, x=jnp.asarray(np.asarray(mesh_w.x) + np.array([[r0, c0]]), dtype=mesh_w.x.dtype))
    mask = np.asarray(rasterize(mesh, slc.shape))
    t["fit"] = time.perf_counter()

    area = float(mask.sum()) * pixel_mm ** 2
    overlap = dice(mask, init)
    if not (AREA_RANGE_MM2[0] <= area <= AREA_RANGE_MM2[1]) or overlap < FIT_LOST:
        raise ValueError(f"no corpus callosum found: the fit on the mid-sagittal slice has area {area:.0f} mm^2 "
                         f"(plausible {AREA_RANGE_MM2[0]:.0f}-{AREA_RANGE_MM2[1]:.0f}) and Dice {overlap:.2f} with "
                         "its start; check that the input is a T1 head volume, or pass an init mask")
    measures = measure(mesh, pixel_mm=pixel_mm, anterior="right", shape=slc.shape)
    evidence = fit_evidence(slc.image, measures, pixel_mm=pixel_mm)
    conf = confidence(evidence)
    t["measure"] = time.perf_counter()
    flags = []
    if not plane.score >= WEAK_SYMMETRY:
        flags.append(f"plane symmetry weak ({plane.score:.2f})")
    if ai is not None and ai.score < WEAK_MATCH:
        flags.append(f"template match weak ({ai.score:.2f})")
    if conf < LOW_CONFIDENCE:
        flags.append(f"low confidence ({conf:.2f}: edge support {evidence['edge_support']:.0%})")
    if not (AREA_QC_MM2[0] <= area <= AREA_QC_MM2[1]):
        flags.append(f"area unusual ({area:.0f} mm^2)")
    flags += list(measures.flags)
    if (mask & ~slc.inside).any():
        flags.append("CC reaches outside the volume")
    status = fit_status(info)
    if status != "ok":
        flags.append(status)
    if info.meshing_fallback:
        flags.append("init has no elongated part (meshed along its principal axis)")
    stamps = list(t.items())
    secs = {k: round(v - stamps[i - 1][1], 3) for i, (k, v) in enumerate(stamps) if i > 0}
    secs["total"] = round(t["measure"] - t["start"], 3)
    return VolumeResult(vol, plane, slc, init, ai, mask, mesh, info, method, status, tuple(flags), measures, evidence,
                        conf, secs)


def subject_measures(result: VolumeResult) -> dict:
    """The measures of one subject, for measures.json and the cohort's CSVs (:func:`jaxmesh.measure`).

    The morphometry of the fitted mesh (:meth:`jaxmesh.Measures.to_dict`: area, perimeter, both lengths,
    the 100-point thickness profile, curvature, subdivisions, ...), taken in the CC's own anatomical
    frame, whose two ends (the genu's anterior-most and the splenium's posterior-most point) ``frame``
    also gives in the input's world mm (``anterior_end_mm``, ``posterior_end_mm``).
    """
    m = result.measures
    d = m.to_dict(extra={"confidence": round(float(result.confidence), 4),
                         "evidence": {k: round(float(v), 4) for k, v in result.evidence.items()}})
    a, p = result.slice.to_world(m.geometry.ends)
    d["frame"] = {**d["frame"], "anterior_end_mm": [round(float(v), 3) for v in a],
                  "posterior_end_mm": [round(float(v), 3) for v in p]}
    return d


def qc_figure(result: VolumeResult, *, title: str | None = None, measures: dict | None = None):
    """QC figure: the whole slice with the CC box, and a zoom with the fitted contour, the measured midline from
    the anterior end A to the posterior end P (:func:`jaxmesh.measure`) and the init.

    Returns the matplotlib Figure.
    """
    import matplotlib.pyplot as plt

    from .. import viz  # noqa: F401 - selects the Agg backend

    img = result.slice.image
    vmax = float(np.percentile(img[img > 0], 99.5)) if (img > 0).any() else 1.0
    poly = np.asarray(result.mesh.boundary_polygon(), np.float64)
    poly = np.concatenate([poly, poly[:1]])
    med = np.asarray(result.measures.geometry.axis, np.float64)
    ends = np.asarray(result.measures.geometry.ends, np.float64)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 5), gridspec_kw=dict(width_ratios=[1, 1.5]))
    a0.imshow(img, cmap="gray", vmin=0, vmax=vmax)
    r0, r1, c0, c1 = poly[:, 0].min() - 15, poly[:, 0].max() + 15, poly[:, 1].min() - 15, poly[:, 1].max() + 15
    a0.plot([c0, c1, c1, c0, c0], [r0, r0, r1, r1, r0], "-", color="#ffcc00", lw=1)
    a0.plot(poly[:, 1], poly[:, 0], "-", color="#d62728", lw=1)
    a0.set_title("mid-sagittal slice (superior up, anterior right)", fontsize=8)
    a1.imshow(img, cmap="gray", vmin=0, vmax=vmax, interpolation="nearest")
    a1.contour(result.init_mask.astype(float), [0.5], colors="#ffcc00", linestyles="--", linewidths=1)
    a1.plot([], [], "--", color="#ffcc00", label="automatic init" if result.autoinit is not None else "init")
    a1.plot(poly[:, 1], poly[:, 0], "-", color="#d62728", lw=1.5, label="fitted contour")
    a1.plot(med[:, 1], med[:, 0], "-", color="#1f77b4", lw=1, label="midline (A: anterior end, P: posterior)")
    for (r, c), name in zip(ends, "AP"):
        a1.plot(c, r, "o", ms=4, mfc="w", mec="#1f77b4")
        a1.annotate(name, (c, r), xytext=(3, 3), textcoords="offset points", fontsize=8, color="w")
    a1.set_xlim(c0, c1)
    a1.set_ylim(r1, r0)
    a1.legend(loc="lower left", fontsize=7)
    n, p = result.plane.normal, result.plane.point
    m = measures if measures is not None else subject_measures(result)
    a1.set_title((title + "\n" if title else "") + f"area {m['area_mm2']:.0f} mm², length {m['length_mm']:.0f} mm, "
                 f"confidence {result.confidence:.2f}, "
                 f"plane n=({n[0]:.3f}, {n[1]:.3f}, {n[2]:.3f}) through ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm"
                 + ("\nQC: " + "; ".join(result.qc_flags) if result.qc_flags else ""), fontsize=8)
    for a in (a0, a1):
        a.set_xticks([])
        a.set_yticks([])
    return fig


def run_subject(input_path, subject_dir, *, model=None, method="dynamic", preset="default", pixel_mm=1.0,
                init_mask=None) -> dict:
    """Fit one T1 volume and write its folder.

    Writes ``subject_dir/{midsagittal.nii.gz, cc_mask.nii.gz, mesh.json, measures.json, qc.png}``, each
    atomically (temp file, then ``os.replace``), only after the whole fit succeeded. ``midsagittal.nii.gz``
    is a one-slice 3-D NIfTI (voxel ``(row, col, 0)``) whose affine maps each pixel to the input's world
    mm; ``cc_mask.nii.gz`` (uint8 0/1) is on the same grid; ``mesh.json`` is in that slice's pixels, with
    its affine in ``meta``.

    Parameters
    ----------
    input_path : str or Path
        NIfTI T1 volume (never modified).
    subject_dir : str or Path
        Output folder (created).
    model, method, preset, pixel_mm, init_mask
        As :func:`segment_volume`.

    Returns
    -------
    dict
        ``fit_status``, ``qc_flags``, ``seconds``, ``plane`` (normal, point, symmetry), ``energy``,
        ``area_mm2`` and the other scalar measures, ``method``, ``files``: JSON-ready.

    Raises
    ------
    ValueError
        One line naming the value and the fix, for bad input (not NIfTI, 2-D, constant, NaN voxels, smaller
        than a head, singular affine) or when no corpus callosum is found. Nothing is written then.
    """
    t0 = time.perf_counter()
    res = segment_volume(input_path, model=model, method=method, preset=preset, pixel_mm=pixel_mm,
                         init_mask=init_mask)
    return write_subject(res, subject_dir, input_path=input_path, started=t0)


def write_subject(res: VolumeResult, subject_dir, *, input_path=None, started=None) -> dict:
    """Write a :class:`VolumeResult` to ``subject_dir`` (the files of :func:`run_subject`); returns its record.

    ``started`` is the ``time.perf_counter()`` at which the job began (for the record's ``seconds``).
    """
    import io

    import matplotlib.pyplot as plt

    t0 = started if started is not None else time.perf_counter() - res.seconds["total"]
    input_path = input_path if input_path is not None else res.volume.source
    method, pixel_mm = res.method, res.slice.pixel_mm
    out = Path(subject_dir)
    measures = subject_measures(res)
    record = {
        "version": __version__,
        "input": str(input_path),
        "method": method,
        "fit_status": res.fit_status,
        "qc_flags": list(res.qc_flags),
        "energy": round(res.energy, 6),
        "plane": res.plane.to_dict(),
        "pixel_mm": float(pixel_mm),
        "orientation": "rows superior -> inferior, cols posterior -> anterior",
        "slice_shape": list(res.slice.shape),
        "init": ("automatic" if res.autoinit is not None else "given"),
        "init_score": None if res.autoinit is None else round(res.autoinit.score, 4),
        "meshing_fallback": bool(res.info.meshing_fallback),
        "fit_warnings": list(res.info.warnings),
        **measures,
    }
    fig = qc_figure(res, title=f"jaxmesh cc: {Path(str(input_path)).name}", measures=measures)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    aff = res.slice.affine
    out.mkdir(parents=True, exist_ok=True)
    save_nifti(out / "midsagittal.nii.gz", res.slice.image[:, :, None], aff, dtype=np.float32)
    save_nifti(out / "cc_mask.nii.gz", res.mask[:, :, None].astype(np.uint8), aff)
    save_mesh(out / "mesh.json", res.mesh, meta={
        "command": "jaxmesh cc", "input": str(input_path), "coordinates": "(row, col) pixels of midsagittal.nii.gz",
        "affine": np.round(aff, 6).tolist(), "pixel_mm": float(pixel_mm)})
    with atomic_write(out / "qc.png", "wb") as f:
        f.write(buf.getvalue())
    record["seconds"] = round(time.perf_counter() - t0, 3)
    record["files"] = ["midsagittal.nii.gz", "cc_mask.nii.gz", "mesh.json", "measures.json", "qc.png"]
    with atomic_write(out / "measures.json", "w") as f:
        f.write(json.dumps(record, indent=1))
    return record
