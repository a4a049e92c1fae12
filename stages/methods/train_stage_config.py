"""The settings of every trained stage, in one validated, frozen dataclass.

:class:`TrainStageConfig` is what the ``train_day``, ``pretrain_sie``, ``train_denoiser`` and
``train_night.<variant>`` stages read (params sections ``train_common`` merged with the
stage's own section, see :mod:`stages.tooling.pipeline`). It is defined here, beside the methods that
read it, and re-exported by :mod:`stages.dag.train` (the stage module), so that the method
modules can import it without importing the stage.

Sections (each a nested mapping in params.yaml)::

    method              a registered method (stages.methods.registry): md2 | rnw | steps |
                        sie_md2 | sie | denoiser
    init                scratch | day   (depth + pose nets of a night method start from the
                        day model; see TrainStageConfig.init)
    input_enhancement   none | he | clahe | mcie   (applied to the triplet before the nets)
    mask                none | mh | muc            (STEPS's photometric pixel weight)
    joint               STEPS: train the SIE with the depth losses (false = "separate")
    sie_init            pretrained | scratch       (STEPS: start the SIE from pretrain_sie)
    denoise             run the frozen denoiser on night frames before everything
    unit                steps | epochs             (unit of engine.max_steps and engine.step_at)
    model               networks (ModelConfig)
    loss                loss weights and mask settings (LossConfig)
    data                splits, resolution, validation subset (DataConfig)
    enhancement         classical input-enhancement settings (EnhancementConfig)
    sie                 the SIE network / loss (stages.enhance.sie.SIEConfig)
    denoiser            the blind-spot denoiser (stages.enhance.denoiser.DenoiserConfig)
    engine              the training loop (stages.training.TrainConfig)

Every number's origin is docs/method.md sections 2-4 (the release's values are the defaults
where the release has one). The checks that concern one method live in its task class
(``validate_config``), called from :meth:`TrainStageConfig.validate`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Mapping

from stages.config import ConfigError, build, to_dict
from stages.datasets.triplets import VIEWS
from stages.depth.nets import MAX_SCALES, MIN_INPUT_SIZE
from stages.enhance.denoiser import DenoiserConfig
from stages.enhance.sie import SIEConfig
from stages.methods.registry import method_class
from stages.training import TrainConfig

#: ``loss.photometric_resolution``: where the photometric terms of scale s are computed
#: (stages/methods/depth/md2.py, multiscale_photometric_loss).
PHOTOMETRIC_RESOLUTIONS = ("full", "per_scale", "per_scale_grid", "per_scale_sfm")
#: edge-aware smoothness of the first (Monodepth2) or the second differences of the disparity
SMOOTHNESS_ORDERS = (1, 2)


@dataclass(frozen=True)
class ModelConfig:
    """Depth, pose and discriminator networks (docs/method.md section 2)."""

    encoder_layers: int = field(default=18, metadata={"choices": (18, 34, 50),
                                                      "help": "depth encoder ResNet depth (release: 50)"})
    encoder_width: float = field(default=1.0, metadata={"gt": 0, "max": 4,
                                                        "help": "depth net channel multiplier (1 = release)"})
    pose_layers: int = field(default=18, metadata={"choices": (18, 34, 50), "help": "pose encoder depth (release: 18)"})
    pose_width: float = field(default=1.0, metadata={"gt": 0, "max": 4, "help": "pose net channel multiplier"})
    num_scales: int = field(default=4, metadata={"min": 1, "max": MAX_SCALES,
                                                 "help": "disparity scales in the loss (release: 5 nets outputs, 4 in MD2)"})
    min_depth: float = field(default=0.1, metadata={"gt": 0, "help": "depth at disparity 1, metres"})
    max_depth: float = field(default=100.0, metadata={"gt": 0, "help": "depth at disparity 0, metres"})
    imagenet_weights: str = field(default="", metadata={"help": "torchvision-format ResNet .pth for the depth "
                                                        "encoder ('' = none; needs width 1)"})
    pose_imagenet_weights: str = field(default="", metadata={"help": "same for the pose encoder ('' = none)"})
    pose_init_translation: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0),
        metadata={"help": "initial pose-net translation (x, y, z) in time order, depth-net units; "
                          "(0, 0, -0.01) = 'the camera moves forward' (0 = as released)"})
    init_depth: float | None = field(
        default=None,
        metadata={"gt": 0, "help": "depth (depth-net units) the untrained depth net predicts everywhere, set by the "
                                   "disparity heads' bias; null = the release's sigmoid(0), about 0.2 m for 0.1-100 m. "
                                   "Keep it consistent with pose_init_translation (see docs/findings.md#the-day-prior-and-its-bounds)"})
    disc_width: float = field(default=1.0, metadata={"gt": 0, "max": 4,
                                                     "help": "discriminator width on 64-128-256-512 (release: 1)"})
    pool_size: int = field(default=50, metadata={"min": 0, "help": "pool of past fakes for D (release: 50)"})

    def validate(self, section: str) -> None:
        if not self.min_depth < self.max_depth:
            raise ConfigError(f"{section}.min_depth ({self.min_depth}) must be below max_depth ({self.max_depth})")
        if self.init_depth is not None and not self.min_depth < self.init_depth < self.max_depth:
            raise ConfigError(f"{section}.init_depth ({self.init_depth}) must lie between min_depth ({self.min_depth}) "
                              f"and max_depth ({self.max_depth})")


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and mask parameters (docs/method.md sections 3 and 4)."""

    ssim_alpha: float = field(default=0.85, metadata={"min": 0, "max": 1, "help": "SSIM share of the photometric error"})
    smoothness: float = field(default=1e-3, metadata={"min": 0, "help": "edge-aware smoothness weight (divided by 2^s)"})
    smoothness_order: int = field(default=1, metadata={
        "choices": SMOOTHNESS_ORDERS,
        "help": "edge-aware smoothness of the disparity's first (Monodepth2) or second differences (0 on planes)"})
    mask_out_of_view: bool = field(default=False, metadata={
        "help": "warped terms sampling outside their source lose the per-pixel minimum (Monodepth2: compared "
                "with the repeated border)"})
    automask: bool = field(default=True, metadata={"help": "Monodepth2 identity automasking"})
    photometric_resolution: str = field(default="full", metadata={
        "choices": PHOTOMETRIC_RESOLUTIONS,
        "help": "photometric terms of scale s at full size (Monodepth2, the release) or at the "
                "disparity's size (Monodepth; docs/method.md, deviations)"})
    gan_weight: float = field(default=4e-4, metadata={"min": 0, "help": "RNW/STEPS GAN weight for G and D (0 = no prior)"})
    sie_weight: float = field(default=0.15, metadata={"min": 0, "help": "STEPS: S_weight of the SIE loss (0.15 nuScenes, 0.1 RobotCar)"})
    mask_a: float = field(default=0.1, metadata={"min": 0, "max": 1, "help": "M_uc: la = min + a (median - min)"})
    mask_b: float = field(default=0.9, metadata={"min": 0, "max": 1, "help": "M_uc: lb = max - b (max - median)"})
    mask_p: float = field(default=5.0, metadata={"min": 0, "help": "M_uc fall-off below la"})
    mask_q: float = field(default=5.0, metadata={"min": 0, "help": "M_uc fall-off above lb"})
    mask_lb_floor: float = field(default=0.92, metadata={"min": 0, "help": "M_uc: lb is floored here (release: 0.92)"})
    mh_low: float = field(default=20.0, metadata={"min": 0, "max": 255, "help": "M_h: lowest kept grey level (0..255)"})
    mh_high: float = field(default=200.0, metadata={"min": 0, "max": 255, "help": "M_h: highest kept grey level"})
    static_mask: bool = field(default=False, metadata={"help": "RNW's static mask on the identity errors"})
    static_quantile: float = field(default=0.2, metadata={"min": 0, "max": 1, "help": "static mask: per-image quantile (0.2 nuScenes)"})
    static_momentum: float = field(default=0.98, metadata={"min": 0, "max": 0.9999, "help": "static mask: EWMA momentum"})
    feature_metric: float = field(default=0.0, metadata={
        "min": 0, "help": "weight of FeatDepth's feature-metric term on unit-scale features (0 = none; > 0 trains "
                          "a feature net beside the depth net, or uses feature_net_weights' frozen; "
                          "stages/depth/feature_metric.py)"})
    feature_dis: float = field(default=1e-3, metadata={"min": 0, "help": "feature net: discriminative weight (FeatDepth: 1e-3)"})
    feature_cvt: float = field(default=1e-3, metadata={"min": 0, "help": "feature net: convergent weight (FeatDepth: 1e-3)"})
    feature_net_weights: str = field(default="", metadata={
        "help": "feature_metric > 0: a checkpoint (or run folder) of method feature_net whose feature net is used "
                "frozen, as FeatDepth's mono_fm does ('' = train one beside the depth net)"})

    def validate(self, section: str) -> None:
        if self.mh_low > self.mh_high:
            raise ConfigError(f"{section}.mh_low ({self.mh_low}) must not exceed mh_high ({self.mh_high})")
        if self.feature_net_weights and self.feature_metric <= 0:
            raise ConfigError(f"{section}.feature_net_weights: a frozen feature net ({self.feature_net_weights!r}) "
                              f"is used only by the feature-metric term; set {section}.feature_metric > 0 or leave it ''")


@dataclass(frozen=True)
class DataConfig:
    """Which frames a stage trains and validates on, at which resolution."""

    train_split: str = field(default="night_train", metadata={"help": "split the task trains on"})
    train_views: str = field(default="frames", metadata={
        "choices": VIEWS,
        "help": "what training feeds the nets: the split's frames, or the matched day renderings of a night "
                "split's frames (same views, poses and scene, daylight): the oracle row of a night method"})
    val_split: str = field(default="night_val", metadata={"help": "split for model selection ('' = none; never a test split for night methods)"})
    day_split: str = field(default="day_train", metadata={"help": "unpaired day frames for the GAN prior (rnw, steps)"})
    height: int = field(default=96, metadata={"gt": 0, "help": "network input height (multiple of 32)"})
    width: int = field(default=320, metadata={"gt": 0, "help": "network input width (multiple of 32)"})
    frame_ids: tuple[int, ...] = field(default=(0, -1, 1), metadata={"help": "frames per sample, 0 first (the target)"})
    augment: bool = field(default=False, metadata={"help": "flip + colour jitter (consistent over the triplet)"})
    max_val_images: int = field(default=16, metadata={"min": 0, "help": "N frames spread evenly over val_split (0 = all)"})
    val_gt: str = field(default="auto", metadata={"choices": ("auto", "dense", "sparse"),
                                                  "help": "GT for validation abs_rel (auto: dense when present)"})
    val_views: str = field(default="frames", metadata={
        "choices": VIEWS,
        "help": "what validation feeds the net: the split's frames, or (day prior) the matched day renderings of "
                "a night split's frames (same view and GT, daylight): a day validation set without a test split"})

    def validate(self, section: str) -> None:
        if not self.frame_ids or self.frame_ids[0] != 0 or len(set(self.frame_ids)) != len(self.frame_ids):
            raise ConfigError(f"{section}.frame_ids: {list(self.frame_ids)} must start with 0 and have no repeats")
        if self.height % 32 or self.width % 32 or min(self.height, self.width) < MIN_INPUT_SIZE:
            raise ConfigError(
                f"{section}.height/width: {self.height}x{self.width} must be multiples of 32 (the encoder's stride) "
                f"and at least {MIN_INPUT_SIZE} (the decoder's reflect padding needs 2 pixels at 1/32)"
            )


@dataclass(frozen=True)
class EnhancementConfig:
    """Classical input enhancement (stages.enhance.classical) when input_enhancement != none."""

    he_mode: str = field(default="luma", metadata={"choices": ("luma", "rgb"), "help": "HE/CLAHE on luma or per channel"})
    clahe_clip_limit: float = field(default=2.0, metadata={"gt": 0, "help": "OpenCV CLAHE clip limit"})
    clahe_grid: int = field(default=8, metadata={"min": 1, "help": "OpenCV CLAHE tiles per side"})
    mcie_clip_ratio: float = field(default=0.004, metadata={"gt": 0, "max": 1, "help": "MCIE bin clip (share of pixels)"})


# Keys that do not change what is trained (compared on resume only through the rest).
_FREE_KEYS = ("data.max_val_images", "data.val_split", "data.val_gt", "data.val_views")


@dataclass(frozen=True)
class TrainStageConfig:
    """One trained stage: which method, how it is built, trained and validated.

    ``init`` decides how the depth and pose nets of a *night* method start: "scratch" (or the
    ImageNet files in ``model.imagenet_weights`` / ``model.pose_imagenet_weights``) or "day"
    (copied from the train_day checkpoint). "day" is the default and the stand-in for the
    release's ImageNet initialisation, which cannot be downloaded here (docs/method.md section 8):
    every night method gets the same start. Evidence (default SynthNight, 64x192, ResNet-18
    x0.5, batch 4): MonoDepth2 from scratch needs ~300 steps to get below the ground-plane
    sanity row on day_test (abs_rel 0.55 at 100 steps, 0.50 at 200, 0.35 at 300, 0.32 at
    600; ground plane 0.475, constant 0.61), i.e. the whole 3-minute night budget, while the
    day model at step 600 already scores 0.353 on night_val (ground plane 0.49, constant 0.52),
    so the night methods differ by what they add, not by how far they got from noise.
    """

    method: str = field(default="md2", metadata={"help": "what to train: a registered method (stages.methods.registry)"})
    init: str = field(default="day", metadata={"choices": ("scratch", "day"),
                                               "help": "depth+pose start for night methods (train_day itself: scratch)"})
    input_enhancement: str = field(default="none", metadata={"choices": ("none", "he", "clahe", "mcie"),
                                                             "help": "classical enhancement of the triplet before the nets"})
    mask: str = field(default="none", metadata={"choices": ("none", "mh", "muc"),
                                                "help": "STEPS photometric pixel weight (M_h, M_uc; other methods: none)"})
    joint: bool = field(default=True, metadata={"help": "STEPS: depth losses train the SIE (false = frozen, 'separate')"})
    sie_init: str = field(default="pretrained", metadata={"choices": ("pretrained", "scratch"),
                                                          "help": "STEPS: SIE from the pretrain_sie checkpoint or scratch"})
    denoise: bool = field(default=False, metadata={"help": "frozen denoiser on night frames first (needs its checkpoint)"})
    unit: str = field(default="steps", metadata={"choices": ("steps", "epochs"),
                                                 "help": "unit of engine.max_steps and engine.step_at (the "
                                                         "other engine counts stay in steps)"})
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    enhancement: EnhancementConfig = field(default_factory=EnhancementConfig)
    sie: SIEConfig = field(default_factory=SIEConfig)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    engine: TrainConfig = field(default_factory=TrainConfig)

    def validate(self, section: str) -> None:
        method_class(self.method, f"{section}.method").validate_config(self, section)

    def require_defaults(self, section: str, keys: tuple[str, ...]) -> None:
        """ConfigError naming the first of ``keys`` (top-level fields) not at its default:
        settings that mean nothing for the method."""
        defaults = {f.name: f.default for f in fields(self)}
        for key in keys:
            if getattr(self, key) != defaults[key]:
                raise ConfigError(f"{section}.{key}: {getattr(self, key)!r} has no meaning for method {self.method!r}")

    @property
    def is_depth(self) -> bool:
        """A depth method (validated on depth GT, loadable as a predictor)."""
        return method_class(self.method).is_depth

    @property
    def uses_prior(self) -> bool:
        """The method's batches carry unpaired day frames for its GAN prior (RNW and STEPS
        unless ``loss.gan_weight`` is 0)."""
        return method_class(self.method).uses_day_frames(self)


def flatten(mapping: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`flatten`."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def task_hparams(cfg: TrainStageConfig) -> dict[str, Any]:
    """The stage config without the engine section, flattened (``"model.encoder_layers"``),
    as stored in every checkpoint (``state["task"]``): the engine refuses to resume when one
    of these differs and names the key, and :func:`config_from_hparams` rebuilds the config
    from it (the engine stores its own section as ``state["config"]``). The keys in
    ``_FREE_KEYS`` only change validation and are left out of the resume comparison."""
    plain = to_dict(cfg)
    plain.pop("engine")
    flat = flatten(plain)
    return {k: v for k, v in flat.items() if k not in _FREE_KEYS}


def validation_settings(cfg: TrainStageConfig) -> dict[str, Any]:
    """The ``_FREE_KEYS`` of ``cfg`` (flattened): which validation set the run scores, stored
    with its best score so that a resume on another set does not compare the two."""
    flat = flatten(to_dict(cfg))
    return {k: flat[k] for k in _FREE_KEYS}


def config_from_hparams(hparams: Mapping[str, Any], engine: Mapping[str, Any] | None = None,
                        where: str = "checkpoint") -> TrainStageConfig:
    """Rebuild a :class:`TrainStageConfig` from :func:`task_hparams` (+ the engine section)."""
    data = unflatten(hparams)
    if engine is not None:
        data["engine"] = dict(engine)
    known = {f.name for f in fields(TrainStageConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: stage config has unknown section(s) {unknown}; was it written by another version?")
    return build(TrainStageConfig, data, where)
