"""Corpus callosum morphometry from the medial model (area, length, thickness profile, curvature, subdivisions).

``measure(mesh_or_mask, pixel_mm=..., anterior="right")`` returns a :class:`Measures`; its ``to_dict()`` is
``measures.json``, ``csv_row()`` / ``thickness_row()`` are a cohort CSV's columns (:data:`SCALAR_COLUMNS`,
:data:`THICKNESS_COLUMNS`), and :func:`write_measures` writes a subject's files. ``jaxmesh measure`` and
``jaxmesh report`` are the commands (:mod:`jaxmesh.morphometry.command`). See :mod:`jaxmesh.morphometry.measures` for
how each quantity is measured.
"""

from .figures import cohort_profile_figure as cohort_profile_figure
from .figures import qc_figure as qc_figure
from .figures import thickness_profile_figure as thickness_profile_figure
from .files import read_cohort as read_cohort
from .files import write_measures as write_measures
from .files import write_report as write_report
from .frame import AnatomicalFrame as AnatomicalFrame
from .frame import anatomical_frame as anatomical_frame
from .measures import ANTERIOR as ANTERIOR
from .measures import MAX_THICKNESS_MM as MAX_THICKNESS_MM
from .measures import SCALAR_COLUMNS as SCALAR_COLUMNS
from .measures import SHAPE_SIGMA_MM as SHAPE_SIGMA_MM
from .measures import THICKNESS_COLUMNS as THICKNESS_COLUMNS
from .measures import MeasureGeometry as MeasureGeometry
from .measures import Measures as Measures
from .measures import measure as measure
from .subdivisions import SCHEMES as SCHEMES
from .thickness import THICKNESS_METHODS as THICKNESS_METHODS

__all__ = [
    "ANTERIOR", "AnatomicalFrame", "MAX_THICKNESS_MM", "MeasureGeometry", "Measures", "SCALAR_COLUMNS", "SCHEMES",
    "SHAPE_SIGMA_MM", "THICKNESS_COLUMNS", "THICKNESS_METHODS", "anatomical_frame", "cohort_profile_figure",
    "measure", "qc_figure", "read_cohort", "thickness_profile_figure", "write_measures", "write_report",
]
