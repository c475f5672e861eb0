"""Subject functions and volumes for the cohort tests (tests/test_cohort.py).

The cohort runner takes the per-subject function as a parameter; these tests exercise it with a
small stand-in that keeps the real function's contract (``jaxmesh.volume.pipeline.run_subject``):
it reads the NIfTI with nibabel, writes the five outputs atomically, returns a small JSON-able
record, and raises a one-line ValueError for a file it cannot read. A :class:`Backend` bundles a
subject function with the volumes it can fit, so the same tests run on the real pipeline by adding
a backend whose ``write_volume`` writes a 2 mm T1 volume.

Worker processes import this module by name (pytest puts tests/ on sys.path, which Dask's spawned
workers inherit), so everything sent to them is defined at module level.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import time
import uuid
from collections import Counter
from pathlib import Path

import nibabel as nib
import numpy as np

from jaxmesh.io import atomic_write, write_png

N_THICKNESS = 100


def write_volume(path, seed: int = 0, shape=(10, 12, 9)) -> Path:
    """A small T1-like volume (float32, 2 mm voxels, a bright blob whose size depends on ``seed``)."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.arange(n) - n / 2 for n in shape), indexing="ij")
    radius = 2.5 + 0.15 * (seed % 10)
    vol = (100.0 * (x * x + y * y + z * z < radius**2) + rng.normal(0, 1, shape)).astype(np.float32)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = -np.array(shape) + seed
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    nib.save(nib.Nifti1Image(vol, affine), str(path))
    return path


def corrupt(path) -> Path:
    """Overwrite ``path`` with bytes that no NIfTI reader accepts."""
    Path(path).write_bytes(b"this is not a NIfTI volume\n" * 20)
    return Path(path)


def _save_nifti(path: Path, img) -> None:
    data = img.to_bytes()
    with atomic_write(path, "wb") as f:
        f.write(gzip.compress(data, mtime=0) if path.name.endswith(".gz") else data)


def standin_subject(input_path, subject_dir, *, model=None, method="dynamic", preset="default", pixel_mm=1.0,
                    init_mask=None) -> dict:
    """The stand-in subject function: the contract of run_subject, with a thresholded middle slice as 'the CC'."""
    t0 = time.perf_counter()
    try:
        img = nib.load(str(input_path))
        vol = np.asarray(img.get_fdata(), dtype=np.float32)
    except Exception as e:  # noqa: BLE001 - any reader failure is an unreadable input
        raise ValueError(f"cannot read {str(input_path)!r} as a NIfTI volume ({type(e).__name__}); "
                         "pass a .nii/.nii.gz T1 volume") from None
    if vol.ndim != 3:
        raise ValueError(f"{str(input_path)!r} has shape {vol.shape}; pass a 3-D T1 volume")
    d = Path(subject_dir)
    k = vol.shape[0] // 2
    sl = vol[k : k + 1]
    mask = (sl > 50).astype(np.uint8)
    area = float(mask.sum()) * pixel_mm**2
    _save_nifti(d / "midsagittal.nii.gz", nib.Nifti1Image(sl, img.affine))
    _save_nifti(d / "cc_mask.nii.gz", nib.Nifti1Image(mask, img.affine))
    profile = [round(0.5 + 0.01 * i + 0.001 * area, 6) for i in range(N_THICKNESS)]
    measures = {"area_mm2": area, "length_mm": 2.0 * area**0.5, "thickness_mm": profile,
                "thickness_mean_mm": float(np.mean(profile)),
                "subdivisions": {"witelson": [area / 5] * 5}, "pixel_mm": pixel_mm, "anterior": "right",
                "plane": {"normal": [1.0, 0.0, 0.0], "point": [0.0, 0.0, 0.0]}, "method": method,
                "fit_status": "converged", "qc_flags": [] if area > 0 else ["no CC found"], "version": 1}
    with atomic_write(d / "measures.json", "w") as f:
        json.dump(measures, f)
    with atomic_write(d / "mesh.json", "w") as f:
        json.dump({"format": "jaxmesh.mesh", "version": 1, "x": [[0.0, 0.0]]}, f)
    write_png(d / "qc.png", (mask[0] * 255).astype(np.uint8))
    return {"fit_status": "converged", "qc_flags": measures["qc_flags"], "seconds": time.perf_counter() - t0,
            "plane": measures["plane"], "energy": -area, "area_mm2": area, "length_mm": measures["length_mm"],
            "thickness_mean_mm": measures["thickness_mean_mm"], "thickness_mm": profile,
            "confidence": float(np.clip(area / 200.0, 0.0, 1.0))}


class Counted:
    """Wrap a subject function: log each call (a file ``LOG/<SUBJECT>.<pid>.<n>.start``), sleep, call it.

    The log counts calls across worker processes (the resume tests) and tells which process is
    fitting which subject (the worker-kill test); the sleep keeps a task running long enough to
    kill its worker.
    """

    def __init__(self, fn, log_dir, delay: float = 0.0):
        self.fn, self.log_dir, self.delay = fn, str(log_dir), float(delay)

    def __call__(self, input_path, subject_dir, **kw):
        name = Path(subject_dir).name
        log = Path(self.log_dir, f"{name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.start")
        t0 = time.time()
        log.write_text(f"{t0}")
        time.sleep(self.delay)
        out = self.fn(input_path, subject_dir, **kw)
        log.write_text(f"{t0} {time.time()}")  # the call's interval, once it returned
        return out


def calls(log_dir) -> Counter:
    """Calls of a :class:`Counted` function so far, by SUBJECT."""
    return Counter(p.name.split(".")[0] for p in Path(log_dir).glob("*.start"))


def intervals(log_dir) -> list[tuple[int, float, float]]:
    """(pid, start, end) of every call that returned, in wall-clock seconds."""
    out = []
    for p in Path(log_dir).glob("*.start"):
        times = p.read_text().split()
        if len(times) == 2:
            out.append((int(p.name.split(".")[1]), float(times[0]), float(times[1])))
    return out


def callers(log_dir, subject: str) -> list[int]:
    """The pids of the processes that started ``subject``."""
    return [int(p.name.split(".")[1]) for p in Path(log_dir).glob(f"{subject}.*.start")]


class FlakyOnce:
    """A subject function that raises RuntimeError on its first call for each subject (a transient
    fault: the scheduler's ``retries`` must rerun it), then behaves as ``fn``."""

    def __init__(self, fn, flag_dir):
        self.fn, self.flag_dir = fn, str(flag_dir)

    def __call__(self, input_path, subject_dir, **kw):
        flag = Path(self.flag_dir, Path(subject_dir).name + ".failed-once")
        if not flag.exists():
            flag.touch()
            raise RuntimeError("transient fault injected by the test")
        return self.fn(input_path, subject_dir, **kw)


class SlowFor:
    """A subject function that sleeps ``delay`` s before fitting the subjects named in ``slow`` (the
    time-limit test), and behaves as ``fn`` for the others."""

    def __init__(self, fn, slow, delay: float):
        self.fn, self.slow, self.delay = fn, frozenset(slow), float(delay)

    def __call__(self, input_path, subject_dir, **kw):
        if Path(subject_dir).name in self.slow:
            time.sleep(self.delay)
        return self.fn(input_path, subject_dir, **kw)


@dataclasses.dataclass(frozen=True)
class Backend:
    """A subject function and the volumes it fits: the tests run once per backend.

    Attributes
    ----------
    name : str
    fn : callable
        The subject function (the run_subject contract).
    write_volume : callable
        ``write_volume(path, seed)``: write a valid input volume for ``fn`` at ``path``.
    """

    name: str
    fn: object
    write_volume: object


STANDIN = Backend("standin", standin_subject, write_volume)


def write_subject_volume(path, seed: int = 0) -> Path:
    """The bundled real T1 subject (2 x 3 x 2 mm voxels) with seeded Gaussian noise (1% of its range)."""
    from jaxmesh.volume import itk_subject_path, load_volume, save_nifti

    vol = load_volume(itk_subject_path())
    rng = np.random.default_rng(seed)
    data = np.asarray(vol.data, np.float32)
    data = data + rng.normal(0.0, 0.01 * float(np.ptp(data)), data.shape).astype(np.float32)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_nifti(path, data, vol.affine, dtype=np.float32)


def pipeline_subject(input_path, subject_dir, **kw) -> dict:
    """The real subject function (``jaxmesh.volume.pipeline.run_subject``), imported on the worker."""
    from jaxmesh.volume.pipeline import run_subject

    return run_subject(input_path, subject_dir, **kw)


#: The real pipeline on the bundled subject: the resume and worker-kill tests run on it too.
PIPELINE = Backend("pipeline", pipeline_subject, write_subject_volume)
