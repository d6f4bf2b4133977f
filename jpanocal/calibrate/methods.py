"""Calibration methods: the registry of methods built from the loss terms.

A **method** (:class:`Method`) is a name, the tuple of its term names
(:data:`jpanocal.calibrate.terms.TERMS`), and which parameters train. :data:`TERMS` and
:data:`METHODS` are the only places that map a name to behaviour. Adding a baseline is
one :class:`~jpanocal.calibrate.terms.Term` (two functions) in :data:`TERMS` and one
:class:`Method` line in :data:`METHODS`; nothing else dispatches on strings.

The default ``ours`` and the original. The original's Chamfer and normal terms pull
``D̂`` inwards on every domain (BENCHMARKS.md, "Drift study"), so the default ``ours``
leaves the global scale to the stretch loss: its geometric terms see scale-frozen clouds
(``LossConfig.geometry_scale="frozen"``, :func:`~jpanocal.calibrate.terms.freeze_scale`) and after each step the
level is reset to the frozen network's where the stretch loss is silent
(``LossConfig.level="source"``, ``calibrate/level.py``); :data:`OURS_LOSS`. Before the
first step it re-estimates the shallow BatchNorm layers' statistics where the calibration
images are noisier than the source's (``Method.noise_bn``, ``calibrate/shallow_bn.py``),
which leaves it the same as ``ours-no-bn`` on clean images. ``ours-original`` is the
original's objective exactly (parity).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from jpanocal.calibrate.config import LossConfig
from jpanocal.calibrate.terms import TERMS

__all__ = [
    "METHODS",
    "METHOD_FIELDS",
    "OURS_LOSS",
    "Method",
    "get_method",
    "resolve",
    "step_twin",
    "term_names",
]


# ----------------------------------------------------------------------------
# Methods
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """A calibration method: its loss terms (names in :data:`TERMS`) and what trains.

    ``trains``: ``"all"``, ``"bn-affine"`` (BatchNorm scale/bias only) or ``"bn-stats"``
    (no loss; running statistics only). ``augment``: whether offline mode adds the
    N_aug augmented views. ``loss``: ``(field, value)`` pairs of :class:`LossConfig`
    that the method fixes (``ours`` fixes :data:`OURS_LOSS`; its parity twin
    ``ours-original`` fixes nothing), applied by :func:`resolve` inside the step.
    ``noise_bn``: before the first step, re-estimate the shallow BatchNorm layers'
    statistics on the training images where they are noisier than the source's
    (:func:`~jpanocal.calibrate.shallow_bn.noise_prepass`; ``ours`` and the variants that
    follow it, not ``ours-no-bn``). ``upright``: before the first step, level every
    panorama whose camera the network reads as tilted (:func:`jpanocal.upright.level`),
    train and predict on the levelled panoramas, and rotate the predictions back
    (``ours`` and the variants that follow it, not ``ours-no-upright``).
    """

    name: str
    terms: tuple[str, ...]
    trains: str = "all"
    augment: bool = True
    description: str = ""
    loss: tuple[tuple[str, object], ...] = ()
    noise_bn: bool = False
    upright: bool = False

    def __post_init__(self):
        unknown = [t for t in self.terms if t not in TERMS]
        if unknown:
            raise ValueError(f"method {self.name!r}: unknown terms {unknown}")
        fields = {f.name for f in dataclasses.fields(LossConfig)}
        bad = [k for k, _ in self.loss if k not in fields]
        if bad:
            raise ValueError(f"method {self.name!r}: unknown LossConfig fields {bad}")

    @property
    def source(self) -> bool:
        """The method needs labelled source-domain panoramas (the UDA baselines)."""
        return any(TERMS[t].source for t in self.terms)

    @property
    def supervised(self) -> bool:
        """The method reads ground-truth depth of the calibration images."""
        return any(TERMS[t].depth for t in self.terms)

    @property
    def features(self) -> bool:
        """A term reads the network's bottleneck activation."""
        return any(TERMS[t].features for t in self.terms)


OURS = ("stretch", "chamfer", "normal")
#: What the default ``ours`` changes in the loss against the original (``ours-original``, parity):
#: the Chamfer and normal terms cannot move the global scale, and after each step the
#: level is reset to the frozen network's where the stretch loss is silent (issue 14;
#: docs/decisions.md, BENCHMARKS.md "Scale left to the stretch loss").
OURS_LOSS: tuple[tuple[str, object], ...] = (("geometry_scale", "frozen"), ("level", "source"))
#: Every method, by name.
METHODS: dict[str, Method] = {
    m.name: m
    for m in [
        Method(
            "ours",
            OURS,
            description="stretch + Chamfer + normal (Eq. 1); the stretch loss alone sets the "
            "scale (scale-frozen geometric terms, the source level elsewhere); the shallow "
            "BatchNorm statistics re-estimated where the images are noisier than the source's; "
            "tilted cameras levelled",
            loss=OURS_LOSS,
            noise_bn=True,
            upright=True,
        ),
        Method(
            "ours-floor",
            OURS,
            description="ours with the stretch trigger read from the camera height the "
            "prediction implies (stretch.scene_scale trigger='floor'), then the level",
            loss=(*OURS_LOSS, ("stretch_trigger", "floor")),
            noise_bn=True,
            upright=True,
        ),
        Method(
            "ours-original",
            OURS,
            description="the PyTorch original's objective (Eq. 1 as its code runs it)",
        ),
        Method(
            "ours-anchored",
            (*OURS, "anchor"),
            description="ours-original + a log-depth anchor to the frozen network where "
            "stretch is silent",
        ),
        # The ablation (Table 1) removes one part of the default at a time.
        Method(
            "ours-no-stretch", ("chamfer", "normal"), loss=OURS_LOSS, noise_bn=True, upright=True
        ),
        Method(
            "ours-no-chamfer", ("stretch", "normal"), loss=OURS_LOSS, noise_bn=True, upright=True
        ),
        Method(
            "ours-no-normal", ("stretch", "chamfer"), loss=OURS_LOSS, noise_bn=True, upright=True
        ),
        Method(
            "ours-no-aug",
            OURS,
            augment=False,
            description="ours without augmented views",
            loss=OURS_LOSS,
            noise_bn=True,
            upright=True,
        ),
        Method(
            "ours-no-upright",
            OURS,
            description="ours without levelling tilted cameras (the default ours before it)",
            loss=OURS_LOSS,
            noise_bn=True,
        ),
        Method(
            "ours-no-bn",
            OURS,
            description="ours without the noise gate and the levelling: BatchNorm statistics "
            "never move, cameras are taken as they come (the default ours before the gate)",
            loss=OURS_LOSS,
        ),
        # tent keeps the original's objective: the source level rescales the depth head,
        # which tent does not train.
        Method(
            "tent", OURS, trains="bn-affine", description="ours-original's loss, BN affine only"
        ),
        Method("bn-stats", (), trains="bn-stats", description="BN running statistics only"),
        Method("flip", ("flip",), description="flip consistency (Li et al.)"),
        Method("mask", ("mask",), description="mask consistency (MATE-style)"),
        Method("pseudo-label", ("pseudo-label",), description="pseudo labels from K rotations"),
        Method("photometric", ("photometric",), description="photometric consistency"),
        Method(
            "t2net", ("t2net",), description="vanilla T2Net with AdaIN on per-channel statistics"
        ),
        Method(
            "crdoco",
            ("t2net", "crdoco"),
            description="CrDoCo with AdaIN on per-channel image statistics",
        ),
        Method(
            "feature-consistency",
            ("t2net", "crdoco", "feature"),
            description="CrDoCo + bottleneck-feature consistency, AdaIN on image statistics",
        ),
        Method("gt", ("gt",), description="supervised upper bound"),
        # Single terms, for the loss comparison of the supplement (Table B.3).
        Method("stretch-only", ("stretch",)),
        Method("chamfer-only", ("chamfer",)),
        Method("normal-only", ("normal",)),
    ]
}


def get_method(name: str) -> Method:
    """The registered :class:`Method` called ``name``."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    return METHODS[name]


#: :class:`LossConfig` fields whose ``None`` means "the method's choice", and the value
#: they take where the method fixes nothing (the original's behaviour).
METHOD_FIELDS = {"geometry_scale": "learned", "level": "learned", "stretch_trigger": "log"}


def resolve(config):
    """``config`` (a ``CalibConfig``) with its method's :attr:`Method.loss` settings
    applied, and every :data:`METHOD_FIELDS` field left ``None`` filled in (idempotent).

    A field the method fixes must be left ``None`` (or hold the method's value): any
    other setting raises a ``ValueError`` that names it, instead of being overwritten
    without a word (``ours`` with ``level="learned"`` is ``ours-original``'s behaviour,
    asked for under the wrong name).
    """
    method = get_method(config.method)
    fixed = dict(method.loss)
    clash = [
        f"{k}={getattr(config.loss, k)!r} (the method's: {v!r})"
        for k, v in fixed.items()
        if getattr(config.loss, k, None) not in (None, v)
    ]
    if clash:
        raise ValueError(
            f"method {method.name!r} fixes these LossConfig fields, which were set otherwise: "
            + ", ".join(clash)
            + "; leave them None, or use a method that leaves them free (e.g. "
            "'ours-original', or the single-term methods) to set them yourself"
        )
    filled = {k: d for k, d in METHOD_FIELDS.items() if getattr(config.loss, k) is None}
    updates = {**filled, **fixed}
    if all(getattr(config.loss, k) == v for k, v in updates.items()):
        return config
    return dataclasses.replace(config, loss=dataclasses.replace(config.loss, **updates))


def step_twin(name: str) -> str:
    """The method whose compiled step ``name``'s is: a method with ``noise_bn`` or
    ``upright`` differs from its twin only before the first step and in what it predicts
    on (``ours`` → ``ours-no-bn``), so the two share one compile (``step.cached_step``)."""
    method = get_method(name)
    if not (method.noise_bn or method.upright):
        return name
    plain = dataclasses.replace(method, noise_bn=False, upright=False)
    for other in METHODS.values():
        if dataclasses.replace(other, name=method.name, description=method.description) == plain:
            return other.name
    return name


def term_names(method: Method, config: LossConfig) -> tuple[str, ...]:
    """The terms one step evaluates: the method's, with ``chamfer`` and ``normal``
    merged into ``chamfer+normal`` under ``config.shared_pose``."""
    names = method.terms
    if config.shared_pose and "chamfer" in names and "normal" in names:
        names = tuple("chamfer+normal" if n == "chamfer" else n for n in names if n != "normal")
    return names
