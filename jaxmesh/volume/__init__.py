"""From a T1 volume to the corpus callosum: NIfTI geometry, the mid-sagittal plane, oblique slices,
automatic initialisation and the per-subject pipeline. World coordinates are mm, RAS+; slice pixels
are (row, col), superior up, anterior toward +col.
"""

from . import synth as synth
from .autoinit import AutoInit as AutoInit
from .autoinit import locate_cc as locate_cc
from .nifti import Volume as Volume
from .nifti import load_volume as load_volume
from .nifti import save_nifti as save_nifti
from .nifti import volume_from_array as volume_from_array
from .pipeline import VolumeResult as VolumeResult
from .pipeline import qc_figure as qc_figure
from .pipeline import run_subject as run_subject
from .pipeline import segment_volume as segment_volume
from .pipeline import subject_measures as subject_measures
from .plane import Plane as Plane
from .plane import detect_midsagittal_plane as detect_midsagittal_plane
from .plane import plane_angle_deg as plane_angle_deg
from .plane import plane_offset_mm as plane_offset_mm
from .slicing import Slice as Slice
from .slicing import extract_slice as extract_slice
from .slicing import resample_mask as resample_mask
from .subject import itk_brain_mask as itk_brain_mask
from .subject import itk_cc_reference as itk_cc_reference
from .subject import itk_landmark_plane as itk_landmark_plane
from .subject import itk_landmarks as itk_landmarks
from .subject import itk_reference_plane as itk_reference_plane
from .subject import itk_subject_info as itk_subject_info
from .subject import itk_subject_path as itk_subject_path
from .subject import mni_cc_reference as mni_cc_reference

__all__ = [
    "AutoInit", "Plane", "Slice", "Volume", "VolumeResult", "detect_midsagittal_plane", "extract_slice",
    "itk_brain_mask", "itk_cc_reference", "itk_landmark_plane", "itk_landmarks", "itk_reference_plane",
    "itk_subject_info", "itk_subject_path", "load_volume", "locate_cc", "mni_cc_reference", "plane_angle_deg",
    "plane_offset_mm", "qc_figure", "resample_mask", "run_subject", "save_nifti", "segment_volume",
    "subject_measures", "synth", "volume_from_array",
]
