"""Test-time calibration: configs, the method registry, the jitted optax step, the loops.

One concern per module, in dependency order:

* :mod:`~jpanocal.calibrate.config`: the frozen config tree, every default stated once;
* :mod:`~jpanocal.calibrate.network`: inference-mode network calls;
* :mod:`~jpanocal.calibrate.methods`: the loss terms (``TERMS``) and the methods built
  from them (``METHODS``), the only name → behaviour maps; the paper's Eq. 1 is there;
* :mod:`~jpanocal.calibrate.shallow_bn`: ``ours``'s noise gate and the re-estimation
  of the shallow BatchNorm statistics;
* :mod:`~jpanocal.calibrate.step`: the state, the optimizer and the jitted step factory;
* :mod:`~jpanocal.calibrate.evaluate`: sharded prediction, per-image metrics, summaries;
* :mod:`~jpanocal.calibrate.checkpoints`: saving and resuming a run;
* :mod:`~jpanocal.calibrate.batches`: batches, splits and schedules;
* :mod:`~jpanocal.calibrate.loops`: the online and offline runs;
* :mod:`~jpanocal.calibrate.guard`: whether a finished run's network may be presented.

Every public name is importable from ``jpanocal.calibrate`` itself.
"""

from jpanocal.calibrate.checkpoints import (
    latest_checkpoint,
    prune_checkpoints,
    read_journal,
    restore_state,
    save_state,
)
from jpanocal.calibrate.config import (
    CODE_THRESHOLDS,
    HEIGHT_BAND_KEY,
    HEIGHT_TOLERANCE,
    LR_PRESETS,
    MEAN_THRESHOLDS,
    OFFLINE_SPLIT,
    SIGMA,
    SOURCE_THRESHOLDS_KEY,
    WEIGHT_PRESETS,
    AugConfig,
    CalibConfig,
    LossConfig,
    OptimConfig,
    resolve_height_band,
    resolve_stretch_thresholds,
    supplement_n_aug,
)
from jpanocal.calibrate.evaluate import (
    by_verdict,
    evaluate,
    image_metrics,
    level_panoramas,
    level_panoramas_of,
    predict_chosen,
    predict_levelled,
    predict_sharded,
    summarize,
    unlevel,
)
from jpanocal.calibrate.guard import coverage, failure, tree_finite
from jpanocal.calibrate.level import LEVELS, make_relevel, scale_head
from jpanocal.calibrate.loops import (
    CalibResult,
    calibrate_offline,
    calibrate_online,
    filter_panoramas,
    make_batch,
    offline_schedule,
    room_folder,
    split_rooms,
)
from jpanocal.calibrate.methods import METHODS, Method, get_method, resolve, term_names
from jpanocal.calibrate.network import make_predict
from jpanocal.calibrate.shallow_bn import (
    CLEAN_KEY,
    IMPULSE_THRESHOLD,
    NOISE_BLENDS,
    NOISE_FACTOR,
    NOISE_FULL_FACTOR,
    NOISE_KEY,
    NOISE_THRESHOLD,
    SHALLOW_LEVELS,
    blend_weight,
    clean_choice,
    clean_verdicts,
    image_verdicts,
    impulse_fraction,
    noise_prepass,
    noise_sigma,
    resolve_impulse_threshold,
    resolve_noise_threshold,
    shallow_layers,
    ungated,
    with_statistics,
)
from jpanocal.calibrate.step import (
    COLLAPSE_RATIO,
    CalibState,
    batch_loss,
    batch_terms,
    cached_step,
    collapse_warning,
    init_state,
    make_optimizer,
    make_step,
    resync_reference,
    state_variables,
    trainable_labels,
)
from jpanocal.calibrate.terms import TERMS, Context, Term, adain, freeze_scale, panorama_loss

__all__ = [
    "AugConfig",
    "CODE_THRESHOLDS",
    "HEIGHT_BAND_KEY",
    "HEIGHT_TOLERANCE",
    "COLLAPSE_RATIO",
    "CalibConfig",
    "CalibResult",
    "CalibState",
    "Context",
    "LR_PRESETS",
    "LossConfig",
    "MEAN_THRESHOLDS",
    "OFFLINE_SPLIT",
    "METHODS",
    "LEVELS",
    "NOISE_FACTOR",
    "NOISE_KEY",
    "NOISE_THRESHOLD",
    "NOISE_BLENDS",
    "NOISE_FULL_FACTOR",
    "IMPULSE_THRESHOLD",
    "CLEAN_KEY",
    "SHALLOW_LEVELS",
    "Method",
    "OptimConfig",
    "SIGMA",
    "SOURCE_THRESHOLDS_KEY",
    "TERMS",
    "Term",
    "WEIGHT_PRESETS",
    "adain",
    "batch_loss",
    "batch_terms",
    "by_verdict",
    "cached_step",
    "clean_choice",
    "clean_verdicts",
    "calibrate_offline",
    "calibrate_online",
    "collapse_warning",
    "coverage",
    "failure",
    "evaluate",
    "filter_panoramas",
    "freeze_scale",
    "get_method",
    "make_relevel",
    "image_metrics",
    "image_verdicts",
    "init_state",
    "latest_checkpoint",
    "make_batch",
    "make_optimizer",
    "make_predict",
    "make_step",
    "impulse_fraction",
    "noise_prepass",
    "blend_weight",
    "noise_sigma",
    "offline_schedule",
    "panorama_loss",
    "predict_sharded",
    "predict_chosen",
    "predict_levelled",
    "level_panoramas",
    "level_panoramas_of",
    "unlevel",
    "prune_checkpoints",
    "read_journal",
    "resolve",
    "resolve_height_band",
    "resolve_impulse_threshold",
    "resolve_noise_threshold",
    "resolve_stretch_thresholds",
    "scale_head",
    "shallow_layers",
    "restore_state",
    "room_folder",
    "resync_reference",
    "save_state",
    "split_rooms",
    "state_variables",
    "summarize",
    "supplement_n_aug",
    "term_names",
    "trainable_labels",
    "tree_finite",
    "ungated",
    "with_statistics",
]
