"""Fitting a medial mesh to an image: one dispatcher (:func:`segment`) over three methods.

- :mod:`.config`: the fits' options, composed of small parts, and the one table of their flat names;
- :mod:`.common`: input checks, the image-energy terms, the pose
  grid and the polarity rule, the typed :class:`Stage` and :class:`SegmentInfo` records;
- :mod:`.dynamic`: the paper's dynamics (pose grid, pose dynamics, deformation, relaxation);
- :mod:`.splenium`: the dynamic fit's last step, a refit with the start's splenium enlarged (eq. 6);
- :mod:`.model_dynamic`: the same with the shape model's projected deformation (sec. 3.4);
- :mod:`.gradient`: autodiff of the boundary energy through the static equilibrium (optax);
- :mod:`.batch`: many gradient fits in one compiled program;
- :mod:`.segment`: the dispatcher, the only module that knows every method.

To add a method, write its module beside these (importing :mod:`.common` and the layers
below), return ``(mask, mesh, SegmentInfo)``, and add it to :func:`segment`.
"""

from .batch import fit_batch as fit_batch
from .common import SegmentInfo as SegmentInfo
from .common import Stage as Stage
from .config import OPTIONS as OPTIONS
from .config import DynamicsConfig as DynamicsConfig
from .config import EndsConfig as EndsConfig
from .config import EnergyConfig as EnergyConfig
from .config import EquilibriumConfig as EquilibriumConfig
from .config import ModelConfig as ModelConfig
from .config import PoseConfig as PoseConfig
from .config import RelaxConfig as RelaxConfig
from .dynamic import DynamicConfig as DynamicConfig
from .gradient import PRESETS as PRESETS
from .gradient import GradientConfig as GradientConfig
from .gradient import OperatorSpec as OperatorSpec
from .gradient import OptimConfig as OptimConfig
from .gradient import fit_gradient as fit_gradient
from .gradient import preset_config as preset_config
from .model_dynamic import ModelSchedule as ModelSchedule
from .model_dynamic import segment_with_model as segment_with_model
from .segment import segment as segment

__all__ = [
    "OPTIONS", "PRESETS", "DynamicConfig", "DynamicsConfig", "EndsConfig", "EnergyConfig", "EquilibriumConfig",
    "GradientConfig", "ModelConfig", "ModelSchedule", "OperatorSpec", "OptimConfig", "PoseConfig", "RelaxConfig",
    "SegmentInfo", "Stage", "fit_batch", "fit_gradient", "preset_config", "segment", "segment_with_model",
]
