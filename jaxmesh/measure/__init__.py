"""Corpus callosum morphometry from the medial model (area, length, thickness profile, curvature, subdivisions).

``measure(mesh_or_mask, pixel_mm=..., anterior="right")`` returns a :class:`Measures`; ``jaxmesh measure`` and
``jaxmesh report`` are the commands (:mod:`jaxmesh.measure.command`). See :mod:`jaxmesh.measure.morphometry` for
how each quantity is measured.
"""

from .morphometry import ANTERIOR as ANTERIOR
from .morphometry import DEFAULT_N_MEDIAL as DEFAULT_N_MEDIAL
from .morphometry import SCALAR_COLUMNS as SCALAR_COLUMNS
from .morphometry import THICKNESS_COLUMNS as THICKNESS_COLUMNS
from .morphometry import MeasureGeometry as MeasureGeometry
from .morphometry import Measures as Measures
from .morphometry import measure as measure
from .subdivisions import SCHEMES as SCHEMES
from .thickness import THICKNESS_METHODS as THICKNESS_METHODS
