"""Calibration configs: one frozen dataclass per concern, every default stated once.

:class:`CalibConfig` holds a :class:`LossConfig` (weights and the geometry of each
term), an :class:`OptimConfig` (Adam with coupled L2 decay), an :class:`AugConfig`
(random poses and the offline augmentation A(I, D̂)) and the run-level choices
(method, offline split). The stretch trigger's default thresholds are
:data:`CODE_THRESHOLDS` and :data:`MEAN_THRESHOLDS`, from ``jpanocal.stretch`` (stated once there).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from jpanocal.calibrate.shallow_bn import SHALLOW_LEVELS
from jpanocal.stretch import HEIGHT_BAND, LOG_THRESHOLDS, MEAN_THRESHOLDS
from jpanocal.upright import UPRIGHT_ITERATIONS, UPRIGHT_THRESHOLD

__all__ = [
    "AugConfig",
    "CODE_THRESHOLDS",
    "CalibConfig",
    "DEFAULT_PREPASSES",
    "HEIGHT_BAND_KEY",
    "HEIGHT_TOLERANCE",
    "LR_PRESETS",
    "LossConfig",
    "MEAN_THRESHOLDS",
    "OFFLINE_SPLIT",
    "OptimConfig",
    "PREPASSES",
    "SIGMA",
    "SOURCE_THRESHOLDS_KEY",
    "WEIGHT_PRESETS",
    "resolve_height_band",
    "resolve_stretch_thresholds",
    "supplement_n_aug",
]

#: The original's trigger thresholds on ``mean(ln D̂)`` (e^0.1 ≈ 1.1 m, e^0.9 ≈ 2.5 m),
#: tuned to a Matterport-trained network's depth range.
CODE_THRESHOLDS: tuple[float, float] = LOG_THRESHOLDS
#: σ of the stretch loss (k = σ, σ² or their inverses) and of the augmentation's k range.
SIGMA = 0.8

#: Offline mode's default training fraction per room (the supplement's 5 % split).
OFFLINE_SPLIT = 0.05


def supplement_n_aug(split: float) -> int:
    """The supplement's N_aug for an offline split: 20 at 5 % (or less), 10 above."""
    return 20 if split <= 0.05 else 10


WEIGHT_PRESETS = {
    # The original adds 2·mean/B for Chamfer and normal and mean/B for stretch.
    "code": {"stretch": 1.0, "chamfer": 2.0, "normal": 2.0},
    "paper": {"stretch": 1.0, "chamfer": 1.0, "normal": 1.0},
}
LR_PRESETS = {"code": 1e-5, "paper": 1e-4}


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and the geometry of each term.

    ``weights``: ``"code"`` (1, 2, 2 for stretch, Chamfer, normal: the original's
    effective weights, the parity default) or ``"paper"`` (1, 1, 1). Baseline losses
    have weight 1.
    """

    weights: str = "code"
    gate: float = 0.5  # m², squared-distance gate of Chamfer and normal losses
    # The Chamfer and normal residuals: "metric" (parity: m² and m) or "relative" (each
    # divided by the point's range from the synthetic camera, squared for Chamfer: scaling
    # both clouds and the pose's t together leaves them unchanged, so a noisy prediction
    # gains nothing by shrinking; losses.chamfer_terms). "relative" gates at relative_gate.
    geometry_residual: str = "metric"
    relative_gate: float = 0.05  # (distance / range)², the gate of geometry_residual="relative"
    normal_k: int = 15
    knn_method: str = "auto"
    # False (parity): Chamfer and normal terms each draw their own pose and warped
    # view, as the original does. True: they share one, which saves a network pass
    # on the warped view and one of the three neighbour searches per panorama.
    shared_pose: bool = False
    # The stretch loss's scene-scale trigger (stretch.TRIGGERS: "log", the original's;
    # "mean", the paper's text; "floor", the camera height first). None: the method's
    # choice ("log" unless the method fixes it), filled in by methods.resolve.
    stretch_trigger: str | None = None
    stretch_thresholds: tuple[float, float] = CODE_THRESHOLDS
    stretch_sigma: float = SIGMA
    stretch_delta: tuple[float, float] = MEAN_THRESHOLDS  # m, for stretch_trigger="mean"
    # m, for stretch_trigger="floor": the camera heights the source model predicts
    # (stretch.scene_scale; a model's own band: resolve_height_band, HEIGHT_BAND_KEY).
    stretch_height_band: tuple[float, float] = HEIGHT_BAND
    mask_patches: tuple[int, int] = (4, 8)  # N_h × N_w patches of the mask baseline
    mask_drop: float = 0.1
    pseudo_rotations: int = 4  # K of the pseudo-label baseline
    # Which cloud of the Chamfer and normal terms carries gradient: "both" (parity: the
    # original view's B(D̂) and the warped view's B(D_warp)), "warped" (B(D̂) is a
    # stop-gradient target; only the prediction on the warped view learns) or "original".
    geometry_grad: str = "both"
    # Whether the Chamfer and normal terms may move the global depth scale: "learned"
    # (parity: they may, and they pull the prediction inwards, BENCHMARKS "Drift study")
    # or "frozen" (each cloud's mean ln D is a stop-gradient, terms.freeze_scale: the
    # values are unchanged, the gradient changes the shape only; the stretch loss alone
    # sets the scale). None: the method's choice (Method.loss; "learned" where the
    # method fixes nothing), filled in by methods.resolve.
    geometry_scale: str | None = None
    # Who sets the global level of D̂: "learned" (parity: the losses and the optimiser)
    # or "source" (after every step the depth head is rescaled so that mean ln D̂ on the
    # step's panoramas where the stretch loss is silent equals the frozen reference
    # network's; calibrate/level.py). None: the method's choice, as geometry_scale.
    level: str | None = None
    # Weight of the scale anchor term (terms.TERMS["anchor"], in the "ours-anchored"
    # method): the squared difference of mean ln D̂ from the frozen reference network's,
    # on panoramas where the stretch loss is silent, so that only the stretch loss moves
    # the global scale.
    scale_anchor: float = 10.0

    def weight(self, term: str) -> float:
        if self.weights not in WEIGHT_PRESETS:
            raise ValueError(f"expected weights in {sorted(WEIGHT_PRESETS)}, got {self.weights!r}")
        if term == "anchor":
            return self.scale_anchor
        return WEIGHT_PRESETS[self.weights].get(term, 1.0)


@dataclass(frozen=True)
class OptimConfig:
    """Adam with coupled L2 weight decay, as torch ``Adam(weight_decay=…)``.

    ``lr=None`` takes the preset: ``"code"`` 1e-5 (the original) or ``"paper"`` 1e-4.

    ``restore`` (0: off, the original's): after each accepted update, every parameter
    element is reset to the frozen reference network's value (the source weights, or the
    network at the start of the epoch) with this probability, as CoTTA's stochastic
    restoration (Wang et al., CVPR 2022) bounds the drift of a long online stream. Not
    in the paper; a named option (BENCHMARKS.md, "Online `white_balance`").
    """

    lr_preset: str = "code"
    lr: float | None = None
    weight_decay: float = 1e-4
    batch_size: int = 4
    epochs: int = 1
    restore: float = 0.0

    @property
    def learning_rate(self) -> float:
        if self.lr is not None:
            return float(self.lr)
        if self.lr_preset not in LR_PRESETS:
            raise ValueError(f"expected lr_preset in {sorted(LR_PRESETS)}, got {self.lr_preset!r}")
        return LR_PRESETS[self.lr_preset]


@dataclass(frozen=True)
class AugConfig:
    """Random poses of the Chamfer/normal terms and the offline augmentation A(I, D̂).

    ``n_aug``: augmented copies per training panorama (offline; the supplement uses
    20 for the 5% split and 10 for the 10% split). ``direction``: ``"code"`` (a large
    scene is stretched larger still, the original's parity default) or ``"paper"``.
    The augmentation decides large/small with the stretch loss's own trigger, thresholds,
    δ, σ and camera-height band (``LossConfig.stretch_*``): one setting, read by both
    (``augment.synthesize``'s ``trigger``, ``thresholds``, ``delta``, ``sigma``,
    ``height_band``), so the two can never disagree on which scenes are large.
    """

    n_aug: int = supplement_n_aug(OFFLINE_SPLIT)  # augmented copies per training panorama
    max_translation: tuple[float, float, float] = (0.5, 0.5, 0.5)  # m, the range of t per axis
    # "fixed" (the paper's: t ~ U[−max_translation, max_translation]) or "room" (that range
    # capped at room_fraction × the median predicted horizontal distance, per panorama:
    # augment.room_translation), for the geometric terms' poses and A(I, D̂)'s alike.
    translation: str = "fixed"
    room_fraction: float = 0.25
    yaw_range: tuple[float, float] = (0.0, 2 * math.pi)
    direction: str = "code"
    warp_mode: str = "soft"
    # Rounds of warp.fill_holes applied to every warped view before the network sees it
    # (the geometric terms' views and A(I, D̂)'s): 0, the original's, leaves the splat's
    # holes black, which makes the network predict every pixel nearer (issue 40,
    # experiments/synth_view_bias.py); 16 closes holes up to 32 pixels across.
    hole_fill: int = 0

    def __post_init__(self):
        if self.translation not in TRANSLATIONS:
            raise ValueError(
                f"expected AugConfig.translation in {TRANSLATIONS}, got {self.translation!r}"
            )
        if not (isinstance(self.room_fraction, (int, float)) and self.room_fraction > 0):
            raise ValueError(f"expected AugConfig.room_fraction > 0, got {self.room_fraction!r}")

    @property
    def translation_fraction(self) -> float | None:
        """The ``room_fraction`` the translation's range is scaled by (``augment.
        room_translation``), or None for the paper's fixed range: the one reading of
        ``translation`` for A(I, D̂) and the geometric terms' poses alike."""
        return self.room_fraction if self.translation == "room" else None


#: ``AugConfig.translation``: the paper's fixed range, or one scaled to the room.
TRANSLATIONS = ("fixed", "room")


#: Key of a model's ``meta.json`` holding its own source-domain thresholds.
SOURCE_THRESHOLDS_KEY = "stretch_thresholds_source"
#: Key of a model's ``meta.json`` holding its own band of predicted camera heights (m).
HEIGHT_BAND_KEY = "camera_height_source"


def _numbers(text: str) -> list[float] | None:
    """``"a,b,…"`` as floats, or None if a part is not a number (the flags' ``LO,HI``)."""
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        return None


#: A known camera height ``H`` (``resolve_height_band(camera_height=H)``) is the band
#: ``(H / (1 + tol), H · (1 + tol))``: a predicted height within 10 % of it is "right".
HEIGHT_TOLERANCE = 0.1


def resolve_height_band(*, meta: dict | None = None, camera_height=None) -> tuple[float, float]:
    """``trigger="floor"``'s band of camera heights (m).

    * ``camera_height`` given: the camera's height is *known* (a robot's mount, a tripod):
      a number ``H`` (or the string ``"H"``) is the band ``(H / 1.1, H · 1.1)``
      (:data:`HEIGHT_TOLERANCE`); a pair ``(LO, HI)`` (or ``"LO,HI"``) is the band itself,
      for a camera known to stand somewhere in that range;
    * else the model's own band: the 5th and 95th percentiles of the camera height its
      predictions on held-out source panoramas imply (``meta[HEIGHT_BAND_KEY]``, written
      by ``experiments/stretch_trigger.py --write-meta``);
    * else :data:`jpanocal.stretch.HEIGHT_BAND`.
    """
    if camera_height is not None:
        spec = camera_height
        if isinstance(spec, str):
            spec = _numbers(spec)
            if spec is None or len(spec) not in (1, 2):
                raise ValueError(
                    f"expected a camera height 'H' or 'LO,HI' in metres, got {camera_height!r}"
                )
        elif isinstance(spec, (int, float, np.floating, np.integer)):
            spec = [spec]
        spec = [float(x) for x in spec]
        if len(spec) == 1:
            spec = [spec[0] / (1 + HEIGHT_TOLERANCE), spec[0] * (1 + HEIGHT_TOLERANCE)]
        lo, hi = spec
        if not (0 < lo < hi and np.isfinite(hi)):
            raise ValueError(
                f"expected a camera height H > 0 or LO,HI with 0 < LO < HI (m), got {camera_height!r}"
            )
        return lo, hi
    got = (meta or {}).get(HEIGHT_BAND_KEY)
    if got is None:
        return HEIGHT_BAND
    lo, hi = (float(x) for x in got)
    if not (0 < lo < hi and np.isfinite(hi)):
        raise ValueError(f"{HEIGHT_BAND_KEY} in the model's meta: expected 0 < LO < HI, got {got}")
    return lo, hi


def resolve_stretch_thresholds(spec, *, meta: dict | None = None) -> tuple[float, float]:
    """The stretch trigger's ``(low, high)`` thresholds on ``mean(ln D̂)`` from ``spec``.

    * ``"code"``: the original's (0.1, 0.9);
    * ``"source"``: the thresholds recorded in the model's ``meta`` under
      :data:`SOURCE_THRESHOLDS_KEY`: the 5th and 95th percentiles of ``mean(ln D̂)``
      of the model's own predictions on held-out *source* panoramas
      (``experiments/stretch_trigger.py --write-meta``). A scene is then "large" or
      "small" relative to what this network saw in training, not to Matterport rooms;
    * ``"LO,HI"`` or a pair of numbers: explicit thresholds, ``LO < HI``.
    """
    if isinstance(spec, str):
        if spec == "code":
            return CODE_THRESHOLDS
        if spec == "source":
            got = (meta or {}).get(SOURCE_THRESHOLDS_KEY)
            if got is None:
                raise ValueError(
                    "stretch thresholds 'source' need the model's meta key "
                    f"{SOURCE_THRESHOLDS_KEY!r} (experiments/stretch_trigger.py --write-meta); "
                    "this checkpoint has none"
                )
            spec = got
        else:
            spec = _numbers(spec)
            if spec is None or len(spec) != 2:
                raise ValueError(
                    "expected stretch thresholds 'code', 'source' or 'LO,HI' (two numbers)"
                ) from None
    lo, hi = (float(x) for x in spec)
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ValueError(f"expected stretch thresholds LO < HI (finite), got ({lo}, {hi})")
    return lo, hi


@dataclass(frozen=True)
class CalibConfig:
    """Everything a calibration run needs; ``method`` names an entry of :data:`METHODS`."""

    method: str = "ours"
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    aug: AugConfig = field(default_factory=AugConfig)
    split: float = OFFLINE_SPLIT  # offline: fraction of each room used for training
    # offline: "separate" adapts each room on its own from the given (source) weights, as
    # the paper does; "pooled" trains one network on every room's training panoramas.
    rooms: str = "separate"
    skip_bad: bool = False
    source_domain: str = "source"  # synthetic domain of the UDA baselines' labelled data
    # The pre-passes (PREPASSES) that run around the method, before its first step and on
    # what it predicts; none by default: the method alone. They compose with every method,
    # ours and the baselines alike; the compiled step never sees them (step.cached_step).
    prepasses: tuple[str, ...] = ()
    # The noise gate (calibrate.shallow_bn, the "noise_gate" pre-pass): the threshold on
    # the images' noise σ (None: shallow_bn.NOISE_THRESHOLD; the jobs read the model's
    # source band), the threshold on their fraction of impulses (None:
    # shallow_bn.IMPULSE_THRESHOLD) and how many encoder stages' BatchNorm statistics it
    # re-estimates.
    noise_threshold: float | None = None
    impulse_threshold: float | None = None
    # How the re-estimated statistics replace the source's where σ fired the gate:
    # "ramp" blends them in by how far σ is above the threshold (fully from twice it),
    # "full" replaces them outright (shallow_bn.NOISE_BLENDS).
    noise_blend: str = "ramp"
    # Where the gate fired, each image is predicted with the statistics its own verdict asks
    # for (the re-estimated ones if it is noisy, the source's if clean: shallow_bn, "Per
    # image at prediction"); False: every image with the network's own.
    noise_per_image: bool = True
    # The levelling of tilted cameras (jpanocal.upright.level, the "level" pre-pass): its
    # fixed-point iterations and the tilt (degrees) above which an image is levelled.
    upright_iterations: int = UPRIGHT_ITERATIONS
    upright_threshold: float = UPRIGHT_THRESHOLD
    shallow_levels: int = SHALLOW_LEVELS

    def __post_init__(self):
        given = self.prepasses
        if isinstance(given, str) or not all(isinstance(p, str) for p in given):
            raise ValueError(f"expected prepasses a tuple of names from {PREPASSES}, got {given!r}")
        bad = [p for p in given if p not in PREPASSES]
        if bad or len(set(given)) != len(given):
            raise ValueError(
                f"expected prepasses distinct names from {PREPASSES}, got {tuple(given)!r}"
            )
        # One spelling per set (they always run in PREPASSES' order): equal configs hash
        # equal, whatever order they were given in.
        object.__setattr__(self, "prepasses", tuple(p for p in PREPASSES if p in given))

    @property
    def gates(self) -> bool:
        """The noise gate runs (``"noise_gate"`` in :attr:`prepasses`)."""
        return "noise_gate" in self.prepasses

    @property
    def levels(self) -> bool:
        """The levelling of tilted cameras runs (``"level"`` in :attr:`prepasses`)."""
        return "level" in self.prepasses

    def replace(self, **kwargs) -> CalibConfig:
        return dataclasses.replace(self, **kwargs)


#: The pre-passes that compose with any method (``CalibConfig.prepasses``), in the order
#: they run: the noise gate (re-estimate the shallow BatchNorm statistics where the images
#: are noisier than the source's, ``calibrate.shallow_bn``), then the levelling of tilted
#: cameras (``jpanocal.upright``). Not the paper's: jpanocal's (docs/decisions.md).
PREPASSES: tuple[str, ...] = ("noise_gate", "level")
#: The pre-passes ``jpanocal calibrate`` runs unless ``--prepass`` says otherwise (the
#: Python API's default is none: ``CalibConfig.prepasses``).
DEFAULT_PREPASSES: tuple[str, ...] = PREPASSES
