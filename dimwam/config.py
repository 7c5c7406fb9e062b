"""Configurations of the world action model and its training, and the named presets
(docs/design.md, "Model" and "Scale").

Every knob is a field of a frozen dataclass with a one-line reason for its default; module-level configs live
beside their code (EncoderConfig in encoder.py, BackboneConfig in backbone.py, FlowConfig in flow.py,
MemoryConfig in memory.py) and are composed here. Presets are Python values looked up by name:

    debug    tiny, seconds on a CPU: for tests and the end-to-end smoke test
    default  one task's 50 demonstrations trained in <= 30 min on 2 CPU cores (timings in the docstring below)
    paper    the paper's settings (Sec. IV implementation details), for a GPU

Variants are configurations of the same code (docs/design.md, "Model"): `lingbot-va` (no memory), `1x32`, `4x8`,
`8x12` (the paper's DiM-WAM) and `8x12-noprog` (no progress head). `get_preset("default/4x8")` or
`get_preset("default", variant="4x8")`; a typo gets a "did you mean".

Sizing of `default` (bench/train.py, torch 2.13 CPU, 1 thread, 100-frame episodes, CPU-seconds so that the
numbers hold on a shared machine): one AdamW step on 4 windows x 30 segments costs 1.1 CPU-s with the 8 x 12
memory (~110 segments per CPU-s) and 0.7 CPU-s without (~170). 1,500 steps = 180k segments, ~33 epochs of 50
demonstrations of ~110 frames, in ~28 CPU-min: under 30 min on 2 cores. Measured end to end on an idle
2-core machine (`dimwam train data/pbb`, torch's default two threads, 50 put_back_block demonstrations):
17 min 41 s for DiM-WAM 8 x 12, and 0.42 s per step (~11 min) for the baseline. LingBot-VA's 2 x 2 latent patches
(32 tokens per frame instead of 8) halve the throughput, hence 4 x 4; the window is the paper's 30 frames,
which the tasks' evidence gaps are built around (pipeline/tasks/base.py).
"""

import dataclasses
import difflib
import json
from dataclasses import dataclass, field, replace

from dimwam import observation
from dimwam.backbone import BackboneConfig
from dimwam.bc import BCConfig
from dimwam.encoder import EncoderConfig
from dimwam.errors import DimwamError
from dimwam.flow import FlowConfig
from dimwam.memory import MemoryConfig

class PresetError(DimwamError, ValueError):
    """An unknown preset or variant name (a DimwamError, and a ValueError for library callers)."""


@dataclass(frozen=True)
class ObjectiveConfig:
    """What `WorldActionModel.loss` computes (eq:complete_objective) and the training-time augmentations."""

    # weight of L_video (eq:complete_objective: 1); 0 trains the actions alone, a rung of issue 22's ladder
    # (docs/results.md), not in the paper: the noisy video tokens are then left out (they affect only L_video, so
    # the actions are the same at 2/3 of the tokens) and the video term reads 0
    lambda_video: float = 1.0
    lambda_div: float = 1e-3  # weight of L_div (Sec. IV: lambda_div = 1e-3)
    lambda_prog: float = 1e-2  # weight of L_prog (Sec. IV: lambda_prog = 1e-2)
    # probability a sample's clean video history is re-noised (LingBot-VA; docs/design.md, "Model")
    noisy_history_p: float = 0.5
    kv_dropout: float = 0.3  # clean history tokens dropped from the attention context in training (Sec. IV)
    truncation: int = 4  # memory writes a loss backpropagates into: four-segment truncated BPTT (Sec. IV)
    segments: int = 30  # S: segments per training window, one transformer pass; = the window, so training sees
    # the context lengths inference sees
    skip_video_prob: float = 0.0  # noisy actions trained without their segment's video (Fast-WAM); 0 = LingBot-VA
    # probability a training window hides its executed-action history (the clean action tokens) from every other
    # token but the latest executed action: against the "copycat" policy that continues its own motion and ignores
    # the cameras (docs/design.md, "Model"); 0 = LingBot-VA, not in the paper
    action_history_dropout: float = 0.0
    # executed actions a hidden history still shows: the latest `history_actions` of the previous segment (1: the
    # commanded position only, as trained so far; actions_per_segment: the latest executed chunk, i.e. the motion
    # too, so that a policy can tell the start of a hold from its end); not in the paper
    history_actions: int = 1
    # only segments that see a whole window of history carry loss (position >= window - 1 in the training window,
    # or a window from the episode's first frame), as every decision after the first window does at inference; a
    # window starting mid-episode otherwise trains its first segments on a truncated history (the first one
    # blind). Use with segments > window (e.g. 2 x window) to keep samples per window; not in the paper
    full_context: bool = False
    # the action chunk regressed instead of denoised: trained at noise level 1 with zero noise (target -x, an MSE),
    # predicted in one Euler step from zero noise (dimwam/wam.py); not in the paper, a rung of issue 22's ladder
    action_regression: bool = False

    def __post_init__(self):
        for name in ("lambda_video", "lambda_div", "lambda_prog"):
            if getattr(self, name) < 0:
                raise ValueError(f"ObjectiveConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("noisy_history_p", "skip_video_prob", "action_history_dropout"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"ObjectiveConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.kv_dropout < 1:
            raise ValueError(f"ObjectiveConfig.kv_dropout must be in [0, 1), got {self.kv_dropout}")
        if self.truncation < 1:
            raise ValueError(f"ObjectiveConfig.truncation must be >= 1, got {self.truncation}")
        if self.history_actions < 1:
            raise ValueError(f"ObjectiveConfig.history_actions must be >= 1, got {self.history_actions}")
        if self.segments < 2:
            raise ValueError(f"ObjectiveConfig.segments must be >= 2 (segment 0 carries no loss), got {self.segments}")

    @property
    def actions_see_history(self) -> bool:
        """Inference default: the predictions see the executed actions unless training always hid them."""
        return self.action_history_dropout < 1

    @property
    def actions_skip_video(self) -> bool:
        """Inference default: no imagined frame when the actions never saw one in training."""
        return self.skip_video_prob >= 1


@dataclass(frozen=True)
class ModelConfig:
    """The world action model: backbone + flow matching + optional DHEM (None = the LingBot-VA baseline)."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    memory: MemoryConfig | None = field(default_factory=MemoryConfig)  # 8 x 12 DHEM at the default width
    progress_head: bool = True  # the auxiliary progress objective (Sec. III-E); needs memory
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    # the behaviour-cloning reference (dimwam/bc.py) instead of the world action model; it reads the backbone's
    # shape fields (cameras, latents, action dim, J) and none of the others; None = the world action model
    bc: BCConfig | None = None

    def __post_init__(self):
        if self.bc is not None and (self.memory is not None or self.progress_head):
            raise ValueError("the BC reference has no memory and no progress head: set memory=None, progress_head=False")
        if self.memory is not None and self.memory.dim != self.backbone.d_model:
            raise ValueError(f"memory.dim ({self.memory.dim}) must equal backbone.d_model ({self.backbone.d_model}): "
                             "memory tokens are read into the backbone's attention")
        if self.objective.history_actions > self.backbone.actions_per_segment:
            raise ValueError(f"objective.history_actions ({self.objective.history_actions}) must be <= "
                             f"backbone.actions_per_segment ({self.backbone.actions_per_segment}): it keeps actions "
                             "of the latest executed chunk")
        if self.bc is not None and (self.backbone.action_horizon, self.flow.execute_segments) != (1, 1):
            raise ValueError("the BC reference has its own chunk: set model.bc.chunk and model.bc.execute, and leave "
                             "backbone.action_horizon and flow.execute_segments at 1")
        if self.flow.execute_segments > self.backbone.action_horizon:
            raise ValueError(f"flow.execute_segments ({self.flow.execute_segments}) must be <= backbone.action_horizon "
                             f"({self.backbone.action_horizon}): a decision executes segments of the chunk it predicted")
        if self.memory is None and self.progress_head:
            raise ValueError("progress_head=True needs memory: the head reads the memory tokens (eq:progress_prediction)")


LR_SCHEDULES = ("constant", "cosine")
PRECISIONS = ("fp32", "bf16")


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation loop (the stage `dimwam train` runs it)."""

    lr: float = 3e-4  # AdamW learning rate; from scratch, so far above the paper's fine-tuning 1e-5
    weight_decay: float = 0.01  # AdamW decoupled weight decay
    batch_size: int = 4  # episode windows per step: 120 segments at S = 30
    grad_accum: int = 1  # micro-batches per optimiser step
    steps: int = 1500  # optimiser steps; ~33 epochs of 50 demonstrations in < 30 min on 2 cores (bench/train.py)
    warmup: int = 100  # linear learning-rate warm-up steps
    # after the warm-up: "constant" (so far the default; the paper names no schedule) or "cosine", which decays
    # the rate to 0 at the run's last step (the `--steps` given, else `steps`), as Diffusion Policy trains
    lr_schedule: str = "constant"
    grad_clip: float = 1.0  # global gradient-norm clip (LingBot-VA clips at 2.0)
    seed: int = 0  # torch seed of the run
    # the loss's forward pass under autocast: "fp32" (none) or "bf16" (torch.autocast with bfloat16 on the training
    # device; the weights, gradients and optimiser stay fp32); not in a recipe yet (docs/design.md, "Training precision")
    precision: str = "fp32"

    def __post_init__(self):
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("batch_size", "grad_accum", "steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.warmup < 0:
            raise ValueError("TrainConfig.weight_decay and warmup must be >= 0")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")


@dataclass(frozen=True)
class DataConfig:
    """What the dataset must provide for this model."""

    # defaults: dimwam/observation.py, the one source of the observation settings
    cameras: tuple[str, ...] = observation.CAMERAS  # names, compared with the dataset's (pipeline/train_run.py)
    image_size: int = observation.IMAGE_SIZE  # rendered frame size; the autoencoder's input
    frame_stride: int = observation.FRAME_STRIDE  # control steps per rendered frame (= actions per latent frame)
    stride_m1: int = observation.TMC_STRIDE["M(1)"]  # input-frame subsampling for M(1) tasks (paper: 1)
    stride_mn: int = observation.TMC_STRIDE["M(n)"]  # input-frame subsampling for M(n) tasks (paper: 2)

    def __post_init__(self):
        if not self.cameras:
            raise ValueError("DataConfig.cameras must name at least one camera")
        for name in ("image_size", "frame_stride", "stride_m1", "stride_mn"):
            if getattr(self, name) < 1:
                raise ValueError(f"DataConfig.{name} must be >= 1, got {getattr(self, name)}")

    def stride(self, tmc: str) -> int:
        """Frame subsampling for a task-memory category, "M(1)" or "M(n)"."""
        if tmc not in ("M(1)", "M(n)"):
            raise PresetError(f"unknown task-memory category {tmc!r}: expected 'M(1)' or 'M(n)'")
        return self.stride_m1 if tmc == "M(1)" else self.stride_mn


# fields a Preset derives from others, never set on their own: field -> its source
DERIVED = {"encoder.image_size": "data.image_size", "model.backbone.cameras": "data.cameras",
           "model.backbone.latent_channels": "encoder.latent_channels",
           "model.backbone.latent_size": "data.image_size and encoder.widths",
           "variant": "model.memory and model.progress_head (dimwam train --memory, --no-progress-head)"}


@dataclass(frozen=True)
class Preset:
    name: str
    encoder: EncoderConfig
    model: ModelConfig
    train: TrainConfig
    data: DataConfig
    # which of VARIANTS the model is, derived from its memory shape and progress head ("bc": the BC reference;
    # None: a memory of none of their shapes, e.g. the debug preset's 2 x 4); recorded in every checkpoint
    variant: str | None = None

    def __post_init__(self):
        """Derive the shape fields (DERIVED) from the data and encoder configs: one source for each."""
        d = self.data
        e = replace(self.encoder, image_size=d.image_size)
        b = replace(self.model.backbone, cameras=len(d.cameras), latent_channels=e.latent_channels,
                    latent_size=e.latent_size)
        object.__setattr__(self, "encoder", e)  # frozen: derived once, here
        object.__setattr__(self, "model", replace(self.model, backbone=b))
        object.__setattr__(self, "variant", "bc" if self.model.bc is not None else variant_of(self.model))

    def for_task(self, tmc: str) -> "Preset":
        """The preset with the paper's stride for a task category: J = frame_stride x stride actions per segment."""
        J = self.data.frame_stride * self.data.stride(tmc)
        return replace(self, model=replace(self.model, backbone=replace(self.model.backbone, actions_per_segment=J)))


# -----------------------------------------------------------------------------
# variants: baselines and ablations as configurations (docs/design.md, "Model"; paper Table IV)

MEMORY_SHAPES = {"none": None, "1x32": (1, 32), "4x8": (4, 8), "8x12": (8, 12)}  # banks x slots
VARIANTS = {  # name -> (memory shape, progress head)
    "lingbot-va": ("none", False),
    "1x32": ("1x32", True),
    "4x8": ("4x8", True),
    "8x12": ("8x12", True),
    "8x12-noprog": ("8x12", False),
}


def variant_of(model: ModelConfig) -> str | None:
    """The name in VARIANTS of this model's memory shape and progress head, None if it is none of them."""
    mem = model.memory
    shape = "none" if mem is None else f"{mem.banks}x{mem.slots}"
    return next((v for v, s in VARIANTS.items() if s == (shape, model.progress_head)), None)


def _lookup(table, name, what):
    if name in table:
        return table[name]
    close = difflib.get_close_matches(name, list(table), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise PresetError(f"unknown {what} {name!r}{hint} (known: {', '.join(table)})")


def with_memory(preset: Preset, shape: str, progress_head: bool = True) -> Preset:
    """Replace the memory by one of MEMORY_SHAPES ("none" is the LingBot-VA baseline, without progress head)."""
    banks_slots = _lookup(MEMORY_SHAPES, shape, "memory shape")
    m = preset.model
    if banks_slots is None:
        return replace(preset, model=replace(m, memory=None, progress_head=False))
    base = m.memory or MemoryConfig(dim=m.backbone.d_model, proj_dim=max(8, m.backbone.d_model // 4))
    memory = replace(base, banks=banks_slots[0], slots=banks_slots[1])
    return replace(preset, model=replace(m, memory=memory, progress_head=progress_head))


# `dimwam train --model`: the world action model, or the behaviour-cloning reference (issue 22)
MODELS = ("wam", "bc")
# how the BC reference trains, per preset: its own optimiser settings, not the world action model's (a regression
# MLP takes a higher rate and larger batches); default: 240 decisions per step, 3,000 steps in 13-17 min of step time
# on one core beside other jobs (docs/notebook.md, session 15)
BC_TRAIN = {
    "debug": {"lr": 1e-3},
    "default": {"lr": 1e-3, "batch_size": 8, "steps": 3000, "warmup": 100, "lr_schedule": "cosine", "weight_decay": 1e-4},
    "paper": {"lr": 1e-3, "batch_size": 8, "grad_accum": 1, "steps": 3000, "warmup": 100, "lr_schedule": "cosine",
              "weight_decay": 1e-4},
}


def with_model(preset: Preset, model: str) -> Preset:
    """The preset for `model` ("wam": unchanged; "bc": the BC reference over the same window, no memory)."""
    _lookup({m: m for m in MODELS}, model, "model")
    if model == "wam":
        return preset
    m = preset.model
    window = m.backbone.window
    bc = BCConfig(window=window, frame_every=min(3, window))
    train = replace(preset.train, **BC_TRAIN.get(preset.name, BC_TRAIN["default"]))
    # the BC reference has its own chunk (model.bc.chunk, execute): the WAM's action horizon does not apply
    backbone, flow = replace(m.backbone, action_horizon=1), replace(m.flow, execute_segments=1)
    return replace(preset, model=replace(m, backbone=backbone, flow=flow, memory=None, progress_head=False, bc=bc),
                   train=train)


def with_variant(preset: Preset, variant: str) -> Preset:
    shape, prog = _lookup(VARIANTS, variant, "variant")
    return with_memory(preset, shape, prog)  # its variant is derived: `variant`


# -----------------------------------------------------------------------------
# presets


def _debug() -> Preset:
    D = 32
    return Preset(
        name="debug",
        encoder=EncoderConfig(latent_channels=4, widths=(8, 16, 16)),  # at data.image_size 32: 4 x 4 x 4
        model=ModelConfig(
            backbone=BackboneConfig(d_model=D, layers=2, heads=2, ffn_mult=2, patch=2, window=4, text_vocab=64,
                                    text_len=16, freq_dim=16),
            flow=FlowConfig(steps_video=2, steps_action=2),
            memory=MemoryConfig(banks=2, slots=4, dim=D, proj_dim=8, ffn_mult=2, progress_bins=4),
            objective=ObjectiveConfig(segments=6),
        ),
        train=TrainConfig(lr=1e-3, batch_size=2, steps=20, warmup=2),
        data=DataConfig(image_size=32),
    )


def _default() -> Preset:
    """The CPU-scale recipe of issue 22's ladder (docs/design.md, "The default recipe"; docs/results.md, "The
    ladder"): the rungs that keep the motor skill, each a declared deviation from the paper's training."""
    return Preset(
        name="default",
        encoder=EncoderConfig(),
        model=ModelConfig(
            # 16-action chunks at J = 4 (4 segments), 8 executed per decision, as the BC reference; the predicted
            # chunk packed 4 actions per noisy token (the step ~1.6x cheaper)
            backbone=BackboneConfig(action_horizon=4, actions_per_token=4),
            flow=FlowConfig(action_prediction="sample", execute_segments=2),  # the clean-chunk flow
            # the actions' loss alone (no noisy video tokens), no history augmentations; the actions never see
            # an imagined frame and always a hidden executed-action history (the suite's settings before)
            objective=ObjectiveConfig(lambda_video=0.0, skip_video_prob=1.0, action_history_dropout=1.0,
                                      noisy_history_p=0.0, kv_dropout=0.0),
        ),
        # the BC reference's optimiser and sample budget: 3,000 steps of 8 windows, cosine, light weight decay
        train=TrainConfig(lr=1e-3, batch_size=8, steps=3000, warmup=100, lr_schedule="cosine", weight_decay=1e-4),
        data=DataConfig(),
    )


def _paper() -> Preset:
    D = 512  # a GPU-sized backbone; the paper fine-tunes the 5.3B LingBot-VA, which cannot be reproduced here
    return Preset(
        name="paper",
        encoder=EncoderConfig(latent_channels=8, widths=(32, 64, 128)),  # at data.image_size 128: 8 x 16 x 16
        model=ModelConfig(
            backbone=BackboneConfig(d_model=D, layers=12, heads=8, patch=2, window=30),  # LingBot-VA 2x2
            memory=MemoryConfig(banks=8, slots=12, dim=D, proj_dim=128, progress_bins=10),  # 8 x 12, B = 10
            objective=ObjectiveConfig(lambda_div=1e-3, lambda_prog=1e-2, kv_dropout=0.3, truncation=4, segments=30),
        ),
        train=TrainConfig(lr=1e-5, batch_size=1, grad_accum=10, steps=1500, warmup=0),  # Sec. IV
        data=DataConfig(image_size=128, stride_m1=1, stride_mn=2),  # head + front, 128 x 128
    )


PRESETS = {"debug": _debug, "default": _default, "paper": _paper}


def get_preset(name: str, variant: str | None = None) -> Preset:
    """A preset by name, optionally as "preset/variant" or with variant=...; "did you mean" on typos."""
    if "/" in name:
        if variant is not None:
            raise PresetError(f"give the variant once: {name!r} already names one, and variant={variant!r}")
        name, variant = name.split("/", 1)
    preset = _lookup(PRESETS, name, "preset")()
    return with_variant(preset, variant) if variant is not None else preset


def override(preset: Preset, assignments) -> Preset:
    """The preset with `PATH=VALUE` assignments applied, e.g. "model.backbone.patch=2" or "train.lr=1e-4".

    PATH names fields of the nested config (see `dimwam train --help` for where they live); VALUE is parsed as
    JSON (numbers, true/false, null, lists) and must have the type the field holds, ints accepted for floats.
    All assignments are made first and every config's own checks run once on the result, so fields that must
    agree can be changed together; the shape fields of DERIVED follow their sources. A typo gets a "did you mean";
    the errors are PresetErrors.
    """
    if not assignments:
        return preset
    d = dataclasses.asdict(preset)
    for text in assignments:
        path, sep, raw = text.partition("=")
        if not sep or not path:
            raise PresetError(f"--set wants PATH=VALUE, e.g. model.backbone.patch=2; got {text!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw  # a bare string
        if path in DERIVED:
            raise PresetError(f"--set {path}: it follows {DERIVED[path]}; set that instead")
        _assign(d, path.split("."), value, path)
    try:
        return config_from_dict(Preset, d)
    except (TypeError, ValueError) as e:
        if isinstance(e, PresetError):
            raise
        raise PresetError(f"--set {' '.join(assignments)}: {e}") from None


def _assign(d: dict, keys, value, path: str) -> None:
    key = keys[0]
    if key not in d:
        close = difflib.get_close_matches(key, list(d), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise PresetError(f"--set {path}: no field {key!r} here{hint} (fields: {', '.join(d)})")
    old = d[key]
    if len(keys) > 1:
        if not isinstance(old, dict):
            raise PresetError(f"--set {path}: {key!r} is {json.dumps(old)}, not a config with fields"
                              + (" (this variant has no memory)" if old is None and key == "memory" else ""))
        return _assign(old, keys[1:], value, path)
    if isinstance(old, dict):
        raise PresetError(f"--set {path}: {key!r} is a whole config; set one of its fields, e.g. {path}.{next(iter(old))}=...")
    if isinstance(old, bool) or isinstance(value, bool):
        ok = isinstance(old, bool) and isinstance(value, bool)
    elif isinstance(old, float):
        ok = isinstance(value, (int, float))
    elif isinstance(old, (tuple, list)):
        ok = isinstance(value, list)
    else:
        ok = old is None or value is None or isinstance(value, type(old))
    if not ok:
        shown = list(old) if isinstance(old, tuple) else old
        raise PresetError(f"--set {path}: expected a {type(old).__name__} like {json.dumps(shown)}, got {json.dumps(value)}")
    d[key] = float(value) if isinstance(old, float) else value


def config_to_dict(cfg) -> dict:
    """A (nested) frozen config dataclass as plain JSON data; `config_from_dict` inverts it."""
    return dataclasses.asdict(cfg)


def config_from_dict(cls, d):
    """Rebuild a nested config dataclass from `dataclasses.asdict` output (tuples and Optional fields included)."""
    import types
    import typing

    def build(tp, v):
        if v is None:
            return None
        origin = typing.get_origin(tp)
        if origin in (typing.Union, types.UnionType):
            inner = [a for a in typing.get_args(tp) if a is not type(None)]
            return build(inner[0], v) if len(inner) == 1 else v
        if dataclasses.is_dataclass(tp):
            hints = typing.get_type_hints(tp)
            return tp(**{f.name: build(hints[f.name], v[f.name]) for f in dataclasses.fields(tp) if f.name in v})
        if origin is tuple or tp is tuple:
            return tuple(v)
        return v

    return build(cls, d)
