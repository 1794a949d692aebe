"""Typed, frozen configuration with a preset registry.

``CollabVLAConfig.preset("tiny")`` is the size this project trains on a 2-core CPU in minutes;
``CollabVLAConfig.preset("internvl2_5_4b")`` is the paper's size, loaded from a local InternVL2.5-4B folder.
Ablations of Sec. 4 are flags on the same config (``config.with_ablation("no_film")``), never forks; the
``ablation`` label is checked against those switches, and a config carries one ablation at a time (Table 3).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, Literal

from collabvla.errors import ConfigError

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")
DTYPES = ("float32", "bfloat16")
# The action head (CollabVLAConfig.action_head): "dit", the paper's diffusion transformer sampled by DDIM; "flow",
# the same transformer trained by conditional flow matching and integrated by Euler steps (pi0's head); "tokens",
# every action dimension discretised into action_bins bins emitted one token at a time by the LM head (OpenVLA's;
# model/action_tokens.py), the DiT unused.
ACTION_HEADS = ("dit", "flow", "tokens")  # the model's parameter and compute dtype (CollabVLAConfig.dtype)
ATTN_IMPLEMENTATIONS = ("eager", "sdpa", "flash_attention_2")
OBSERVATION_ENCODERS = ("patches", "conv")
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


@dataclass(frozen=True)
class VisionConfig:
    """The InternViT vision tower (transformers' ``InternVLVisionConfig``)."""

    hidden_size: int = 96
    num_layers: int = 2
    num_heads: int = 4
    intermediate_size: int = 192
    patch_size: int = 8
    layer_scale_init_value: float = 0.1


@dataclass(frozen=True)
class TextConfig:
    """The language model (a Qwen2 decoder, as in InternVL2.5-4B)."""

    hidden_size: int = 128
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 2
    intermediate_size: int = 384
    max_position_embeddings: int = 2048
    rope_theta: float = 10000.0
    vocab_size: int = 0  # 0: the size of the tokenizer built for this config


@dataclass(frozen=True)
class BackboneConfig:
    """The VLM backbone: transformers' native ``InternVLForConditionalGeneration``.

    With ``pretrained_path`` set, the backbone, its config and its tokenizer are loaded from that local folder
    (an InternVL checkpoint in transformers' native "-hf" layout); ``vision`` and ``text`` then only describe it.
    Without it, a randomly initialised backbone is built from ``vision``/``text`` and a byte-level BPE tokenizer
    of ``tokenizer_vocab_size`` is trained in-process (offline).
    """

    pretrained_path: str | None = None
    vision: VisionConfig = field(default_factory=VisionConfig)
    text: TextConfig = field(default_factory=TextConfig)
    downsample_ratio: float = 0.5
    tokenizer_vocab_size: int = 1024
    # The paper freezes the whole backbone (W0). A tiny random backbone has no pretrained vision to freeze,
    # so the `tiny` preset trains its vision tower and projector in stage 1 (documented in docs/model.md).
    train_vision: bool = False
    # Likewise its word embeddings are random vectors of norm ~0.2 beside image features of norm ~16, so a goal
    # word barely shows in its own residual stream: `tiny` trains the LM's input embeddings in stage 1 too.
    train_embeddings: bool = False
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    # transformers' attention kernel for the vision tower and the LM: "sdpa" (PyTorch's fused attention, every
    # device), "eager", or "flash_attention_2" (GPU only, needs the flash-attn package).
    attn_implementation: str = "sdpa"
    # Recompute the LM's decoder layers in the backward pass instead of keeping their activations (training only;
    # what a full-size stage 1 or 2 on one GPU needs). The routing of the gated experts is re-entered for the
    # recomputation (experts.py), so results equal those without it.
    gradient_checkpointing: bool = False

    def __post_init__(self) -> None:
        if self.attn_implementation not in ATTN_IMPLEMENTATIONS:
            raise ConfigError(f"backbone.attn_implementation: expected one of {ATTN_IMPLEMENTATIONS}, "
                              f"got {self.attn_implementation!r}")


@dataclass(frozen=True)
class LoRAConfig:
    """Gated dual-LoRA experts (eq. 2-3) on every target projection of every decoder layer.

    ``experts="dual"``: a Control and a Reflection expert mixed by the per-layer gate (the paper).
    ``experts="shared"``: one LoRA shared by both stages and no gate (the No-MoE ablation).
    """

    rank: int = 16
    alpha: float = 32.0
    targets: tuple[str, ...] = LORA_TARGETS
    experts: Literal["dual", "shared"] = "dual"
    dropout: float = 0.0
    # Initial gate bias towards the Control expert, so that stage 2 starts from the stage-1 policy
    # (softmax([b, -b]) gives lambda_ctrl = 0.998 for b = 3).
    gate_init_bias: float = 3.0


@dataclass(frozen=True)
class ActionExpertConfig:
    """The DiT action expert with cross-attention to the [ACT] latents and FiLM from the reflection."""

    hidden_size: int = 128
    num_layers: int = 4
    num_heads: int = 4
    mlp_ratio: float = 4.0
    use_film: bool = True  # False: the No-FiLM ablation
    train_timesteps: int = 100  # DDPM training schedule length
    inference_steps: int = 10  # DDIM sampling steps (action_head "dit")
    flow_steps: int = 10  # Euler integration steps (action_head "flow")
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: Literal["epsilon", "sample", "v_prediction"] = "sample"  # L_diff's target (action_expert.py)
    # Also cross-attend to the current frame's vision-tower patch features (our addition for models trained from
    # scratch, off in the paper's preset; action_expert.py): the actions then read the image directly.
    observation_memory: bool = False
    # What that memory reads: "patches" (the tower's patch features) or "conv" (keypoints a small CNN reads from
    # the [NOW] pixels; observation_encoder.py), with the CNN's width and keypoint count.
    observation_encoder: Literal["patches", "conv"] = "patches"
    conv_channels: int = 32
    conv_keypoints: int = 64
    # Residual dilated 3x3 blocks between the reader's second layer and its keypoint maps (dilations 2, 4, 1, ...;
    # 0: the 3-layer trunk): a receptive field of 11 input pixels grows to 39 with 3 (docs/benchmark.md, "The
    # reader on the states the policy visits").
    conv_blocks: int = 0
    noise_samples: int = 1  # noisy copies of each chunk per step in L_diff (action_expert.py)
    # Tanh gates at 0 on what the DiT reads of z and of the reflection (our addition, off by default;
    # action_expert.py): the DiT starts unconditioned, as DataConfig.action_frames trains it, and takes the
    # condition in as far as the conditioned samples' L_diff opens the gates (Flamingo's gated cross-attention).
    condition_gate: bool = False
    # FiLM the conv reader's trunk with a code of the goal text, instruction and the human's tips so far (our
    # addition, off by default; observation_encoder.GoalEncoder): the reader can then find the object the goal
    # names among several of its kind, as RT-1 FiLMs its image encoder with the instruction.
    goal_reader: bool = False
    goal_reader_dim: int = 64
    # The conv reader also reads the episode's first frame (our addition, off by default; action_expert.py): its
    # keypoints, marked by a learned code, join the memory beside the [NOW] frame's, so the DiT still knows where
    # an item stood once the arm hides it (docs/model.md, "The first frame").
    first_frame: bool = False
    # With the first frame: the chance, per training chunk, that the DiT reads a learned "absent" code in place
    # of the [NOW] frame's keypoint tokens (our addition, 0 = off; action_expert.py). On demo frames the [NOW]
    # reader is about as right as the first frame's, so nothing makes the DiT read the first frame; hiding [NOW]
    # now and then does, for the states where the [NOW] reader loses the item (docs/benchmark.md). Never at
    # inference; L_kp still trains the [NOW] reader on every frame.
    now_keypoint_dropout: float = 0.0
    # With the conv memory: the chance, per training chunk, that the DiT reads a learned "absent" code in place of
    # the proprio token (our addition, 0 = off; action_expert.py). Trained on demos, the gripper's close follows
    # the arm's pose, which in a demo says when it closes, and hardly the cameras (docs/benchmark.md, "The wrist
    # camera pooled 2x"); hiding the proprio now and then makes the DiT read the close from the frames as well,
    # while the arm keeps its pose the rest of the time. Never at inference.
    proprio_dropout: float = 0.0
    # The goal reader also reads the step's reflection, before the goal (our addition, off by default): the
    # teacher-forced one in training, the decoded one at inference, so the reader can tell which subgoal of a
    # long-horizon instruction is the current one (the reflection names it: "Step 2 of 2: reach the green spoon").
    goal_reader_reflection: bool = False
    # The conv memory also reads a wrist camera's frame (our addition, off by default; action_expert.py): a second
    # conv reader of its own (goal-FiLMed like the first), whose keypoints, marked by a learned code, join the
    # memory beside the policy camera's. From the gripper the item's offset to the fingers is what the frame
    # shows, the quantity a delta action needs, where the policy camera's reader loses the item as the arm comes
    # near it (docs/benchmark.md, "How the grasps fail"). Samples then carry ``wrist_image``
    # (``collabvla collect --wrist-camera``, ``sim.make(..., wrist_camera=True)``).
    wrist_camera: bool = False
    # The wrist reader reads its frame average-pooled by this factor (our addition; 1 = the full frame): 2 reads a
    # 64-px wrist frame at 32 px, a quarter of the convolutions, for a view in which the item near the grasp spans a
    # third of the frame.
    wrist_pool: int = 1
    # L_diff leaves the keypoints L_kp labels (0 and 1: the subgoal's object and target) alone (our addition, off by
    # default; action_expert.py): the DiT reads them detached, so only L_kp places them, while L_diff still trains
    # the reader's other keypoints and its trunk (docs/benchmark.md, "A reader trained alone" fits 1.3 px against the
    # jointly trained reader's 3.4). Needs loss.keypoints > 0.
    detach_labelled_keypoints: bool = False

    def __post_init__(self) -> None:
        if self.goal_reader and (not self.observation_memory or self.observation_encoder != "conv"):
            raise ConfigError("action_expert.goal_reader: needs the conv observation memory "
                              "(action_expert.observation_memory=true, action_expert.observation_encoder=conv)")
        if self.goal_reader_reflection and not self.goal_reader:
            raise ConfigError("action_expert.goal_reader_reflection: needs the goal reader "
                              "(action_expert.goal_reader=true)")
        if self.first_frame and (not self.observation_memory or self.observation_encoder != "conv"):
            raise ConfigError("action_expert.first_frame: needs the conv observation memory "
                              "(action_expert.observation_memory=true, action_expert.observation_encoder=conv)")
        if self.wrist_camera and (not self.observation_memory or self.observation_encoder != "conv"):
            raise ConfigError("action_expert.wrist_camera: needs the conv observation memory "
                              "(action_expert.observation_memory=true, action_expert.observation_encoder=conv)")
        if not isinstance(self.wrist_pool, int) or self.wrist_pool < 1:
            raise ConfigError(f"action_expert.wrist_pool: must be an int >= 1, got {self.wrist_pool!r}")
        if self.wrist_pool > 1 and not self.wrist_camera:
            raise ConfigError("action_expert.wrist_pool: pools the wrist camera's frame; set "
                              "action_expert.wrist_camera=true")
        if not 0.0 <= self.now_keypoint_dropout < 1.0:
            raise ConfigError(f"action_expert.now_keypoint_dropout: expected a value in [0, 1), got "
                              f"{self.now_keypoint_dropout}")
        if self.now_keypoint_dropout and not self.first_frame:
            raise ConfigError("action_expert.now_keypoint_dropout: needs the first frame (action_expert.first_frame"
                              "=true), which the DiT reads while the [NOW] frame's keypoints are hidden")
        if not 0.0 <= self.proprio_dropout < 1.0:
            raise ConfigError(f"action_expert.proprio_dropout: expected a value in [0, 1), got {self.proprio_dropout}")
        if self.proprio_dropout and (not self.observation_memory or self.observation_encoder != "conv"):
            raise ConfigError("action_expert.proprio_dropout: hides the conv observation memory's proprio token; "
                              "set action_expert.observation_memory=true and observation_encoder=conv")
        if self.goal_reader_dim < 4 or self.goal_reader_dim % 4:
            raise ConfigError(f"action_expert.goal_reader_dim: must be a positive multiple of 4, got "
                              f"{self.goal_reader_dim}")
        if self.noise_samples < 1:
            raise ConfigError(f"action_expert.noise_samples: must be >= 1, got {self.noise_samples}")
        if self.flow_steps < 1:
            raise ConfigError(f"action_expert.flow_steps: must be >= 1, got {self.flow_steps}")
        if self.observation_encoder not in OBSERVATION_ENCODERS:
            raise ConfigError(
                f"action_expert.observation_encoder: expected one of {OBSERVATION_ENCODERS}, "
                f"got {self.observation_encoder!r}"
            )
        for name in ("conv_channels", "conv_keypoints"):
            if getattr(self, name) < 1:
                raise ConfigError(f"action_expert.{name}: must be >= 1, got {getattr(self, name)}")
        if self.conv_blocks < 0:
            raise ConfigError(f"action_expert.conv_blocks: must be >= 0, got {self.conv_blocks}")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ConfigError(
                f"action_expert.prediction_type: expected one of {PREDICTION_TYPES}, got {self.prediction_type!r}"
            )


@dataclass(frozen=True)
class LossWeights:
    """lambda_lang, lambda_act (stage 1, eq. 4) and lambda_ref, lambda_ask (stage 2, eq. 7).

    ``keep_act`` (our addition; 0 is eq. 7 as written): in stage 2 also L_diff on the manipulation rows, through
    the frozen DiT, so that the LoRA experts and the gate, which L_ref moves, keep producing the [ACT] latents
    and reflection embedding the DiT was trained on (docs/training.md, "Keeping the actions in stage 2").
    ``keypoints`` (our addition; 0: off): in stage 1, lambda_kp of L_kp, which pulls the conv reader's keypoints
    0 and 1 on the extra action frames to the subgoal's object and target (``data.keypoint_targets``,
    ``observation_encoder.keypoint_loss``; needs ``data.action_frames`` and the conv observation encoder; stage 2
    keeps the weight in its config and does nothing with it, as the DiT and its reader are frozen there).
    ``wrist_keypoints`` (our addition; 0: off): the same for the wrist camera's reader (``action_expert.
    wrist_camera``): its keypoints 0 and 1 on the extra frames' wrist frames pulled to the same objects as seen
    from the wrist (the boxes ``collect --wrist-camera`` records; rows out of view or unrecorded are not labels).
    """

    lang: float = 1.0
    act: float = 1.0
    ref: float = 1.0
    ask: float = 1.0
    keep_act: float = 0.0
    keypoints: float = 0.0
    wrist_keypoints: float = 0.0


@dataclass(frozen=True)
class PromptConfig:
    """The text around the sequence parts; kept out of model code (see ``collabvla.prompts``)."""

    goal_prefix: str = "Goal: "
    reflection_prefix: str = "\nReflect: "
    system: str = ""
    chat_user_start: str = ""
    chat_assistant_start: str = ""


ABLATIONS = ("none", "no_tuning", "no_ref", "no_film", "no_ask", "no_moe", "no_mg")
# The switches of each ablation (Sec. 4): a dotted path in the config, its value when on (the paper's model)
# and when ablated. ``with_ablation`` sets them, ``ablation_from_switches`` reads them back.
NO_ASKING = ("use_ask", True, False)  # question triggering off: the row never asks, its Dream is blank
# Table 2's note: No-Tuning, No-MoE and No-Ref "found self-reflection to be unreliable, so asking is disabled
# (Dream is left blank)"; No-Ask never asks; No-FiLM and No-MG ask.
ABLATION_SWITCHES: dict[str, tuple[tuple[str, Any, Any], ...]] = {
    "no_tuning": (("stage2", True, False), NO_ASKING),
    "no_ref": (("reflection_data", True, False), NO_ASKING),
    "no_film": (("action_expert.use_film", True, False),),
    "no_ask": (NO_ASKING,),
    "no_moe": (("lora.experts", "dual", "shared"), NO_ASKING),
    "no_mg": (("multimodal_goals", True, False),),
}
# The paper's baselines (Sec. 4, Table 2) as rows of ours: each is its switches, set by ``with_baseline``. "pi0" is
# a plain VLA with pi0's flow head reading the VLM: one fine-tuned LoRA (no MoE), no reflection, no ask head, no
# FiLM from a reflection (its action module takes none); "pi0_collab" adds what the paper adds to its Collab
# variants, "fine-tune them on our training data and add an ask head; reflections are prompted from the LM head,
# and the action modules are unchanged": stage 2's reflection tuning and the ask head, the action head still
# without FiLM. "openvla" decodes its actions as tokens of the LM (action_head="tokens"), one fine-tuned LoRA, no
# reflection and no ask head; "openvla_collab" is the paper's OpenVLA-Collab, "fine-tuning OpenVLA on our robotic and
# multimodal data ... and adding only a binary ask head; reflections are decoded with the native LM head".
BASELINES = ("none", "pi0", "pi0_collab", "openvla", "openvla_collab")
_PI0 = (("action_head", "flow"), ("action_expert.use_film", False), ("lora.experts", "shared"))
_OPENVLA = (("action_head", "tokens"), ("action_expert.use_film", False), ("lora.experts", "shared"))
_PLAIN = (("reflect", False), ("use_ask", False), ("stage2", False))
BASELINE_SWITCHES: dict[str, tuple[tuple[str, Any], ...]] = {
    "pi0": (*_PI0, *_PLAIN),
    "pi0_collab": _PI0,
    "openvla": (*_OPENVLA, *_PLAIN),
    "openvla_collab": _OPENVLA,
}
# every distinct switch, once
_SWITCHES: tuple[tuple[str, Any, Any], ...] = tuple(dict.fromkeys(s for ss in ABLATION_SWITCHES.values() for s in ss))


@dataclass(frozen=True)
class CollabVLAConfig:
    """Everything that defines a CollabVLA model (saved as JSON beside its weights)."""

    name: str = "tiny"
    image_size: int = 64
    proprio_dim: int = 8
    action_dim: int = 4
    chunk_size: int = 8  # k: steps per action chunk
    num_act_queries: int = 4  # K: learnable [ACT] queries
    max_reflection_tokens: int = 32
    ask_threshold: float = 0.5
    # Actions the runtime executes from each chunk before its next reflect-ask/act step, and so how many env steps
    # back the [PAST] frame o^{t-1} (eq. 1: the policy's previous step) is: the training samples pair [NOW] with
    # the frame this many steps earlier, and `collabvla eval` / `run` / `serve` execute this many by default.
    execute_steps: int = 4
    # Parameter and compute dtype: "float32" (CPU default) or "bfloat16" (the paper's size on a GPU). In bfloat16 the
    # ask head stays in float32, and every loss and the diffusion sampler's state are computed in float32.
    dtype: str = "float32"
    # "dit" (the paper's) or "flow" (pi0-style flow matching on the same transformer; model/action_expert.py)
    action_head: str = "dit"
    action_bins: int = 256  # action_head "tokens": bins (tokens) per action dimension
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    action_expert: ActionExpertConfig = field(default_factory=ActionExpertConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    # Ablation switches (Sec. 4). Data-side switches are read by the data pipeline and trainer.
    ablation: str = "none"
    use_ask: bool = True  # False: No-Ask (never asks)
    stage2: bool = True  # False: No-Tuning (stage 1 only)
    reflection_data: bool = True  # False: No-Ref (stage 2 without Context Reflection data)
    multimodal_goals: bool = True  # False: No-MG (text goals only)
    # A baseline of Table 2 (BASELINES; ``with_baseline``), and its switch that no ablation has: False, no reflection
    # is trained (stage-1 samples carry none) or decoded (the [ACT] queries follow the prompt at once).
    baseline: str = "none"
    reflect: bool = True

    def __post_init__(self) -> None:
        for name in ("image_size", "proprio_dim", "action_dim", "chunk_size", "num_act_queries", "execute_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ConfigError(f"config.{name} must be a positive int, got {value!r}")
        if self.action_expert.detach_labelled_keypoints and not self.loss.keypoints:
            raise ConfigError("action_expert.detach_labelled_keypoints: needs loss.keypoints > 0 (L_kp is then all "
                              "that trains keypoints 0 and 1)")
        if self.loss.wrist_keypoints and not self.action_expert.wrist_camera:
            raise ConfigError("loss.wrist_keypoints: labels the wrist camera's reader; set "
                              "action_expert.wrist_camera=true")
        if self.execute_steps > self.chunk_size:
            raise ConfigError(
                f"config.execute_steps={self.execute_steps} must be <= chunk_size={self.chunk_size}: a step executes "
                "actions of the chunk it predicted"
            )
        patch = self.backbone.vision.patch_size
        grid = self.image_size // patch
        if self.image_size % patch or grid % round(1 / self.backbone.downsample_ratio):
            raise ConfigError(
                f"config.image_size={self.image_size} must be a multiple of patch_size={patch} whose patch grid "
                f"is divisible by {round(1 / self.backbone.downsample_ratio)} (the pixel-shuffle factor)"
            )
        if self.action_head not in ACTION_HEADS:
            raise ConfigError(f"config.action_head: expected one of {ACTION_HEADS}, got {self.action_head!r}")
        if not isinstance(self.action_bins, int) or not 2 <= self.action_bins <= 1024:
            raise ConfigError(f"config.action_bins: expected an int in [2, 1024], got {self.action_bins!r}")
        if self.dtype not in DTYPES:
            raise ConfigError(f"config.dtype: expected one of {DTYPES}, got {self.dtype!r}")
        if not 0.0 < self.ask_threshold < 1.0:
            raise ConfigError(f"config.ask_threshold must be in (0, 1), got {self.ask_threshold}")
        if self.ablation not in ABLATIONS:
            raise ConfigError(f"unknown ablation {self.ablation!r}; valid: {', '.join(ABLATIONS)}")
        self._check_ablation_label()
        bad = set(self.lora.targets) - set(LORA_TARGETS)
        if bad:
            raise ConfigError(
                f"config.lora.targets has unknown projections {sorted(bad)}; valid: {LORA_TARGETS}"
            )

    def switches_off(self) -> tuple[str, ...]:
        """The paths of the ablation switches that are off (ablated) in this config."""
        return tuple(path for path, _, off in _SWITCHES if _get_path(self, path) == off)

    def ablation_from_switches(self) -> str | None:
        """The ablation the switches spell, read from them (not the label): "none" when every switch is on, None
        when the switches that are off are no ablation's set."""
        off = set(self.switches_off())
        if not off:
            return "none"
        return next((name for name, ss in ABLATION_SWITCHES.items() if {p for p, _, _ in ss} == off), None)

    def _check_ablation_label(self) -> None:
        """``ablation`` must name the ablation whose switches are off, and only those ("none": every switch on); a
        baseline config carries no ablation and must hold its baseline's switches."""
        if self.baseline not in BASELINES:
            raise ConfigError(f"unknown baseline {self.baseline!r}; valid: {', '.join(BASELINES)}")
        if self.baseline != "none":
            wrong = [f"{path}={_get_path(self, path)!r} (expected {value!r})"
                     for path, value in BASELINE_SWITCHES[self.baseline] if _get_path(self, path) != value]
            if self.ablation != "none" or wrong:
                raise ConfigError(
                    f"config.baseline={self.baseline!r}: " + ("; ".join(wrong) or f"carries ablation {self.ablation!r}")
                    + ": build it with config.with_baseline(name) (--baseline NAME), one baseline and no ablation"
                )
            return
        if not self.reflect:
            raise ConfigError("config.reflect=False is a plain baseline's switch: use config.with_baseline('pi0')")
        if self.ablation_from_switches() == self.ablation:
            return
        switches = ", ".join(self.switches_off()) or "every switch on"
        raise ConfigError(
            f"config.ablation={self.ablation!r} does not match the ablation switches (off: {switches}); an "
            "ablation is its switches and its label together, one at a time (Table 3): build it with "
            "config.with_ablation(name) (--ablation NAME) instead of setting the label or a switch alone"
        )

    # ------------------------------------------------------------------ presets
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> CollabVLAConfig:
        """A named preset, optionally with top-level fields replaced (e.g. ``proprio_dim=9``)."""
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(sorted(PRESETS))}")
        config = PRESETS[name]()
        return dataclasses.replace(config, **overrides) if overrides else config

    @staticmethod
    def presets() -> tuple[str, ...]:
        return tuple(sorted(PRESETS))

    def with_ablation(self, ablation: str) -> CollabVLAConfig:
        """The same config with one of the paper's ablations (Sec. 4) switched on.

        One ablation at a time (Table 3): on a config that carries another one this raises ``ConfigError``;
        re-applying its own ablation returns it unchanged, and ``"none"`` turns every ablation switch back on.
        """
        if ablation not in ABLATIONS:
            raise ConfigError(f"unknown ablation {ablation!r}; valid: {', '.join(ABLATIONS)}")
        if ablation not in ("none", self.ablation) and self.ablation != "none":
            raise ConfigError(
                f"with_ablation({ablation!r}): this config already carries the {self.ablation!r} ablation; "
                "ablations are compared one at a time (Table 3): apply it to the base config "
                "(or call with_ablation('none') first)"
            )
        data = self.to_dict()  # every switch set at once: a config half-way through would not match its label
        for path, on, _ in _SWITCHES:
            assign_path(data, path.split("."), on)
        for path, _, off in ABLATION_SWITCHES.get(ablation, ()):  # switches are shared (use_ask): off last
            assign_path(data, path.split("."), off)
        data["ablation"] = ablation
        return CollabVLAConfig.from_dict(data)

    def with_baseline(self, baseline: str) -> CollabVLAConfig:
        """The same config as one of the paper's baselines (Sec. 4; ``BASELINES``): its switches set, on a config
        that carries no ablation ("none" turns the baseline switches back to CollabVLA's)."""
        if baseline not in BASELINES:
            raise ConfigError(f"unknown baseline {baseline!r}; valid: {', '.join(BASELINES)}")
        if self.ablation != "none":
            raise ConfigError(f"with_baseline({baseline!r}): this config carries the {self.ablation!r} ablation; a "
                              "baseline row is built from CollabVLA's config")
        data = self.to_dict()
        defaults = CollabVLAConfig().to_dict()
        for path, _ in {p: v for ss in BASELINE_SWITCHES.values() for p, v in ss}.items():
            parts = path.split(".")
            value = defaults
            for part in parts:
                value = value[part]
            assign_path(data, parts, value)  # CollabVLA's value first, then the baseline's
        for path, value in BASELINE_SWITCHES.get(baseline, ()):
            assign_path(data, path.split("."), value)
        data["baseline"] = baseline
        return CollabVLAConfig.from_dict(data)

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CollabVLAConfig:
        return dataclass_from_dict(cls, data, "config")

    @classmethod
    def from_json(cls, text: str) -> CollabVLAConfig:
        return cls.from_dict(json.loads(text))


def torch_dtype(name: str):
    """The ``torch.dtype`` of a ``CollabVLAConfig.dtype`` name."""
    import torch  # the config module itself stays importable without torch

    if name not in DTYPES:
        raise ConfigError(f"dtype: expected one of {DTYPES}, got {name!r}")
    return getattr(torch, name)


def config_diff(expected: dict, found: dict, prefix: str = "") -> str:
    """``"a.b: expected X, found Y; ..."`` for the fields where two (nested) config dicts differ."""
    out = []
    for key in sorted(set(expected) | set(found)):
        a, b = expected.get(key), found.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            sub = config_diff(a, b, f"{prefix}{key}.")
            if sub:
                out.append(sub)
        elif a != b:
            out.append(f"{prefix}{key}: expected {a!r}, found {b!r}")
    return "; ".join(out)


def _get_path(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def assign_path(data: dict[str, Any], parts: list[str], value: Any) -> None:
    """Set the entry at ``parts`` (a dotted path, split) of a nested config dict (``to_dict``) to ``value``."""
    for part in parts[:-1]:
        data = data[part]
    data[parts[-1]] = value


def dataclass_from_dict(kind: type, data: Any, where: str) -> Any:
    """Rebuild a (nested) frozen dataclass from its ``asdict``, rejecting unknown keys with the path that holds them.

    JSON lists come back as tuples, nested ones too (``DataConfig``'s ``(name, weight)`` pairs).
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected an object, got {type(data).__name__}")
    known = {f.name: f for f in fields(kind)}
    unknown = set(data) - set(known)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        default = (
            known[name].default_factory if known[name].default_factory is not dataclasses.MISSING else None
        )
        sub = type(default()) if default is not None else None
        if sub is not None and dataclasses.is_dataclass(sub):
            kwargs[name] = dataclass_from_dict(sub, value, f"{where}.{name}")
        elif isinstance(value, list):
            kwargs[name] = _tupled(value)
        else:
            kwargs[name] = value
    return kind(**kwargs)


def _tupled(value: Any) -> Any:
    return tuple(_tupled(v) for v in value) if isinstance(value, list | tuple) else value


def _tiny() -> CollabVLAConfig:
    return CollabVLAConfig(
        name="tiny",
        image_size=64,
        backbone=BackboneConfig(train_vision=True, train_embeddings=True),
        action_expert=ActionExpertConfig(observation_memory=True, noise_samples=4),
        loss=LossWeights(keep_act=1.0),
    )


def _internvl2_5_4b() -> CollabVLAConfig:
    """InternVL2.5-4B: InternViT-300M-448px-V2_5 + Qwen2.5-3B-Instruct (values of its config.json).

    Needs ``backbone.pretrained_path`` pointing at a local folder in transformers' native InternVL layout
    (``InternVLForConditionalGeneration``; convert the original release once with ``collabvla convert-backbone``).
    Nothing is ever fetched from a hub. Built in bfloat16 (``--dtype float32`` to override).
    """
    return CollabVLAConfig(
        name="internvl2_5_4b",
        dtype="bfloat16",
        image_size=448,
        num_act_queries=8,
        chunk_size=16,
        max_reflection_tokens=48,
        backbone=BackboneConfig(
            pretrained_path=None,
            vision=VisionConfig(
                hidden_size=1024, num_layers=24, num_heads=16, intermediate_size=4096, patch_size=14
            ),
            text=TextConfig(
                hidden_size=2048,
                num_layers=36,
                num_heads=16,
                num_kv_heads=2,
                intermediate_size=11008,
                max_position_embeddings=32768,
                rope_theta=1_000_000.0,
                vocab_size=151674,
            ),
            train_vision=False,
        ),
        lora=LoRAConfig(rank=32, alpha=64.0),
        action_expert=ActionExpertConfig(hidden_size=512, num_layers=8, num_heads=8, inference_steps=10),
        prompt=PromptConfig(
            chat_user_start="<|im_start|>user\n",
            chat_assistant_start="<|im_end|>\n<|im_start|>assistant\n",
        ),
    )


PRESETS: dict[str, Callable[[], CollabVLAConfig]] = {
    "tiny": _tiny,
    "internvl2_5_4b": _internvl2_5_4b,
}
