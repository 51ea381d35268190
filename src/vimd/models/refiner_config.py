"""The refiner's options as a few typed parts (``model.net.<part>.<key>`` in the configs).

Each part is a frozen dataclass that checks itself once, naming the config key in its error;
:class:`vimd.models.refiner.VIMDRefiner` takes one of each (or a plain mapping of its fields,
as Hydra passes a ``DictConfig``: :func:`as_config`). The defaults are the paper's refiner
(``model=vimd_paper``); ``conf/model/vimd.yaml`` is the benchmarked one. Combinations that
make no sense cannot be written: the pose alignment is a part of the patch cost, a cost with
neither the feature nor the patch part is refused.

The flat ``model.net.*`` keys of checkpoints written before these parts existed are mapped
onto them by :func:`vimd.models.refiner_upgrade.upgrade_flat_refiner_config`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, TypeVar

from vimd.models.context import NormKind
from vimd.ops.resize import RESIZE_MODES, ResizeMode

KEY = "model.net"
NORMS = ("batch", "instance", "group", "none")
DepthEncoding = Literal["fixed", "log_mean"]
ScaffoldEncoding = Literal["minmax", "log"]
InitBase = Literal["ga", "scaffold"]
InitScale = Literal["relu", "exp"]
OutputUpsample = Literal["depth", "scale"]
InvalidCost = Literal["zero", "consistent"]
INVALID_COSTS: tuple[str, ...] = ("zero", "consistent")
# The strides at which the patch cost may be evaluated inside a 4x4 feature cell.
PATCH_STEPS = (1, 2, 4)


class RefinerConfigError(ValueError):
    """A refiner option has a value it cannot take; the message names the config key."""


def _one_of(key: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise RefinerConfigError(f"{key}={value!r}; expected one of {list(allowed)}")


def _positive_int(key: str, value: object, minimum: int = 1) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise RefinerConfigError(f"{key}={value!r} must be an integer >= {minimum}")


def _positive(key: str, value: object) -> None:
    if not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
        raise RefinerConfigError(f"{key}={value!r} must be a finite number > 0")


@dataclass(frozen=True)
class WidthsConfig:
    """Channels and normalisation of the refiner's networks (``model.net.widths``)."""

    KEY: ClassVar[str] = f"{KEY}.widths"
    NESTED: ClassVar[dict[str, type]] = {}

    hidden: int = 128  # GRU hidden state (the paper's 128)
    context: int = 32  # context features beside the hidden state (paper 32)
    projection: int = 32  # projection of [depth, cost] into the GRU (paper 32)
    head: int = 16  # the output heads at stride 2 and at the working size (research code 32)
    context_stage: int = 48  # the context encoder's stride-2 stage (its stride-4 stage: x2)
    context_norm: NormKind = "batch"  # normalisation inside the context encoder

    def __post_init__(self) -> None:
        for name in ("hidden", "context", "head", "context_stage"):
            _positive_int(f"{self.KEY}.{name}", getattr(self, name))
        _positive_int(f"{self.KEY}.projection", self.projection, 2)
        _one_of(f"{self.KEY}.context_norm", self.context_norm, NORMS)


@dataclass(frozen=True)
class InputsConfig:
    """How the depth planes enter the networks (``model.net.inputs``).

    ``depth``: ``fixed`` (``(Z - ga_mean) / ga_std``, VOID's statistics, the paper) or
    ``log_mean`` (``log(Z / geometric mean of Z_GA)`` per image: a hall at 8 m and a table at
    0.5 m look alike). ``scaffold``: ``minmax`` (the min-max normalised scaffold, the paper) or
    ``log`` (``log`` of the raw ratios, which keeps the size of the correction the sparse points
    ask for). ``knots``: two more planes, the density of scaffold knots and their mean log
    ratio, so the network knows where the scaffold is measured and where interpolated.
    """

    KEY: ClassVar[str] = f"{KEY}.inputs"
    NESTED: ClassVar[dict[str, type]] = {}

    depth: DepthEncoding = "fixed"
    scaffold: ScaffoldEncoding = "minmax"
    knots: bool = False
    # Normalisation of the fixed / min-max encodings (VI-Depth's dpt_hybrid / void_150).
    ga_mean: float = 0.729
    ga_std: float = 0.210
    scaffold_mean: float = 0.404
    scaffold_std: float = 0.117
    resize: ResizeMode = "bicubic"  # interpolation of images and depth planes to working size

    def __post_init__(self) -> None:
        _one_of(f"{self.KEY}.depth", self.depth, ("fixed", "log_mean"))
        _one_of(f"{self.KEY}.scaffold", self.scaffold, ("minmax", "log"))
        _one_of(f"{self.KEY}.resize", self.resize, RESIZE_MODES)
        _positive(f"{self.KEY}.ga_std", self.ga_std)
        _positive(f"{self.KEY}.scaffold_std", self.scaffold_std)


@dataclass(frozen=True)
class InitConfig:
    """Where the iterations start and how predictions reach the native size
    (``model.net.init``).

    ``base``: ``ga`` (the paper) or ``scaffold`` (``Z_GA * scaffold_raw``, the no-learning
    baseline, so the network learns a residual). ``scale``: ``relu`` (``ReLU(1 + x)``, the
    paper) or ``exp`` (``exp(2 tanh(x / 2))``, never a dead gradient). ``upsample``: ``depth``
    (bicubic of the low-resolution inverse depth, the paper) or ``scale`` (the native base times
    the upsampled scale field, so the prior's full-resolution edges survive).
    """

    KEY: ClassVar[str] = f"{KEY}.init"
    NESTED: ClassVar[dict[str, type]] = {}

    base: InitBase = "ga"
    scale: InitScale = "relu"
    upsample: OutputUpsample = "depth"

    def __post_init__(self) -> None:
        _one_of(f"{self.KEY}.base", self.base, ("ga", "scaffold"))
        _one_of(f"{self.KEY}.scale", self.scale, ("relu", "exp"))
        _one_of(f"{self.KEY}.upsample", self.upsample, ("depth", "scale"))


@dataclass(frozen=True)
class FeatureCostConfig:
    """The paper's cosine cost of learned stride-4 features (``model.net.cost.features``)."""

    KEY: ClassVar[str] = f"{KEY}.cost.features"
    NESTED: ClassVar[dict[str, type]] = {}

    dim: int = 64  # feature channels (paper 64)
    model: str = "resnet18"  # timm model name of the trunk
    # Local ImageNet weights of the trunk (None: random); nothing is downloaded.
    pretrained_path: str | None = None

    def __post_init__(self) -> None:
        _positive_int(f"{self.KEY}.dim", self.dim)
        if not isinstance(self.model, str) or not self.model:
            raise RefinerConfigError(f"{self.KEY}.model={self.model!r} must be a timm model name")


@dataclass(frozen=True)
class PoseAlignmentConfig:
    """Gauss-Newton steps of direct photometric alignment of each reference to the target with
    the initial depth, before the iterations (``model.net.cost.patches.pose_alignment``;
    :mod:`vimd.ops.pose_refinement`). The cost's optimum follows the VIO pose error, not the
    true depth; the prior (the VIO error per axis) keeps what the image cannot determine."""

    KEY: ClassVar[str] = f"{KEY}.cost.patches.pose_alignment"
    NESTED: ClassVar[dict[str, type]] = {}

    iterations: int = 5
    prior_rotation_deg: float = 0.25
    prior_translation_m: float = 0.005

    def __post_init__(self) -> None:
        _positive_int(f"{self.KEY}.iterations", self.iterations)
        _positive(f"{self.KEY}.prior_rotation_deg", self.prior_rotation_deg)
        _positive(f"{self.KEY}.prior_translation_m", self.prior_translation_m)


@dataclass(frozen=True)
class PatchCostConfig:
    """Zero-mean 3x3 grey patches compared at the working resolution, pooled to the feature
    cells (``model.net.cost.patches``): at small working sizes a 10 % depth error moves a pixel
    by less than a stride-4 feature pixel, which the patches still resolve. ``step``: the cost
    at every ``step``-th pixel of a cell in each direction (at 2 the four 3x3 patches still
    cover the 4x4 cell, for a quarter of the warps)."""

    KEY: ClassVar[str] = f"{KEY}.cost.patches"
    NESTED: ClassVar[dict[str, type]] = {"pose_alignment": PoseAlignmentConfig}

    step: int = 1
    pose_alignment: PoseAlignmentConfig | None = None  # None: the VIO poses as given

    def __post_init__(self) -> None:
        if self.step not in PATCH_STEPS:
            raise RefinerConfigError(
                f"{self.KEY}.step={self.step!r}; expected one of {PATCH_STEPS}"
            )


@dataclass(frozen=True)
class CostConfig:
    """The multi-view cost and how the update reads it (``model.net.cost``;
    :class:`vimd.models.cost.MultiViewCost`).

    ``hypotheses``: inverse-depth factors at which each cost is evaluated (``[1.0]``: the
    paper's one cost at the current depth; ``[0.9, 1.0, 1.1]`` shows in which direction the
    match improves). ``validity``: append the fraction of references whose warp lands inside the
    image. ``invalid``: what an invalid warp costs, ``zero`` (the paper's code) or
    ``consistent`` (over the references that see the pixel at every hypothesis:
    :mod:`vimd.models.cost_volume`). ``contrast``: the update reads each cost as the centre's
    level and the other hypotheses' differences from it. ``vertex``: two more inputs per cost,
    the Newton step to the vertex of the parabola through the centre and its neighbours and its
    curvature. ``features`` / ``patches``: the two costs (``None``: not computed); at least one.
    """

    KEY: ClassVar[str] = f"{KEY}.cost"
    NESTED: ClassVar[dict[str, type]] = {
        "features": FeatureCostConfig,
        "patches": PatchCostConfig,
    }

    hypotheses: tuple[float, ...] = (1.0,)
    validity: bool = False
    invalid: InvalidCost = "zero"
    contrast: bool = False
    vertex: bool = False
    features: FeatureCostConfig | None = field(default_factory=FeatureCostConfig)
    patches: PatchCostConfig | None = None

    def __post_init__(self) -> None:
        hypotheses = tuple(float(h) for h in self.hypotheses)
        object.__setattr__(self, "hypotheses", hypotheses)
        if not hypotheses or min(hypotheses) <= 0:
            raise RefinerConfigError(
                f"{self.KEY}.hypotheses={list(hypotheses)} must be positive inverse-depth factors"
            )
        _one_of(f"{self.KEY}.invalid", self.invalid, INVALID_COSTS)
        if self.vertex and not _has_neighbours(hypotheses):
            raise RefinerConfigError(
                f"{self.KEY}.vertex=true needs {self.KEY}.hypotheses with a factor either side "
                f"of the one closest to 1 (got {list(hypotheses)})"
            )
        if self.features is None and self.patches is None:
            raise RefinerConfigError(
                f"{self.KEY}: set {self.KEY}.features or {self.KEY}.patches (the update needs a "
                "cost); both null leaves none"
            )

    @property
    def centre(self) -> int:
        """Index of the hypothesis closest to the current depth (factor 1)."""
        return min(range(len(self.hypotheses)), key=lambda i: abs(self.hypotheses[i] - 1.0))


def _has_neighbours(hypotheses: tuple[float, ...]) -> bool:
    centre = min(hypotheses, key=lambda h: abs(h - 1.0))
    return min(hypotheses) < centre < max(hypotheses)


@dataclass(frozen=True)
class LayoutConfig:
    """How the refiner runs, not what it computes (``model.net.layout``).

    ``channels_last``: convolutions in NHWC (faster oneDNN convs on the CPU).
    ``upsample_intermediate``: at inference also bring the intermediate predictions to the
    native size (off: only the final one; the ``*_lowres`` lists hold all either way).
    """

    KEY: ClassVar[str] = f"{KEY}.layout"
    NESTED: ClassVar[dict[str, type]] = {}

    channels_last: bool = True
    upsample_intermediate: bool = False


ConfigT = TypeVar("ConfigT")


def as_config(cls: type[ConfigT], value: object, optional: bool = False) -> ConfigT | None:
    """``value`` as a ``cls`` config: an instance as it is, a mapping (a ``DictConfig`` too) of
    its fields, ``None`` for the defaults (or ``None`` itself where the part is ``optional``).

    Raises:
        RefinerConfigError: naming the keys ``cls`` does not have.
    """
    key: str = cls.KEY  # type: ignore[attr-defined]
    if value is None:
        return None if optional else cls()
    if isinstance(value, cls):
        return value
    if not isinstance(value, Mapping):
        raise RefinerConfigError(f"{key} must be a mapping of its options, not {value!r}")
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(str(k) for k in value if k not in names)
    if unknown:
        raise RefinerConfigError(
            f"{key}: unknown key(s) {', '.join(f'{key}.{k}' for k in unknown)}; expected "
            f"{sorted(names)}"
        )
    nested: dict[str, type] = cls.NESTED  # type: ignore[attr-defined]
    kwargs: dict[str, Any] = {}
    for name, item in value.items():
        if name in nested:
            kwargs[name] = as_config(nested[name], item, optional=True)
        elif isinstance(item, Sequence) and not isinstance(item, str):
            kwargs[name] = tuple(item)  # a list, or Hydra's ListConfig
        else:
            kwargs[name] = item
    return cls(**kwargs)
