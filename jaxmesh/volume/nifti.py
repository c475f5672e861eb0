"""NIfTI volumes with their geometry: :class:`Volume` (voxels + affine) and :func:`load_volume`.

A :class:`Volume` always holds its voxels in the closest canonical (RAS+) order
(``nibabel.as_closest_canonical``): axis 0 runs left -> Right, axis 1 posterior ->
Anterior, axis 2 inferior -> Superior. Its ``affine`` maps a voxel index
``(i, j, k)`` to the *input's* world (scanner) coordinates in mm, so anything
computed in world mm (a plane, a slice, a mask) overlays the input file in any
viewer. Reorienting only permutes and flips the voxel axes; the world is never
changed, and the input file is only read.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

__all__ = ["NIFTI_SUFFIXES", "Volume", "load_volume", "save_nifti", "volume_from_array"]

#: File types :func:`load_volume` reads.
NIFTI_SUFFIXES = (".nii", ".nii.gz")


def _suffix(path: Path) -> str:
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


@dataclasses.dataclass(frozen=True, eq=False)
class Volume:
    """A 3-D scalar image in canonical (RAS+) voxel order, with the affine to world mm.

    Attributes
    ----------
    data : (I, J, K) float32
        Voxel values; axis 0 toward Right, 1 toward Anterior, 2 toward Superior.
    affine : (4, 4) float64
        ``[x, y, z, 1] = affine @ [i, j, k, 1]``: voxel index to world mm (RAS+).
    source : str or None
        Where the voxels came from (a path), for messages and provenance.

    Raises
    ------
    ValueError
        If ``data`` is not 3-D, holds NaN/inf, or the affine is not a finite,
        invertible 4x4 matrix.
    """

    data: np.ndarray
    affine: np.ndarray
    source: str | None = None

    def __post_init__(self):
        data = np.asarray(self.data)
        name = self.source or "volume"
        if data.ndim != 3 or min(data.shape) < 2:
            raise ValueError(f"{name} has shape {data.shape}: a 2-D image where a 3-D volume is needed; "
                             "pass a 3-D T1 volume (use 'jaxmesh segment' for one slice)")
        if not np.issubdtype(data.dtype, np.number) and data.dtype != bool:
            raise ValueError(f"{name} has non-numeric voxels ({data.dtype}); pass a scalar T1 volume")
        data = data.astype(np.float32, copy=False)
        bad = int(np.count_nonzero(~np.isfinite(data)))
        if bad:
            raise ValueError(f"{name} has {bad} NaN/inf voxels; fill or mask them (e.g. set them to 0) first")
        a = np.asarray(self.affine, np.float64)
        if a.shape != (4, 4) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} has affine of shape {a.shape} or with NaN/inf; pass a finite 4x4 affine")
        det = float(np.linalg.det(a[:3, :3]))
        if not abs(det) > 1e-6:
            raise ValueError(f"{name} has a singular affine (determinant {det:.3g}): its voxels have no position "
                             "in mm; fix the header's sform/qform (voxel sizes must be nonzero)")
        data.setflags(write=False)
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "affine", a)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.data.shape)

    @property
    def voxel_mm(self) -> np.ndarray:
        """(3,) voxel sizes along the three voxel axes, mm."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def extent_mm(self) -> np.ndarray:
        """(3,) field of view along the three voxel axes, mm."""
        return self.voxel_mm * np.asarray(self.shape)

    def to_world(self, ijk) -> np.ndarray:
        """Voxel indices ``(..., 3)`` to world mm ``(..., 3)``."""
        ijk = np.asarray(ijk, np.float64)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def to_voxel(self, xyz) -> np.ndarray:
        """World mm ``(..., 3)`` to (fractional) voxel indices ``(..., 3)``."""
        inv = np.linalg.inv(self.affine)
        xyz = np.asarray(xyz, np.float64)
        return xyz @ inv[:3, :3].T + inv[:3, 3]

    def sample(self, xyz, *, order: int = 1, cval: float = 0.0) -> np.ndarray:
        """Values at world points ``(..., 3)`` mm (trilinear by default; ``cval`` outside the volume)."""
        from scipy import ndimage as ndi

        xyz = np.asarray(xyz, np.float64)
        ijk = self.to_voxel(xyz.reshape(-1, 3))
        out = ndi.map_coordinates(self.data, ijk.T, order=order, mode="constant", cval=cval, prefilter=order > 1)
        return out.reshape(xyz.shape[:-1]).astype(np.float32)

    def world_corners(self) -> np.ndarray:
        """(8, 3) world mm of the outer corners of the voxel grid (voxel centres -0.5 .. n-0.5)."""
        lo, hi = -0.5, np.asarray(self.shape) - 0.5
        c = np.array([[a, b, d] for a in (lo, hi[0]) for b in (lo, hi[1]) for d in (lo, hi[2])])
        return self.to_world(c)

    def center_mm(self) -> np.ndarray:
        """(3,) world mm of the grid's centre."""
        return self.to_world((np.asarray(self.shape) - 1) / 2.0)


def volume_from_array(data, affine, *, source=None) -> Volume:
    """A :class:`Volume` from voxels in any orientation and their affine (reoriented to RAS+).

    Parameters
    ----------
    data : (I, J, K) array
    affine : (4, 4) array
        Voxel index to world mm, as in a NIfTI header.
    """
    import nibabel

    a = np.asarray(affine, np.float64)
    probe = Volume(np.zeros((2, 2, 2), np.float32), a, source)  # checks the affine before nibabel sees it
    del probe
    img = nibabel.Nifti1Image(np.asarray(data, np.float32), a)
    can = nibabel.as_closest_canonical(img)
    return Volume(np.asarray(can.dataobj, np.float32), can.affine, source)


def load_volume(path) -> Volume:
    """Read a NIfTI T1 volume (.nii or .nii.gz) with its geometry, reoriented to RAS+.

    Parameters
    ----------
    path : str or Path
        The file; it is only read.

    Returns
    -------
    Volume
        Canonical (RAS+) voxels, float32, and the affine to the input's world mm.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If it is not a readable NIfTI file, is 2-D (or 4-D with several volumes),
        holds NaN voxels, is constant or empty, or has a singular affine.

    Examples
    --------
    >>> import jaxmesh as jm
    >>> vol = jm.load_volume(jm.volume.itk_subject_path())      # doctest: +SKIP
    >>> vol.shape, vol.voxel_mm                                   # doctest: +SKIP
    ((128, 62, 128), array([2., 3., 2.]))
    """
    import nibabel

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"volume file {str(path)!r} does not exist; check the path")
    if path.is_dir():
        raise ValueError(f"{str(path)!r} is a folder; pass a NIfTI file (.nii or .nii.gz)")
    if _suffix(path) not in NIFTI_SUFFIXES:
        raise ValueError(f"{str(path)!r} is not a NIfTI file (suffix {_suffix(path)!r}); pass a .nii or .nii.gz "
                         "T1 volume (convert DICOM with dcm2niix)")
    try:
        img = nibabel.load(str(path))
        header_affine = np.asarray(img.affine, np.float64)
        shape = tuple(img.shape)
    except Exception as e:  # noqa: BLE001 - any reader failure means the file is not NIfTI
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{str(path)!r} is not a readable NIfTI file ({msg}); pass a .nii or .nii.gz T1 volume") \
            from e
    if len(shape) == 4 and shape[3] == 1:
        shape = shape[:3]
    if len(shape) == 4:
        raise ValueError(f"{str(path)!r} is 4-D with {shape[3]} volumes; pass one 3-D T1 volume")
    if len(shape) != 3 or min(shape) < 2:
        raise ValueError(f"{str(path)!r} has shape {shape}: a 2-D image where a 3-D volume is needed; pass a 3-D "
                         "T1 volume (use 'jaxmesh segment' for one slice)")
    Volume(np.zeros((2, 2, 2), np.float32), header_affine, str(path))  # singular affine: fail before reading voxels
    try:
        data = np.asarray(img.dataobj, dtype=np.float32).reshape(shape)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"cannot read the voxels of {str(path)!r} ({e}); the file may be truncated") from e
    vol = volume_from_array(data, header_affine, source=str(path))
    lo, hi = float(vol.data.min()), float(vol.data.max())
    if not hi > lo:
        raise ValueError(f"{str(path)!r} is constant (every voxel is {lo:g}): there is no image in it; pass a T1 "
                         "head volume")
    return vol


def save_nifti(path, data, affine, *, dtype=None) -> Path:
    """Write ``data`` with ``affine`` as NIfTI (.nii or .nii.gz), atomically (temp file then ``os.replace``).

    Parameters
    ----------
    path : str or Path
    data : (I, J, K) array
    affine : (4, 4) array
        Voxel index to world mm; stored as both sform and qform (code 1, scanner).
    dtype : numpy dtype or None
        On-disk type (default: ``data``'s).
    """
    import gzip

    import nibabel

    from jaxmesh.io import atomic_write

    path = Path(path)
    if _suffix(path) not in NIFTI_SUFFIXES:
        raise ValueError(f"{str(path)!r} must end in .nii or .nii.gz")
    arr = np.asarray(data if dtype is None else np.asarray(data).astype(dtype))
    img = nibabel.Nifti1Image(arr, np.asarray(affine, np.float64))
    img.set_sform(np.asarray(affine, np.float64), code=1)
    img.set_qform(np.asarray(affine, np.float64), code=1)
    raw = img.to_bytes()
    if _suffix(path) == ".nii.gz":
        raw = gzip.compress(raw, compresslevel=6, mtime=0)
    with atomic_write(path, "wb") as f:
        f.write(raw)
    return path
