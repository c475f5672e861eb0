"""jaxmesh: physics-based, statistically constrained medial deformable models in JAX.

An implementation of Hamarneh & McInerney, "Physics-Based Shape Deformations for Medical Image Analysis"
(SPIE Medical Imaging 2003). Coordinates are (row, col) pixels throughout.

The top level holds what a notebook needs first (``__all__``, 40 names): the mesh and its dynamics
(eq. 1-4), the forces a user adds, the operators (eq. 5-10) and actuation, meshes from masks, the shape
model (eq. 11-20), the fits, and the volume-to-measures path. Everything else lives in its subpackage,
each with its own ``__all__``: :mod:`jaxmesh.forces`, :mod:`jaxmesh.integrators`, :mod:`jaxmesh.stability`,
:mod:`jaxmesh.operators`, :mod:`jaxmesh.pose`, :mod:`jaxmesh.templates`, :mod:`jaxmesh.geometry`,
:mod:`jaxmesh.transforms`, :mod:`jaxmesh.image`, :mod:`jaxmesh.meshing`, :mod:`jaxmesh.shape`,
:mod:`jaxmesh.fitting`, :mod:`jaxmesh.volume`, :mod:`jaxmesh.morphometry`, :mod:`jaxmesh.data`
(``jaxmesh.simulate`` is the function; its module's other names are imported from it:
``from jaxmesh.simulate import RestRamp, SimulationInfo``).
"""


# the subpackages and modules, importable as jaxmesh.NAME
from . import actuation as actuation
from . import data as data
from . import fitting as fitting
from . import forces as forces
from . import geometry as geometry
from . import image as image
from . import integrators as integrators
from . import io as io
from . import mesh as mesh
from . import meshing as meshing
from . import metrics as metrics
from . import morphometry as morphometry
from . import operators as operators
from . import phantoms as phantoms
from . import pose as pose
from . import shape as shape
from . import stability as stability
from . import templates as templates
from . import transforms as transforms
from . import volume as volume

# the top level
from .actuation import actuate as actuate
from .fitting import DynamicConfig as DynamicConfig
from .fitting import GradientConfig as GradientConfig
from .fitting import SegmentInfo as SegmentInfo
from .fitting import fit_batch as fit_batch
from .fitting import segment as segment
from .forces import RotationForce as RotationForce
from .forces import TranslationForce as TranslationForce
from .forces import UserForce as UserForce
from .image import image_force as image_force
from .image import image_potential as image_potential
from .io import load_mesh as load_mesh
from .io import save_mesh as save_mesh
from .mesh import Mesh as Mesh
from .mesh import SpringKind as SpringKind
from .meshing import mesh_from_mask as mesh_from_mask
from .meshing import rasterize as rasterize
from .morphometry import Measures as Measures
from .morphometry import measure as measure
from .operators import bend as bend
from .operators import bulge as bulge
from .operators import local_scale as local_scale
from .operators import scale as scale
from .operators import stretch as stretch
from .operators import taper as taper
from .shape import ShapeModel as ShapeModel
from .shape import load_model as load_model
from .simulate import simulate as simulate
from .stability import NonFiniteError as NonFiniteError
from .stability import max_stable_dt as max_stable_dt
from .templates import ribbon as ribbon
from .transforms import transform_mask as transform_mask
from .version import __version__ as __version__
from .volume import load_volume as load_volume
from .volume import segment_volume as segment_volume

__all__ = [
    "data", "fitting", "meshing", "morphometry", "shape", "volume",
    "Mesh", "SpringKind", "ribbon", "simulate", "max_stable_dt", "NonFiniteError",
    "UserForce", "RotationForce", "TranslationForce", "image_force", "image_potential",
    "bulge", "stretch", "local_scale", "bend", "taper", "scale", "actuate",
    "mesh_from_mask", "rasterize", "transform_mask", "save_mesh", "load_mesh",
    "ShapeModel", "load_model",
    "segment", "DynamicConfig", "GradientConfig", "SegmentInfo", "fit_batch",
    "load_volume", "segment_volume", "measure", "Measures",
]
