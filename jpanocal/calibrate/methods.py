"""Calibration methods: the registry of methods built from the loss terms.

A **method** (:class:`Method`) is a name, the tuple of its term names
(:data:`jpanocal.calibrate.terms.TERMS`), and which parameters train. :data:`TERMS` and
:data:`METHODS` are the only places that map a name to behaviour. Adding a baseline is
one :class:`~jpanocal.calibrate.terms.Term` (two functions) in :data:`TERMS` and one
:class:`Method` line in :data:`METHODS`; nothing else dispatches on strings.

``ours`` is the paper's method: Eq. 1 (stretch + Chamfer + normal) with the offline
augmentation A(I, D̂), as the original's code runs it (``ours-original`` is the same
method under its parity name, checked against the torch twin). The pre-passes (the
noise gate and the levelling of tilted cameras) are not part of any method: they compose
with every one of them (``CalibConfig.prepasses``). The scale pinning of earlier
versions' default (scale-frozen geometric terms, the level reset to the frozen
network's where the stretch loss is silent: :data:`PIN_SCALE`) is its own method,
``ours-pinned``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from jpanocal.calibrate.config import LossConfig
from jpanocal.calibrate.terms import TERMS

__all__ = [
    "METHODS",
    "METHOD_FIELDS",
    "PIN_SCALE",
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

    ``trains``: ``"all"``, ``"bn-affine"`` (BatchNorm scale/bias only), ``"bn-stats"``
    (no loss; running statistics only) or ``"none"`` (no step at all: ``none``, the
    unadapted network, which with pre-passes is "the pre-passes alone"). ``augment``:
    whether offline mode adds the N_aug augmented views. ``loss``: ``(field, value)``
    pairs of :class:`LossConfig` that the method fixes (``ours-pinned`` fixes
    :data:`PIN_SCALE`; ``ours`` fixes nothing), applied by :func:`resolve` inside the
    step.
    """

    name: str
    terms: tuple[str, ...]
    trains: str = "all"
    augment: bool = True
    description: str = ""
    loss: tuple[tuple[str, object], ...] = ()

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
#: ``ours-pinned``'s changes to the loss: the Chamfer and normal terms cannot move the
#: global scale, and after each step the level is reset to the frozen network's where the
#: stretch loss is silent (BENCHMARKS.md "Scale left to the stretch loss"; the default
#: ``ours`` of sessions 9-17, before issue 39).
PIN_SCALE: tuple[tuple[str, object], ...] = (("geometry_scale", "frozen"), ("level", "source"))
#: Every method, by name.
METHODS: dict[str, Method] = {
    m.name: m
    for m in [
        Method(
            "ours",
            OURS,
            description="the paper's method: stretch + Chamfer + normal (Eq. 1) with the "
            "augmentation A(I, D̂), as the original's code runs it",
        ),
        Method(
            "ours-original",
            OURS,
            description="the PyTorch original's objective exactly (parity; today the same as "
            "ours)",
        ),
        Method(
            "ours-pinned",
            OURS,
            description="ours with the scale pinned: scale-frozen Chamfer and normal terms, the "
            "level reset to the frozen network's where the stretch loss is silent",
            loss=PIN_SCALE,
        ),
        Method(
            "ours-floor",
            OURS,
            description="ours with the stretch trigger read from the camera height the "
            "prediction implies (stretch.scene_scale trigger='floor'), then the level",
            loss=(("stretch_trigger", "floor"),),
        ),
        Method(
            "ours-anchored",
            (*OURS, "anchor"),
            description="ours + a log-depth anchor to the frozen network where stretch is silent",
        ),
        # The ablation (Table 1) removes one part of ours at a time.
        Method("ours-no-stretch", ("chamfer", "normal"), description="ours without L_stretch"),
        Method("ours-no-chamfer", ("stretch", "normal"), description="ours without L_chamfer"),
        Method("ours-no-normal", ("stretch", "chamfer"), description="ours without L_normal"),
        Method("ours-no-aug", OURS, augment=False, description="ours without augmented views"),
        Method(
            "none",
            (),
            trains="none",
            augment=False,
            description="no adaptation (with pre-passes: the pre-passes alone)",
        ),
        Method("tent", OURS, trains="bn-affine", description="ours' loss, BN affine only"),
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
    """The first registered method whose compiled step is ``name``'s: the same terms, the
    same trainables and loss settings (``ours-original`` and ``ours-no-aug`` → ``ours``:
    whether a batch holds augmented views is the batch's ``aug``, not the step's), so they
    share one compile (``step.cached_step``)."""
    method = get_method(name)
    same = lambda m: (m.terms, m.trains, m.loss)
    return next(m.name for m in METHODS.values() if same(m) == same(method))


def term_names(method: Method, config: LossConfig) -> tuple[str, ...]:
    """The terms one step evaluates: the method's, with ``chamfer`` and ``normal``
    merged into ``chamfer+normal`` under ``config.shared_pose``."""
    names = method.terms
    if config.shared_pose and "chamfer" in names and "normal" in names:
        names = tuple("chamfer+normal" if n == "chamfer" else n for n in names if n != "normal")
    return names
