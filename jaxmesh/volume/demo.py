"""``jaxmesh demo``: the whole volume job on the bundled real subject, with its score against the reference."""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["run_demo"]


def run_demo(out) -> str:
    """Run the pipeline on the bundled ITK subject into ``out/SUBJECT/``; return the report line.

    The report gives the plane, the CC area and mean thickness, the Dice against the bundled reference
    resampled on the detected plane, and the time taken.
    """
    from jaxmesh.metrics import dice

    from .pipeline import segment_volume, subject_measures, write_subject
    from .subject import ITK_SUBJECT, itk_cc_reference, itk_subject_path

    t0 = time.perf_counter()
    path = itk_subject_path()
    res = segment_volume(path)
    subject = ITK_SUBJECT[: -len(".nii.gz")]
    folder = Path(out) / subject
    write_subject(res, folder, input_path=path, started=t0)
    ref, aff = itk_cc_reference()
    from .slicing import resample_mask

    d = dice(res.mask, resample_mask(ref, aff, res.slice))
    m = subject_measures(res)
    n, p = res.plane.normal, res.plane.point
    flags = f"; QC: {'; '.join(res.qc_flags)}" if res.qc_flags else ""
    return (f"jaxmesh demo: corpus callosum of the bundled T1 volume {subject} (ITK examples, with skull, pitched): "
            f"mid-sagittal plane normal ({n[0]:.3f}, {n[1]:.3f}, {n[2]:.3f}) through ({p[0]:.1f}, {p[1]:.1f}, "
            f"{p[2]:.1f}) mm (symmetry {res.plane.score:.2f}); CC area {m['area_mm2']:.0f} mm², mean thickness "
            f"{m['thickness_mean_mm']:.1f} mm, Dice {d:.3f} against the bundled reference; fit {res.fit_status}"
            f"{flags}; {time.perf_counter() - t0:.1f} s in all; wrote {folder}/{{midsagittal.nii.gz, cc_mask.nii.gz, "
            "mesh.json, measures.json, qc.png}")
