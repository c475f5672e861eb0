"""Fitting a medial mesh to an image: one dispatcher (:func:`segment`) over three methods.

- :mod:`.common`: the options every fit shares, input checks, the image-energy terms, the pose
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
from .common import FitConfig as FitConfig
from .common import ImageEnergyConfig as ImageEnergyConfig
from .common import PoseGridConfig as PoseGridConfig
from .common import SegmentInfo as SegmentInfo
from .common import Stage as Stage
from .dynamic import DynamicConfig as DynamicConfig
from .gradient import PRESETS as PRESETS
from .gradient import GradientConfig as GradientConfig
from .gradient import OperatorSpec as OperatorSpec
from .gradient import fit_gradient as fit_gradient
from .gradient import preset_config as preset_config
from .model_dynamic import ModelSchedule as ModelSchedule
from .model_dynamic import segment_with_model as segment_with_model
from .segment import segment as segment

__all__ = [
    "DynamicConfig", "FitConfig", "GradientConfig", "ImageEnergyConfig", "ModelSchedule", "OperatorSpec", "PRESETS",
    "PoseGridConfig", "SegmentInfo", "Stage", "fit_batch", "fit_gradient", "preset_config", "segment",
    "segment_with_model",
]
