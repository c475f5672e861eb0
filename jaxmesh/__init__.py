"""jaxmesh: physics-based, statistically constrained medial deformable models in JAX.

An implementation of Hamarneh & McInerney, "Physics-Based Shape Deformations for
Medical Image Analysis" (SPIE Medical Imaging 2003). Coordinates are (row, col)
pixels throughout.
"""

# mesh generation from masks, rasterization, bundled data (issue 4)
from . import data as data

# Morphometry (issue 15): area, length, thickness profile, curvature, subdivisions
from . import morphometry as morphometry

# Hierarchical regional PCA of rest lengths (paper sec. 3.4, eq. 11-20), statistical actuation, model fit
from . import shape as shape

# From a T1 volume to the CC (issue 14): NIfTI geometry, mid-sagittal plane, slices, automatic init
from . import volume as volume

# Deformation operators and actuation (paper sec. 3.2-3.3, eq. 5-10), affine transforms (sec. 3.3)
from .actuation import actuate as actuate
from .fitting import DynamicConfig as DynamicConfig
from .fitting import FitConfig as FitConfig
from .fitting import GradientConfig as GradientConfig
from .fitting import ImageEnergyConfig as ImageEnergyConfig
from .fitting import ModelSchedule as ModelSchedule
from .fitting import OperatorSpec as OperatorSpec
from .fitting import PoseGridConfig as PoseGridConfig
from .fitting import SegmentInfo as SegmentInfo
from .fitting import Stage as Stage
from .fitting import fit_batch as fit_batch
from .fitting import fit_gradient as fit_gradient
from .fitting import segment as segment
from .fitting import segment_with_model as segment_with_model
from .forces import Drag as Drag
from .forces import RotationForce as RotationForce
from .forces import TranslationForce as TranslationForce
from .forces import UserForce as UserForce
from .forces import center_of_mass as center_of_mass
from .forces import kinetic_energy as kinetic_energy
from .forces import spring_energy as spring_energy
from .forces import spring_forces as spring_forces
from .forces import user_force as user_force
from .geometry import rotation_matrix as rotation_matrix
from .geometry import transform_points as transform_points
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
from .integrators import INTEGRATORS as INTEGRATORS
from .integrators import RK4 as RK4
from .integrators import Euler as Euler
from .integrators import ForwardEuler as ForwardEuler
from .integrators import ImplicitEuler as ImplicitEuler
from .integrators import Integrator as Integrator
from .integrators import Verlet as Verlet
from .io import load_mesh as load_mesh
from .io import save_mesh as save_mesh
from .mesh import Ladder as Ladder
from .mesh import Mesh as Mesh
from .mesh import SpringKind as SpringKind
from .mesh import make_mesh as make_mesh
from .meshing import mesh_from_mask as mesh_from_mask
from .meshing import rasterize as rasterize
from .morphometry import Measures as Measures
from .morphometry import measure as measure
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
from .pose import transform_by_forces as transform_by_forces
from .pose import translate_by_forces as translate_by_forces
from .shape import ModeBasis as ModeBasis
from .shape import RegionalModel as RegionalModel
from .shape import ShapeModel as ShapeModel
from .shape import load_model as load_model
from .shape import train_from_masks as train_from_masks
from .simulate import RestRamp as RestRamp
from .simulate import SimulationInfo as SimulationInfo
from .simulate import internal_forces as internal_forces
from .simulate import simulate as simulate
from .stability import NonFiniteError as NonFiniteError
from .stability import Status as Status
from .stability import max_stable_dt as max_stable_dt
from .stability import stability_bound as stability_bound
from .stability import stiffness_mode as stiffness_mode
from .templates import STRUCTURES as STRUCTURES
from .templates import arch as arch
from .templates import from_medial as from_medial
from .templates import ribbon as ribbon
from .transforms import transform_mask as transform_mask
from .transforms import transform_mesh as transform_mesh
from .version import __version__ as __version__
from .volume import Plane as Plane
from .volume import Slice as Slice
from .volume import Volume as Volume
from .volume import VolumeResult as VolumeResult
from .volume import detect_midsagittal_plane as detect_midsagittal_plane
from .volume import extract_slice as extract_slice
from .volume import load_volume as load_volume
from .volume import locate_cc as locate_cc
from .volume import resample_mask as resample_mask
from .volume import run_subject as run_subject
from .volume import save_nifti as save_nifti
from .volume import segment_volume as segment_volume

