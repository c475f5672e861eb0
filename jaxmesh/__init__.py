"""jaxmesh: physics-based, statistically constrained medial deformable models in JAX.

An implementation of Hamarneh & McInerney, "Physics-Based Shape Deformations for
Medical Image Analysis" (SPIE Medical Imaging 2003). Coordinates are (row, col)
pixels throughout.
"""

# mesh generation from masks, rasterization, bundled data (issue 4)
from . import data as data

# Hierarchical regional PCA of rest lengths (paper sec. 3.4, eq. 11-20), statistical actuation, model fit
from . import shape_model as shape_model
from .fit import DynamicConfig as DynamicConfig
from .fit import SegmentInfo as SegmentInfo
from .fit import segment as segment
from .fit import transform_mask as transform_mask
from .forces import Drag as Drag
from .forces import RotationForce as RotationForce
from .forces import TranslationForce as TranslationForce
from .forces import UserForce as UserForce
from .forces import center_of_mass as center_of_mass
from .forces import kinetic_energy as kinetic_energy
from .forces import spring_energy as spring_energy
from .forces import spring_forces as spring_forces
from .forces import user_force as user_force
from .gradfit import GradientConfig as GradientConfig
from .gradfit import OperatorSpec as OperatorSpec
from .gradfit import fit_batch as fit_batch
from .gradfit import fit_gradient as fit_gradient
from .image import EdgeForce as EdgeForce
from .image import ImageField as ImageField
from .image import MedialRidgeForce as MedialRidgeForce
from .image import PolarityEdgeForce as PolarityEdgeForce
from .image import PolygonEdgeForce as PolygonEdgeForce
from .image import RegionForce as RegionForce
from .image import estimate_polarity as estimate_polarity
from .image import image_force as image_force
from .image import image_potential as image_potential
from .image import intensity_field as intensity_field
from .integrate import INTEGRATORS as INTEGRATORS
from .integrate import RK4 as RK4
from .integrate import Euler as Euler
from .integrate import ForwardEuler as ForwardEuler
from .integrate import ImplicitEuler as ImplicitEuler
from .integrate import Integrator as Integrator
from .integrate import NonFiniteError as NonFiniteError
from .integrate import RestRamp as RestRamp
from .integrate import SimulationInfo as SimulationInfo
from .integrate import Status as Status
from .integrate import Verlet as Verlet
from .integrate import internal_forces as internal_forces
from .integrate import max_stable_dt as max_stable_dt
from .integrate import simulate as simulate
from .integrate import stability_bound as stability_bound
from .integrate import stiffness_mode as stiffness_mode
from .io import load_mesh as load_mesh
from .io import save_mesh as save_mesh
from .mesh import Ladder as Ladder
from .mesh import Mesh as Mesh
from .mesh import SpringKind as SpringKind
from .mesh import make_mesh as make_mesh
from .meshing import mesh_from_mask as mesh_from_mask
from .meshing import rasterize as rasterize
from .model_fit import ModelSchedule as ModelSchedule
from .model_fit import segment_with_model as segment_with_model

# Deformation operators and actuation (paper sec. 3.2-3.3, eq. 5-10), affine transforms (sec. 3.3)
from .operators import actuate as actuate
from .operators import bend as bend
from .operators import bulge as bulge
from .operators import local_scale as local_scale
from .operators import medial_point as medial_point
from .operators import region_mask as region_mask
from .operators import scale as scale
from .operators import stretch as stretch
from .operators import taper as taper
from .pose import DeformationDrag as DeformationDrag
from .pose import RotationDrive as RotationDrive
from .pose import TranslationPulse as TranslationPulse
from .pose import rotate_by_forces as rotate_by_forces
from .pose import rotation_matrix as rotation_matrix
from .pose import transform_by_forces as transform_by_forces
from .pose import transform_mesh as transform_mesh
from .pose import transform_points as transform_points
from .pose import translate_by_forces as translate_by_forces
from .shape_model import ModeBasis as ModeBasis
from .shape_model import RegionalModel as RegionalModel
from .shape_model import ShapeModel as ShapeModel
from .shape_model import load_model as load_model
from .shape_model import train_from_masks as train_from_masks
from .templates import STRUCTURES as STRUCTURES
from .templates import arch as arch
from .templates import from_medial as from_medial
from .templates import ribbon as ribbon

__version__ = "0.1.0"
