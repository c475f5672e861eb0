"""The one declaration of which images may tune a default (dev) and which are only reported (test).

Usage::

    from splits import cases, start_mask, model_for

Every experiment that reports a number builds its cases here, and every tuned constant of
jaxmesh names the dev data it was tuned on (:data:`TUNED`, copied into docs/results.md). Nothing in
the test split has been looked at while choosing a default.

**Dev** (may tune a default): the MNI152 slices x = 0, 3, 6 mm (the slices the defaults of
earlier issues were measured on), phantom seeds 100..107 (seed 101 tuned the polarity margin)
and the phantom population of seed 300 (training shapes), with perturbations of them; and the warp
probes (:func:`warp_probe`): phantom seeds 108..171 and 172..299, warped.

**Test** (reported only): the MNI152 slices x = 1, 2, 4, 5 mm at 1 mm and x = 2, 5 at 2 mm,
phantom seeds 1000..1011 (never used before this split), and perturbations of them: noise,
a bias field, blur, rotation by 10 degrees, scaling by 0.8 (a 1.25 mm pixel), contrast
inversion, a mirrored slice (anterior on the left) and a smooth warp of the anatomy (a
subject-like shape outside any model's span), and the real subject bundled with jaxmesh (the
Insight Toolkit's T1 head, :mod:`jaxmesh.volume.subject`) on its reference mid-sagittal plane at
1 mm, against its CC reference. The MNI slices are near-duplicates of one average brain, so the
test split leans on the phantoms, the perturbations and the real subject; more real subjects join
it with one line each (:data:`EXTRA_TEST`).

**Starts** never read the case's reference (:func:`start_mask`): another shape, placed by a rule
blind to the answer, then moved by a fixed offset in the image frame (in mm, so the same start
on any pixel size). MNI: the reference of slice x = 3 mm (dev; x = 0 for the x = 3 case itself),
which lies where every bundled slice's CC lies; phantoms: the mean-shape phantom
(``cc_phantom(seed, vary=False)``) at its default place, the image centre; an extra case: its
own ``template``, or the mean-shape phantom at the image centre; the real subject: the automatic
initialisation (``jm.volume.locate_cc``, the MNI template's CC registered to the slice by intensity). A
geometric perturbation of the frame (rotation, scaling, mirroring) moves the template with the
image; a warp of the anatomy and the intensity perturbations leave it. Near: (2, 2) mm, +3 degrees, 0.95x; far:
(-4, -8) mm, +6 degrees, 0.9x. Each table reports the starts' own Dice.

**Shape models** (``--training-masks``) are trained on dev references only (:func:`training_masks`):
for an MNI case the dev slices other than its own, for a phantom the dev population, for an
extra case all of them.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import Any

import numpy as np
from scipy import ndimage as ndi
from skimage.filters import gaussian
from skimage.transform import rescale, rotate

import jaxmesh as jm
from jaxmesh import data

#: The dev and test base images.
DEV_MNI = (0, 3, 6)
TEST_MNI = (1, 2, 4, 5)
DEV_MNI_2MM = (0, 3)
TEST_MNI_2MM = (2, 5)
DEV_PHANTOMS = tuple(range(100, 108))
#: Dev phantoms of the warp probe (:func:`warp_probe`): seeds in no other split, warped, near and far starts;
#: a wider look at thin and curled subjects than the dev split's eight seeds (``relax_shear_ks`` was chosen on it).
PROBE_PHANTOMS = tuple(range(108, 172))
#: A second, larger dev warp probe (:func:`warp_probe` ``(2)``): seeds 172..299, in no other split either
#: (the dynamic fit's ``sigmas`` were chosen on both probes and the dev split).
PROBE2_PHANTOMS = tuple(range(172, 300))
TEST_PHANTOMS = tuple(range(1000, 1012))
#: Training shapes of the phantom shape model (dev): ``phantom_population(N_TRAIN_PHANTOMS, seed=300)``.
TRAIN_PHANTOM_SEED, N_TRAIN_PHANTOMS = 300, 40
#: The MNI slice whose reference is the start's shape (x = 0 for the x = 3 case itself).
TEMPLATE_SLICE = 3

PERTURBATIONS = ("none", "noise", "bias", "blur", "rotate", "scale", "invert", "mirror", "warp")
#: Perturbations that change the image frame: the start's template moves with the image.
FRAME = ("rotate", "scale", "mirror")
STARTS = {
    "near": dict(translation_mm=(2.0, 2.0), angle_deg=3.0, scale=0.95),
    "far": dict(translation_mm=(-4.0, -8.0), angle_deg=6.0, scale=0.9),
}

#: A real subject joins the test split with one line here: ``(name, image, reference, pixel_mm)`` or a
#: dict with ``template`` (a start shape in the image frame, e.g. the automatic initialisation).
EXTRA_TEST: list = []

#: Every tuned constant of the fits, with the dev data it was tuned on (the README prints this table).
#: "dev small": MNI x = 0, 3, 6 unperturbed, mirrored, warped (x = 0 also scaled), at 1 and 2 mm, and
#: phantoms 100..103 unperturbed, mirrored and warped, near and far starts (46 fits per setting).
TUNED = {
    "POLARITY_MARGIN = 0.15 (fitting/common.py)": "every dev case and start: the gap between the estimate "
                                                  "right (other polarity never lower) and wrong (>= 31% lower)",
    "GRID_PER_EDGE = 1 (fitting/common.py)": "every dev case and start: the same grid pose as at 2 per edge on "
                                             "114 of 116",
    "EnergyConfig.k_reg = 0.2 (was 0.05)": "dev small: dynamic mean Dice 0.933 -> 0.954 (0.1, 0.2, 0.3, 0.5 "
                                                "tried on the hard cases); 0.35 for the dynamic fit, on every "
                                                "dev case and start: mean Dice 0.9519 -> 0.9540, worst 0.822 -> "
                                                "0.843, but the MNI x = 0, 3, 6 area bias (near starts, "
                                                "experiments/measure_accuracy.py) +11.5 / +11.8 / +7.9 % -> "
                                                "+12.0 / +13.8 / +9.2 %, so not taken (the trial compared with "
                                                "+10.8 / +9.6 / +6.2 %, a table left from older code)",
    "EnergyConfig.spacing = 2.0 (was 1.0)": "dev small: the same Dice (dynamic 0.9535 / 0.9538, gradient "
                                                 "0.9194 / 0.9193), fewer samples",
    "EnergyConfig sigmas, k_ext": "MNI x = 0..6 (issues 4-5, before this split)",
    "MIN_SIGMA = 1.0 px (fitting/config.py)": "dev MNI x = 0, 3 at 2 mm: at 0.5 px the relaxation gained energy "
                                              "at every dt",
    "PoseConfig shift, shift_step, angles, scales, pose_steps": "MNI x = 0, 3, 6 (earlier issues); pose_steps "
                                                                    "= 0 lowered dev small 0.9535 -> 0.9488",
    "PoseConfig.grid_sigma = 4.0 (coarse pose grid; was sigmas[0] = 3)": "every dev case and start, mean / "
        "worst Dice: dynamic 0.9519 / 0.822 -> 0.9538 / 0.850, + model 0.9566 / 0.878 -> 0.9578 / 0.919, gradient "
        "0.9475 / 0.824 -> 0.9491 / 0.838, + model 0.9545 / 0.798 -> 0.9566 / 0.877; the MNI Dice and area bias "
        "unchanged (+6.78 -> +6.79 %); 5 and 6 px lost MNI x = 3 at 2 mm (0.28); the whole pose at 4 px (sigmas "
        "(4, 2, 1)) lowered the MNI mean 0.9388 -> 0.9364 and lost MNI x = 6 at 4.5 px (0.66)",
    "PoseConfig.stretches = (1.0, 1.3) (axial stretches of the start the pose grid tries)": "every dev case "
        "and start, mean / worst Dice: dynamic 0.9538 / 0.850 -> 0.9576 / 0.909, gradient 0.9491 / 0.838 -> 0.9559 "
        "/ 0.895 (the phantoms' genu hooks, longer than the start's); picked from full fits of every dev case at "
        "stretches 1.0, 1.1, 1.2 and 1.3 (the grid's energy choosing among (1.0, 1.1, 1.2, 1.3): 0.9580 / 0.907, "
        "(1.0, 1.2): 0.9575 / 0.907, (1.0, 1.3): 0.9581 / 0.909), one more grid per fit (about +0.03 s); more "
        "relaxation rounds (5, 8) or a first relaxation round at 2 px instead gained the phantoms 0.003-0.005 and "
        "lost the MNI slices up to 0.004",
    "DynamicsConfig.steps = 150, RelaxConfig bound = 0.3, ks, rounds": "dev small (steps 150 / 250 / 400: "
                                                                             "0.9538 / 0.9539 / 0.9540; bound 0.2 / "
                                                                             "0.3 / none; 2 or 3 rounds)",
    "RelaxConfig.shear_ks = 0.1 (the dynamic fit's; None for the gradient fit)": "the warp probe "
        "(phantoms 108..171 warped, near and far, 128 fits), mean / worst Dice: relax_ks 0.3 for every spring "
        "0.9505 / 0.829; shear 0.1 0.9567 / 0.836, shear 0.03 0.9580 / 0.822, every spring 0.15 0.9568 / 0.832, "
        "thickness 0.15 0.9521 / 0.832, axial springs 0.15 0.9505 / 0.828, 5 rounds 0.9539 / 0.836; every dev "
        "case and start (116 fits): dynamic 0.9576 / 0.910 -> 0.9582 / 0.904 (MNI 0.9382 -> 0.9354, MNI area "
        "+8.2 -> +8.5 %, phantoms 0.9694 -> 0.9721), + model 0.9579 / 0.921 -> 0.9581 / 0.922, gradient 0.9558 / "
        "0.897 -> 0.9545 / 0.897 (so not for the gradient fit)",
    "EnergyConfig.sigmas = (3.5, 2.0, 1.0) (was (3, 2, 1); the gradient fit keeps (3, 2, 1))": "mean / worst "
        "Dice, sigmas (3, 2, 1) / (3.5, 2, 1) / (4, 2, 1): every dev case and start (116 fits) 0.9582 / 0.904, "
        "0.9586 / 0.924, 0.9574 / 0.901 (MNI 0.9354, 0.9364, 0.9339); warp probe 1 (128 fits) 0.9567 / 0.836, "
        "0.9580 / 0.867, 0.9587 / 0.875; warp probe 2 (phantoms 172..299 warped, 256 fits) 0.9571 / 0.662, "
        "0.9609 / 0.840, 0.9610 / 0.866 (phantom 273: at 3 px the pose dynamics shrank the start to 0.77x onto "
        "the arch and missed the splenium; its final energy was lower than the right fit's); no pose dynamics "
        "(pose_steps 0) 0.9570 / 0.883, 0.9573 / 0.838, 0.9584 / 0.837; + model at (4, 2, 1) 0.9581 / 0.921 "
        "(0.9581 / 0.922 at (3, 2, 1))",
    "RelaxConfig.k_reg = None (the closing relaxation's region strength: k_reg)": "the thick-splenium "
        "probe (phantoms 108..147 with 16 and 19 px splenia, warped, 160 fits) and every dev case and start (116 "
        "fits), mean / worst Dice, `python experiments/dev_probe.py --set thick --override relax_k_reg=V` (and "
        "`--set dev`): None (0.2) 0.9467 / 0.779 and 0.9586 / 0.924 (MNI 0.9364, area +8.6 %); 0.8: 0.9608 / "
        "0.816 and 0.9568 / 0.891 (MNI 0.9299, area +13.3 %: the outline leaks below the splenium at x = 6), so "
        "not taken. Before the splenium refit (the splenium_scale row), nothing else "
        "tried closed the probe without costing the MNI slices: relax_ks 0.15 0.9532 / 0.789, relax_rounds 5 "
        "0.9523 / 0.782, k_reg 0.35 0.9534 / 0.801, sigmas (4, 2, 1) 0.9492 / 0.794, stretches (1, 1.15, 1.3) "
        "0.9466 / 0.779; a start thickened 1.6x as one more grid candidate (a scratch trial, not in jaxmesh) "
        "0.9591 / 0.806, but the grid chose it on the MNI slices (dev 0.9044 / 0.564, MNI area +63 %); relax_bound "
        "None 0.9475 / 0.787 (the bound does not bind: the outline stops inside the bulb); the relaxation at 0.8 "
        "only where the default outline runs along a weak edge (|grad I_1| < 0.15 of the contrast) for over 10 % "
        "of its length (a scratch trial) 0.9574 / 0.790, dev 0.9579 / 0.891 (MNI 0.9345: MNI outlines have such "
        "stretches too). The gradient fit misses the same bulbs (0.9484 / 0.721)",
    "DynamicsConfig.dt = 0.1 (kept; 0.05 tried for the dynamic fit)": "mean / worst Dice, dt 0.1 / 0.05: every "
        "dev case and start (116 fits) 0.9586 / 0.924, 0.9584 / 0.925 (MNI 0.9364, 0.9365), and side by side in "
        "that run (`python experiments/dev_probe.py --override dt=0.05 --against-defaults`) a median time ratio "
        "0.05 / 0.1 of 1.003, fit by fit (the speed/accuracy table, which times one configuration after another, "
        "reads 0.215 / 0.248 s); "
        "warp probe 1 0.9580 / 0.867, 0.9573 / 0.872; warp probe 2 0.9609 / 0.840, 0.9603 / 0.842; the thick "
        "probe 0.9467 / 0.779, 0.9477 / 0.788; + model on dev 0.9581 / 0.922, 0.9582 / 0.921; the gradient fit's "
        "relaxation on dev 0.9558 / 0.897, 0.9553 / 0.894. No column moves by more than 0.01, so not changed",
    "EndsConfig.splenium_scale = 1.4 (the splenium refit, jaxmesh/fitting/splenium.py)":
        "the thick-splenium probe (160 fits) and every dev case and start (116 fits), mean / worst Dice, `python "
        "experiments/dev_probe.py --set thick --override splenium_scale=V` (and `--set dev`): None 0.9467 / 0.779 and"
        " 0.9586 / 0.924 (MNI 0.9364, phantoms 0.9722); 1.25 0.9628 / 0.779 (thick only); 1.4 0.9665 / 0.920 and "
        "0.9582 / 0.924 (MNI 0.9364, phantoms 0.9715); 1.5 0.9667 / 0.922 and 0.9576 / 0.808 (MNI 0.9336); 1.6 0.9667"
        " / 0.923 and 0.9515 / 0.774 (MNI 0.9172, area +14.3 %: the enlarged splenium stays in the white matter below"
        " it), so 1.4, the largest that leaves the dev MNI slices as they were. At 1.4: warp probe 1 0.9580 / 0.867 "
        "-> 0.9586 / 0.867, warp probe 2 0.9609 / 0.840 -> 0.9621 / 0.913 (phantom 273 mended), + model on dev 0.9581"
        " / 0.922 -> 0.9579 / 0.920, + model on the thick probe 0.9504 / 0.672 -> 0.9655 / 0.672 (phantom 127: the "
        "model's pose shrinks onto the body, and the refit from that pose has a higher energy). Side by side on dev "
        "(`--override splenium_scale=null --against-defaults`): median time ratio without / with the refit 0.702 "
        "(0.174 / 0.252 s per fit). Tried and not taken (scratch trials, not in jaxmesh): enlarging the fitted mesh "
        "and only relaxing it (thick 0.9653 / 0.866, dev 0.9555 / 0.867, MNI 0.9276: it keeps leaks below the "
        "splenium); refitting only when the fitted splenium's cap lies on a weak edge (the cap's edge strength over "
        "the outline's median: 0.46-1.02 on the thick probe, 0.84-1.13 on dev MNI, no threshold separates the "
        "failures); the start with either end enlarged as more pose-grid candidates, the lowest grid energy kept "
        "(thick 0.9624 / 0.875, dev MNI 0.9149: the grid chose them on MNI x = 6)",
    "OptimConfig.stages = (('shape', 30),)": "dev small: pose from the grid and pose dynamics, then the shape "
                                                "(0.953 with a model, 0.950 without; re-fitting the pose at finer "
                                                "sigma: 0.928 / 0.919)",
    "OptimConfig lr_*, energy_rtol, prior_weight; EquilibriumConfig.eps": "MNI x = 0, 3, 6 (earlier issues)",
    "EquilibriumConfig.newton_tol = 1e-3, newton_iters = 8": "float32 force residuals of the MNI x = 0 mesh "
                                                          "(3e-4 to 9e-4 after warm-started Newton)",
    "ModelSchedule.relax = 'bounded'": "dev small: 0.9528 against 0.9517 for 'settle'",
    "ModelSchedule project_every, model_levels = (0,)": "MNI x = 0 with the model of x = 1..6 "
                                                        "(results/pca/segment.md)",
    "ModelSchedule.rounds = 4 (was 10; projections per sigma, project_every = 40)": "+ model, mean / worst Dice "
        "and the median time ratio to 10 rounds, fit by fit in one run, rounds 10 / 4 / 3: every dev case and "
        "start (116 fits) 0.9578 / 0.919, 0.9575 / 0.922 (0.83x), 0.9578 / 0.923 (0.80x), 2 rounds 0.9585 / 0.925 "
        "(0.80x); the thick probe (160 fits) 0.9655 / 0.672, 0.9683 / 0.947 (0.83x), 0.9680 / 0.943; warp probe 2 "
        "0.9632 / 0.799, 0.9631 / 0.825 (0.84x), 0.9628 / 0.822; warp probe 1 0.9638 / 0.940, 0.9634 / 0.942 "
        "(0.82x), 0.9633 / 0.943. Past 3-4 rounds the projections no longer move the fit; the closing bounded "
        "relaxation does the rest. 4, not 3 or 2: the same speed within 0.03x, one more round of margin",
    "ANTERIOR_MARGIN = 0.1 (fitting/orientation.py)": "dev references and starts (1 and 2 mm, as given and "
                                                      "mirrored): end-thickness ratios 1.21-2.1 at 1 mm, 0.98-1.02 "
                                                      "on the 2 mm far starts",
    "ModelConfig.start_thickness = 'standard' (fitting/start.py: the init's axis, the MNI x = 0 CC's thickness)":
        "every dev case and start (116 fits, `python experiments/dev_probe.py --set dev --override "
        "start_thickness=...`), mean / worst Dice: dynamic 'init' 0.9582 / 0.924 (MNI 0.9364, phantoms 0.9715), "
        "'standard' 0.9504 / 0.923 (MNI 0.9340, phantoms 0.9604: the phantoms' near and far starts are their own "
        "mean shape, of their own thickness); gradient 'init' 0.9556 / 0.897, 'standard' 0.9292 / 0.794. "
        "The six reasonable starts of spread_starts on the dev MNI slices and phantoms 100..107 (13 cases), worst "
        "area spread / min Dice: dynamic 'init' 43.9-195 % on the MNI slices (x = 6: Dice 0.535), 'standard' "
        "5.6 % / 0.918 (one case over 4 %). Tried and not kept: the init's thickness clipped to within 1.3x of the "
        "standard (dynamic 0.9562 on dev, but a 1.3x thick start leaked at MNI x = 6: Dice 0.469); relax_bound 0.5 "
        "(0.9518), relax_rounds 5 (0.9496) with the standard start",
    "EnergyConfig.sigmas = (3.5, 2, 1) for the gradient fit too, and its splenium refit": "with the standard start, "
        "every "
        "dev case and start: gradient 0.9292 / 0.794 (9 fits below 0.85) -> sigmas (3.5, 2, 1) and the refit "
        "0.9417 / 0.829 (1 below 0.85); bulge operators at 4 stations, a deformation stage before the relaxation, "
        "relax_shear_ks 0.1, relax_rounds 6 and relax_bound 0.6 did not help (six failing phantom and MNI cases)",
    "SHAPE_SIGMA_MM = 2.0 (morphometry/measures.py: the shape outline of the ends and the midline)": "20 poses "
        "of MNI152 at 2 mm (dev), the fitted meshes measured with the outline as the mesh polygon / smoothed by "
        "1, 2, 3 mm / a periodic spline through the nodes: bending angle SD 2.94 / 1.82 / 1.00 / 0.54 / 0.73 deg, "
        "profile r min 0.887 / 0.920 / 0.971 / 0.981 / 0.968, straight length CV 0.54 / 0.41 / 0.28 / 0.20 / 0.24 "
        "%; 2 mm (the spacing of a fitted mesh's boundary nodes): the ends move smoothly, and the cap of a 6 mm "
        "end is rounded by 0.3 mm",
    "EndsConfig.genu_scale = None (fitting/splenium.py: refit_genu, off)": "every dev case and start (116 "
        "fits, `python experiments/dev_probe.py --set dev --override genu_scale=...`), mean / worst Dice: dynamic "
        "None 0.9504 / 0.923, 1.4 0.9539 / 0.923 (phantoms 0.9604 -> 0.9661, MNI 0.9340 both), 1.7 0.9530; "
        "gradient None 0.9417 / 0.829, 1.4 0.9426 / 0.862. Seconds per fit, median over the first 12 cases' 24 "
        "fits, side by side (`--against-defaults --limit 12`): dynamic 0.251 vs 0.202, gradient 0.277 vs 0.208, "
        "over the 0.25 s per slice target; off until that is paid for",
    "jaxmesh/data/confidence.json (morphometry/confidence.py)": "fitted by experiments/confidence.py on the dev "
        "fits with induced failures; validated there by leaving each base case out (results/confidence)",
}


@dataclasses.dataclass
class Case:
    """One image of a split: the image, its reference, its pixel size and the start's template.

    Attributes
    ----------
    name, dataset, split, perturbation : str
    image : (H, W) float
    reference : (H, W) bool
    pixel_mm : float
    template : (H, W) bool
        The start's shape in this image's frame (never derived from ``reference``).
    model_key : tuple
        Which training set its shape model comes from (:func:`training_masks`).
    """

    name: str
    dataset: str
    split: str
    perturbation: str
    image: Any
    reference: Any
    pixel_mm: float
    template: Any
    model_key: tuple


# ------------------------------------------------------------------------------------------
# perturbations
# ------------------------------------------------------------------------------------------
def _warp_field(shape, seed, amplitude=3.0, wavelength=45.0):
    """A smooth displacement field (2, H, W), px: two sinusoids per axis with seeded phases."""
    rng = np.random.default_rng(seed)
    rr, cc = np.mgrid[: shape[0], : shape[1]].astype(float)
    out = []
    for _ in range(2):
        ph = rng.uniform(0, 2 * np.pi, 4)
        k = 2 * np.pi / wavelength
        out.append(amplitude * 0.5 * (np.sin(k * rr + ph[0]) * np.cos(k * 0.7 * cc + ph[1])
                                      + np.sin(k * 0.8 * cc + ph[2]) * np.cos(k * 0.6 * rr + ph[3])))
    return np.stack(out)


def perturb(image, ref, template, kind, *, pixel_mm=1.0, seed=0):
    """``(image, reference, template, pixel_mm)`` under one perturbation (see the module docstring)."""
    img = np.asarray(image, float)
    ref, tpl = np.asarray(ref, bool), np.asarray(template, bool)
    rng = np.random.default_rng(seed)
    lo, hi = np.percentile(img, [1, 99])
    span = hi - lo
    if kind == "noise":
        img = img + rng.normal(scale=0.08 * span, size=img.shape)
    elif kind == "bias":
        rr, cc = np.mgrid[: img.shape[0], : img.shape[1]] / max(img.shape)
        img = img * (1.0 + 0.35 * (rr - 0.5) - 0.25 * (cc - 0.5) + 0.15 * np.sin(3 * rr + 2 * cc))
    elif kind == "blur":
        img = gaussian(img, sigma=1.5 / pixel_mm, preserve_range=True)
    elif kind == "invert":
        img = hi - img
    elif kind == "rotate":
        img = rotate(img, 10.0, order=1, mode="edge", preserve_range=True)
        ref, tpl = (rotate(a.astype(float), 10.0, order=0, preserve_range=True) > 0.5 for a in (ref, tpl))
    elif kind == "scale":
        img = rescale(img, 0.8, order=1, preserve_range=True, anti_aliasing=True)
        ref, tpl = (rescale(a.astype(float), 0.8, order=1, preserve_range=True) > 0.5 for a in (ref, tpl))
        pixel_mm = pixel_mm / 0.8
    elif kind == "mirror":
        img, ref, tpl = img[:, ::-1].copy(), ref[:, ::-1].copy(), tpl[:, ::-1].copy()
    elif kind == "warp":
        d = _warp_field(img.shape, seed, amplitude=3.0 / pixel_mm, wavelength=45.0 / pixel_mm)
        grid = np.mgrid[: img.shape[0], : img.shape[1]].astype(float) + d
        img = ndi.map_coordinates(img, grid, order=1, mode="nearest")
        ref = ndi.map_coordinates(ref.astype(float), grid, order=1, mode="nearest") > 0.5
    elif kind != "none":
        raise ValueError(f"perturbation {kind!r} is unknown; choose one of {PERTURBATIONS}")
    return img, ref, tpl, pixel_mm


# ------------------------------------------------------------------------------------------
# cases
# ------------------------------------------------------------------------------------------
@functools.cache
def _mni(x, resolution):
    img, ref, _ = data.load_mni_slice(x, resolution=resolution)
    return np.asarray(img, float), np.asarray(ref, bool)


@functools.cache
def _phantom(seed, vary=True, scale=1.0, **overrides):
    ph = data.cc_phantom(seed, vary=vary, scale=scale, **overrides)
    return np.asarray(ph.image, float), np.asarray(ph.mask, bool)


def _mni_cases(split, xs, resolution, perts):
    out = []
    for x in xs:
        img, ref = _mni(x, resolution)
        tpl = _mni(TEMPLATE_SLICE if x != TEMPLATE_SLICE else 0, resolution)[1]
        for kind in perts(x):
            i2, r2, t2, mm = perturb(img, ref, tpl, kind, pixel_mm=float(resolution), seed=x)
            out.append(Case(name=f"MNI x={x} {resolution}mm {kind}", dataset="MNI", split=split, perturbation=kind,
                            image=i2, reference=r2, pixel_mm=mm, template=t2, model_key=("MNI", x)))
    return out


def _phantom_cases(split, seeds, perts, t_splenium=None):
    """Phantom cases; ``t_splenium``: the splenium thickness, px, instead of each seed's draw (in the name)."""
    over, tag = ({}, "") if t_splenium is None else (dict(t_splenium=float(t_splenium)), f" splenium {t_splenium:g} px")
    out = []
    for seed in seeds:
        img, ref = _phantom(seed, **over)
        tpl = _phantom(seed, vary=False)[1]
        for kind in perts(seed):
            i2, r2, t2, mm = perturb(img, ref, tpl, kind, seed=seed)
            out.append(Case(name=f"phantom {seed}{tag} {kind}", dataset="phantom", split=split, perturbation=kind,
                            image=i2, reference=r2, pixel_mm=mm, template=t2, model_key=("phantom",)))
    return out


def _extra_cases():
    out = []
    for entry in EXTRA_TEST:
        e = dict(entry) if isinstance(entry, dict) else dict(zip(("name", "image", "reference", "pixel_mm"), entry))
        img, ref = np.asarray(e["image"], float), np.asarray(e["reference"], bool)
        tpl = e.get("template")
        if tpl is None:  # the mean-shape phantom at the image centre, at the case's pixel size
            mean = data.cc_phantom(0, vary=False, scale=1.0 / float(e["pixel_mm"]), shape=img.shape).mask
            tpl = np.asarray(mean, bool)
        out.append(Case(name=e["name"], dataset=e.get("dataset", e["name"]), split="test", perturbation="none",
                        image=img, reference=ref, pixel_mm=float(e["pixel_mm"]), template=np.asarray(tpl, bool),
                        model_key=("all",)))
    return out


@functools.cache
def itk_case():
    """The bundled real subject on its reference mid-sagittal plane (1 mm), its start from ``jm.volume.locate_cc``."""
    from jaxmesh import volume as jv

    vol = jv.load_volume(jv.itk_subject_path())
    slc = jv.extract_slice(vol, jv.itk_reference_plane(), 1.0)
    ref = jv.resample_mask(*jv.itk_cc_reference(), slc)
    tpl = jv.locate_cc(slc.image, 1.0).init_mask  # reads the image only, never the reference
    return Case(name="ITK subject", dataset="ITK subject", split="test", perturbation="none",
                image=np.asarray(slc.image, float), reference=np.asarray(ref, bool), pixel_mm=1.0,
                template=np.asarray(tpl, bool), model_key=("all",))


def dev_split(quick: bool = False) -> list[Case]:
    """The dev split (see the module docstring); ``quick``: a small subset for the tests."""
    if quick:
        return (_mni_cases("dev", (0,), 1, lambda x: ("none", "mirror"))
                + _phantom_cases("dev", (100,), lambda s: ("none",)))
    rich = ("noise", "bias", "blur", "rotate", "scale", "invert", "warp")
    return (_mni_cases("dev", DEV_MNI, 1, lambda x: ("none", "mirror") + (rich if x != 3 else ()))
            + _mni_cases("dev", DEV_MNI_2MM, 2, lambda x: ("none",))
            + _phantom_cases("dev", DEV_PHANTOMS, lambda s: ("none", "mirror", "warp")
                             + (("invert", "rotate", "noise") if s < 104 else ())))


def warp_probe(which: int = 1) -> list[Case]:
    """A dev warp probe: :data:`PROBE_PHANTOMS` (``which=1``) or :data:`PROBE2_PHANTOMS` (``2``), each warped
    (dev; not in :func:`dev_split`'s tables)."""
    if which not in (1, 2):
        raise ValueError(f"which={which!r} is not a warp probe; use 1 or 2")
    return _phantom_cases("dev", PROBE_PHANTOMS if which == 1 else PROBE2_PHANTOMS, lambda s: ("warp",))


#: The thick-splenium dev probe (:func:`thick_probe`): seeds 108..147 with ``t_splenium`` set to these px (16 is
#: the top of :data:`jaxmesh.phantoms.PHANTOM_RANGES`), warped; the failure class of the test worst case.
THICK_PHANTOMS, THICK_SPLENIA = PROBE_PHANTOMS[:40], (16.0, 19.0)


def thick_probe() -> list[Case]:
    """The dev thick-splenium probe: a bulbous splenium the start's thickness is far from, warped (dev).

    The phantoms of :data:`THICK_PHANTOMS` with their splenium thickness set to each of :data:`THICK_SPLENIA`;
    the start is the mean-shape phantom, as for every phantom case.
    """
    return [c for t in THICK_SPLENIA for c in _phantom_cases("dev", THICK_PHANTOMS, lambda s: ("warp",), t_splenium=t)]


def test_split(quick: bool = False) -> list[Case]:
    """The test split (see the module docstring); ``quick``: a small subset for the tests."""
    if quick:
        return (_mni_cases("test", (2,), 1, lambda x: ("none", "mirror"))
                + _phantom_cases("test", (1000,), lambda s: ("none", "warp")))
    rich = ("noise", "bias", "blur", "rotate", "scale", "invert", "warp")
    return (_mni_cases("test", TEST_MNI, 1, lambda x: ("none", "mirror") + (rich if x in (2, 5) else ()))
            + _mni_cases("test", TEST_MNI_2MM, 2, lambda x: ("none",))
            + _phantom_cases("test", TEST_PHANTOMS, lambda s: ("none", "mirror", "warp")
                             + (("invert", "rotate", "noise") if s < 1004 else ()))
            + [itk_case()] + _extra_cases())


def fit_defaults() -> dict:
    """The fits' default configs (JSON-ready): a table records them, so a reader can tell when it is stale."""
    def plain(v):  # an option's value as JSON reads it (the operators as dicts)
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v

    return json.loads(json.dumps({name: {k: plain(v) for k, v in cls().flat().items()} for name, cls in
                                  (("dynamic", jm.DynamicConfig), ("gradient", jm.GradientConfig))}, default=str))


def cases(split: str, quick: bool = False) -> list[Case]:
    """``dev_split`` or ``test_split`` by name."""
    if split not in ("dev", "test"):
        raise ValueError(f"split={split!r} is unknown; use 'dev' or 'test'")
    return dev_split(quick) if split == "dev" else test_split(quick)


def start_mask(case: Case, start: str) -> np.ndarray:
    """The ``near`` or ``far`` start of a case: its template moved by a fixed offset in mm (never its reference)."""
    p = STARTS[start]
    t = tuple(v / case.pixel_mm for v in p["translation_mm"])
    return jm.transform_mask(case.template, translation=t, angle=np.deg2rad(p["angle_deg"]), scale=p["scale"])


#: The six reasonable starts of the start-spread benchmark (issue "measures a study can publish", part 4).
SPREAD_STARTS = ("template", "2 px too thick", "2 px too thin", "thin arc", "moved 5 px, 6 deg", "10 % small")


def _thinned(template, d):
    """``template`` meshed, every boundary node moved ``d`` px toward its medial node (half-thickness >= 1 px)."""
    mesh = jm.mesh_from_mask(template, n_medial=30)
    x = np.asarray(mesh.x, np.float64).copy()
    med = np.asarray(mesh.medial)
    for side in (np.asarray(mesh.left), np.asarray(mesh.right)):
        v = x[side] - x[med]
        n = np.linalg.norm(v, axis=1, keepdims=True)
        x[side] = x[med] + v / n * np.maximum(n - d, 1.0)
    return jm.rasterize(dataclasses.replace(mesh, x=jm.geometry.to_device(x, mesh.x.dtype)), template.shape)


def spread_starts(case: Case) -> dict:
    """The :data:`SPREAD_STARTS` of a case, each made from its template (never its reference).

    The template; dilated by 2 px (a disc); every boundary node 2 px closer to the axis (erosion would cut a
    thin isthmus in two); the template's skeleton dilated by 1 px; moved by 5 px down and right and turned 6
    degrees; scaled to 0.9 about its centre. A px is the case's pixel, at least 1.
    """
    from skimage.morphology import disk, skeletonize

    t = np.asarray(case.template, bool)
    k = max(int(round(2.0 / case.pixel_mm)), 1)
    starts = (t, ndi.binary_dilation(t, disk(k)), _thinned(t, k), ndi.binary_dilation(skeletonize(t), disk(1)),
              jm.transform_mask(t, translation=(5.0, 5.0), angle=np.deg2rad(6.0)), jm.transform_mask(t, scale=0.9))
    return dict(zip(SPREAD_STARTS, starts))


@functools.cache
def training_masks(model_key: tuple) -> tuple:
    """The dev references a case's shape model is trained on (never the case's own, never a test reference)."""
    if model_key[0] == "MNI":
        return tuple(_mni(x, 1)[1] for x in DEV_MNI if x != model_key[1])
    phantoms = tuple(np.asarray(p.mask, bool) for p in data.phantom_population(N_TRAIN_PHANTOMS,
                                                                                seed=TRAIN_PHANTOM_SEED))
    if model_key[0] == "phantom":
        return phantoms
    return tuple(_mni(x, 1)[1] for x in DEV_MNI) + phantoms


_MODELS: dict = {}


def model_for(case: Case, n_medial: int = 30):
    """The shape model of a case (``jm.ShapeModel`` of :func:`training_masks`), cached."""
    key = (case.model_key, n_medial)
    if key not in _MODELS:
        _MODELS[key] = jm.ShapeModel.fit([jm.mesh_from_mask(m, n_medial=n_medial)
                                          for m in training_masks(case.model_key)])
    return _MODELS[key]
