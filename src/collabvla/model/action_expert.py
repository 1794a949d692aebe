"""The diffusion action expert: a DiT over the noisy action chunk (paper Sec. 3.3, eq. 6).

Input: the noisy chunk x_s (B, k, action_dim) and the diffusion timestep s. Each block runs
self-attention over the k action tokens, cross-attention with the K latent [ACT] tokens z as key/value memory
("injected as key-value memories that the denoiser queries at each step"), and an MLP; every sub-layer's
normalised activations are modulated by FiLM, ``x * (1 + gamma) + beta``, with gamma and beta predicted
from the reflection embedding ("broadcast via FiLM to modulate all DiT layers"). ``use_film=False`` (No-FiLM)
removes that path. L_diff (eq. 6) is the MSE between the DiT's output and its ``prediction_type`` target: the
clean chunk tau (``"sample"``, our default), the noise eps (``"epsilon"``, eq. 6 as written) or the velocity
(``"v_prediction"``). The paper does not say which; all three train the same denoiser family and sample with
the same DDIM. We default to ``"sample"`` because, on the quickstart data, 6 minutes of stage 1 of ``tiny``
reached a held-out chunk L1 of 0.17 with it against 0.37 with ``"epsilon"`` (the data's mean |action| is
0.28; docs/model.md): with few training steps an epsilon-predictor's small errors at high noise become large
errors in the sampled chunk, while an x0-predictor starts from the conditional mean.

Observation memory (``ActionExpertConfig.observation_memory``, our addition, on in ``tiny``): the memory also
holds the current frame's patch features from the vision tower (before the pixel shuffle that merges 2x2
patches into one LM token, so 4x finer), with 2-D sin-cos position embeddings, as pi0's action expert attends
to the image prefix. The paper's expert reads the image only through z, which works when z comes from a
pretrained VLM; a VLM trained from scratch on ~100 demos did not learn to route the image into z (on the
quickstart data the sampled actions moved by 0.003 when the images were swapped, by 0.2 when the proprio was;
docs/model.md).

Condition gates (``ActionExpertConfig.condition_gate``, our addition, off by default): what the DiT reads of
z and of the reflection is scaled by tanh(g), one learned scalar g per path and block, initialised at 0, as
Flamingo gates its new cross-attention layers. ``DataConfig.action_frames`` trains the DiT on many frames with
z and the reflection at zero; with the gates closed the conditioned samples see the same DiT, and the
condition comes in only as far as their L_diff opens the gates.

Schedules and samplers are diffusers': DDPM for training (many timesteps), DDIM for sampling (few steps).
Schedulers hold per-call state, so one is created per sampling call and never kept on the module.

The flow head (``CollabVLAConfig.action_head="flow"``, pi0's action head; Black et al. 2024): the same transformer,
reading the same memory, predicts a velocity field instead, trained by conditional flow matching and integrated by
Euler steps. With openpi's convention, tau = 1 is noise and tau = 0 the chunk: x_tau = tau eps + (1 - tau) a, the
target is u = eps - a, tau ~ Beta(1.5, 1) scaled into [0.001, 1] (pi0 weights the noisier times up), and sampling
runs x <- x - v / N from tau = 1 down to 0 in N = ``flow_steps`` steps from a seeded x_1 ~ N(0, I), so a fixed seed
gives a fixed chunk. The time enters the same sinusoidal embedding as the DiT's, scaled to ``train_timesteps``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from collabvla.config import ActionExpertConfig
from collabvla.model.observation_encoder import LABELLED_KEYPOINTS, GoalEncoder, KeypointEncoder


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of diffusion timesteps (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


def grid_embedding(n: int, dim: int) -> torch.Tensor:
    """2-D sin-cos position codes (n, dim) of a square grid of n tokens in row-major order (half per axis)."""
    side = math.isqrt(n)
    if side * side != n:
        return torch.randn(n, dim) * 0.02  # not a square grid: learned from small random values
    rows, cols = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    half = dim // 2
    return torch.cat([timestep_embedding(rows.flatten(), half), timestep_embedding(cols.flatten(), dim - half)], -1)


class FiLM(nn.Module):
    """Per-block FiLM from the reflection embedding: (gamma, beta) for each of the block's 3 sub-layers.

    ``gated`` (``ActionExpertConfig.condition_gate``): (gamma, beta) are scaled by tanh(g), g a learned scalar
    initialised at 0, so the block starts unmodulated whatever the reflection."""

    def __init__(self, cond_dim: int, hidden: int, gated: bool = False):
        super().__init__()
        self.proj = nn.Linear(cond_dim, 6 * hidden)
        nn.init.normal_(self.proj.weight, std=0.02)
        nn.init.zeros_(self.proj.bias)
        self.gate = nn.Parameter(torch.zeros(())) if gated else None

    def forward(self, reflection: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.proj(reflection)
        if self.gate is not None:
            out = torch.tanh(self.gate) * out
        return out[:, None, :].chunk(6, dim=-1)


class CrossAttention(nn.Module):
    """Multi-head attention from the action tokens (B*R, k, d) to a memory (B, M, d) shared by each chunk's R
    noisy copies (``ActionExpertConfig.noise_samples``; rows ordered as ``repeat_interleave`` lays them out).
    The memory's keys and values are projected once per chunk rather than once per copy: with the ~67 tokens of
    the conv observation memory that projection was most of the DiT's cost (docs/model.md). The R copies' queries
    then attend as one sequence of R*k queries (each query attends alone, so this is the same attention), in
    torch's fused ``scaled_dot_product_attention``, rather than through keys and values broadcast to every copy
    (``benchmarks/action_expert.py``). The keys carry no bias: softmax ignores a constant added to every key, so
    such a bias would get no gradient."""

    def __init__(self, hidden: int, heads: int):
        super().__init__()
        if hidden % heads:
            raise ValueError(f"action_expert.hidden_size={hidden} must be a multiple of num_heads={heads}")
        self.heads = heads
        self.q_proj = nn.Linear(hidden, hidden)
        self.k_proj = nn.Linear(hidden, hidden, bias=False)
        self.v_proj = nn.Linear(hidden, hidden)
        self.out_proj = nn.Linear(hidden, hidden)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        n, k, d = x.shape
        b, m, _ = memory.shape
        if n % b:
            raise ValueError(f"cross-attention: {n} action rows are not a multiple of the memory's {b} rows")
        r, h, dh = n // b, self.heads, d // self.heads
        # queries (b, h, r*k, dh): a chunk's r copies in a row; keys, values (b, h, m, dh)
        q = self.q_proj(x).view(b, r, k, h, dh).permute(0, 3, 1, 2, 4).reshape(b, h, r * k, dh)
        key, value = (proj(memory).view(b, m, h, dh).transpose(1, 2) for proj in (self.k_proj, self.v_proj))
        out = F.scaled_dot_product_attention(q, key, value)  # softmax(q k^T / sqrt(dh)) v
        return self.out_proj(out.view(b, h, r, k, dh).permute(0, 2, 3, 1, 4).reshape(n, k, d))


class DiTBlock(nn.Module):
    """Self-attention, cross-attention to the latent action tokens, MLP; each pre-normed and FiLM-modulated."""

    def __init__(self, hidden: int, heads: int, mlp_ratio: float, cond_dim: int, use_film: bool, gated: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False)
        self.self_attn = nn.MultiheadAttention(hidden, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False)
        self.cross_attn = CrossAttention(hidden, heads)
        self.norm3 = nn.LayerNorm(hidden, elementwise_affine=False)
        self.mlp = nn.Sequential(
            nn.Linear(hidden, int(hidden * mlp_ratio)), nn.GELU(), nn.Linear(int(hidden * mlp_ratio), hidden)
        )
        self.film = FiLM(cond_dim, hidden, gated) if use_film else None

    def forward(self, x: torch.Tensor, memory: torch.Tensor, reflection: torch.Tensor | None) -> torch.Tensor:
        if self.film is not None and reflection is not None:
            g1, b1, g2, b2, g3, b3 = self.film(reflection)
        else:
            g1 = b1 = g2 = b2 = g3 = b3 = None

        def mod(h: torch.Tensor, g: torch.Tensor | None, b: torch.Tensor | None) -> torch.Tensor:
            return h if g is None else h * (1 + g) + b

        h = mod(self.norm1(x), g1, b1)
        x = x + self.self_attn(h, h, h, need_weights=False)[0]
        h = mod(self.norm2(x), g2, b2)
        x = x + self.cross_attn(h, memory)
        h = mod(self.norm3(x), g3, b3)
        return x + self.mlp(h)


class ActionExpert(nn.Module):
    """epsilon_phi(x_s, z, s | reflection): the DiT denoiser with its training loss and sampler."""

    def __init__(
        self,
        config: ActionExpertConfig,
        action_dim: int,
        chunk_size: int,
        num_latents: int,
        cond_dim: int,
        num_observation_tokens: int = 0,
        observation_dim: int | None = None,
        proprio_dim: int | None = None,
        head: str = "dit",
    ):
        super().__init__()
        if head not in ("dit", "flow"):
            raise ValueError(f"head: expected 'dit' or 'flow', got {head!r}")
        self.config = config
        self.head = head
        self.action_dim, self.chunk_size = action_dim, chunk_size
        d = config.hidden_size
        self.action_in = nn.Linear(action_dim, d)
        self.action_pos = nn.Parameter(torch.randn(chunk_size, d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.memory_in = nn.Linear(cond_dim, d)
        self.memory_pos = nn.Parameter(torch.randn(num_latents, d) * 0.02)
        # condition_gate: z enters the memory as tanh(g) * memory_in(z), g = 0 at first (the memory_pos stay)
        self.memory_gate = nn.Parameter(torch.zeros(())) if config.condition_gate else None
        self.num_observation_tokens = 0
        if config.observation_memory and config.observation_encoder == "conv":
            goal_dim = config.goal_reader_dim if config.goal_reader else None
            if goal_dim:  # reads the language model's token embeddings, which have the VLM's width (cond_dim)
                self.goal_encoder = GoalEncoder(cond_dim, goal_dim)
            self.keypoints = KeypointEncoder(d, config.conv_channels, config.conv_keypoints, goal_dim,
                                             config.conv_blocks)
            self.num_observation_tokens = self.keypoints.num_tokens
            if config.first_frame:  # the first frame's keypoint tokens, marked as that frame's
                self.first_frame_code = nn.Parameter(torch.randn(d) * 0.02)
                if config.now_keypoint_dropout:  # what the DiT reads for a hidden [NOW] frame's keypoint tokens
                    self.now_absent_code = nn.Parameter(torch.randn(d) * 0.02)
                self.num_observation_tokens += self.keypoints.num_tokens
            if config.wrist_camera:  # a reader of its own for the wrist camera's frame, its tokens marked as its
                self.wrist_keypoints = KeypointEncoder(d, config.conv_channels, config.conv_keypoints, goal_dim,
                                                       config.conv_blocks)
                self.wrist_code = nn.Parameter(torch.randn(d) * 0.02)
                self.num_observation_tokens += self.wrist_keypoints.num_tokens
            if proprio_dim:  # the robot state as one more token, as pi0's action expert reads it
                self.proprio_in = nn.Linear(proprio_dim, d)
                self.num_observation_tokens += 1
                if config.proprio_dropout:  # what the DiT reads for a hidden proprio token
                    self.proprio_absent_code = nn.Parameter(torch.randn(d) * 0.02)
        elif config.observation_memory and num_observation_tokens:
            self.num_observation_tokens = num_observation_tokens
            self.observation_in = nn.Linear(observation_dim or cond_dim, d)
            # initialised with 2-D sin-cos codes of the token grid (MAE's), so attention can read where a token is
            self.observation_pos = nn.Parameter(grid_embedding(self.num_observation_tokens, d))
        self.blocks = nn.ModuleList(
            DiTBlock(d, config.num_heads, config.mlp_ratio, cond_dim, config.use_film, config.condition_gate)
            for _ in range(config.num_layers)
        )
        self.norm_out = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, action_dim)

    # ------------------------------------------------------------------ the denoiser
    @property
    def reads_pixels(self) -> bool:
        """Whether the observation memory reads the [NOW] frame's pixels (``"conv"``) rather than its patches."""
        return hasattr(self, "keypoints")

    @property
    def reads_first_frame(self) -> bool:
        """Whether the conv reader also reads the episode's first frame (``ActionExpertConfig.first_frame``): its
        pixel input is then the [NOW] frame and the first frame stacked on channels, (B, 6, S, S)."""
        return hasattr(self, "first_frame_code")

    @property
    def reads_wrist(self) -> bool:
        """Whether the conv memory also reads a wrist camera's frame (``ActionExpertConfig.wrist_camera``): its
        pixels are then stacked last on the pixel input's channels, after [NOW] (and the first frame)."""
        return hasattr(self, "wrist_keypoints")

    @property
    def reads_goal(self) -> bool:
        """Whether the conv reader is FiLMed by a goal code (``ActionExpertConfig.goal_reader``)."""
        return hasattr(self, "goal_encoder")

    def encode_goal(self, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The goal code (B, goal_reader_dim) of goal-token embeddings (B, L, cond_dim) and their mask (B, L)."""
        if not self.reads_goal:
            raise ValueError("encode_goal: needs action_expert.goal_reader=true")
        return self.goal_encoder(embeds, mask)

    def memory(
        self,
        latent_actions: torch.Tensor,
        observation: torch.Tensor | None = None,
        proprio: torch.Tensor | None = None,
        points: torch.Tensor | None = None,
        goal: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The cross-attention memory (B, K [+ M], d): the projected [ACT] latents z, then the observation tokens.

        ``observation``: with the observation memory, the [NOW] frame's patch features (B, P, d_vision)
        (``"patches"``) or its pixels (B, 3, S, S) (``"conv"``; (B, 6, S, S) with the first frame stacked after it,
        ``reads_first_frame``, and 3 more channels last with the wrist camera's frame, ``reads_wrist``; it also
        reads ``proprio`` (B, proprio_dim) as one token when built with ``proprio_dim``); ignored when the memory
        is off. ``points``: ``"conv"``
        only, the pixels' keypoints when already located (``locate``), which are then not read again; ``goal``:
        with the goal reader, the goal code (``encode_goal``) the pixels are read under."""
        latent = self.memory_in(latent_actions.to(self.dtype))
        if self.memory_gate is not None:
            latent = torch.tanh(self.memory_gate) * latent
        memory = latent + self.memory_pos[None, : latent_actions.shape[1]]
        if not self.num_observation_tokens:
            return memory
        if self.reads_pixels:
            if observation is None and points is None:
                raise ValueError(f"observation: the observation memory needs (B, {self.pixel_channels}, S, S) "
                                 "pixels, got None")
            if points is None:
                points = self.locate(observation, goal)
            views = points.split(self.config.conv_keypoints, dim=1)  # [NOW], then the first frame, then the wrist
            obs = [self._now_dropped(self.keypoints(self._labelled_detached(views[0])))]
            if self.reads_first_frame:
                obs.append(self.keypoints(self._labelled_detached(views[1])) + self.first_frame_code)
            if self.reads_wrist:
                obs.append(self.wrist_keypoints(views[-1]) + self.wrist_code)
            obs = torch.cat(obs, dim=1)
            if hasattr(self, "proprio_in"):
                if proprio is None or proprio.shape != (obs.shape[0], self.proprio_in.in_features):
                    got = None if proprio is None else tuple(proprio.shape)
                    raise ValueError(f"proprio: the conv observation memory needs (B, {self.proprio_in.in_features})"
                                     f" proprioception, got {got}")
                token = self.proprio_in(proprio.to(memory.dtype))[:, None]
                if self.config.proprio_dropout:
                    token = self._dropped(token, self.config.proprio_dropout, self.proprio_absent_code)
                obs = torch.cat([obs, token], dim=1)
        else:
            n = self.num_observation_tokens
            if observation is None or observation.ndim != 3 or observation.shape[1] != n:
                got = None if observation is None else tuple(observation.shape)
                raise ValueError(f"observation: the observation memory needs (B, {n}, dim) features, got {got}")
            obs = self.observation_in(observation.to(memory.dtype)) + self.observation_pos[None]
        return torch.cat([memory, obs], dim=1)

    def _now_dropped(self, tokens: torch.Tensor) -> torch.Tensor:
        """The [NOW] frame's keypoint tokens (B, C, d) as the DiT reads them: ``now_keypoint_dropout``."""
        p = self.config.now_keypoint_dropout
        return self._dropped(tokens, p, self.now_absent_code) if p else tokens

    def _dropped(self, tokens: torch.Tensor, p: float, absent: torch.Tensor) -> torch.Tensor:
        """``tokens`` (B, C, d) in training with each row's replaced by the learned ``absent`` code (d,) with
        chance ``p`` (drawn from torch's global generator); unchanged in eval mode."""
        if not self.training:
            return tokens
        hidden = torch.rand(tokens.shape[0], 1, 1, device=tokens.device) < p
        return torch.where(hidden, absent.to(tokens.dtype).expand_as(tokens), tokens)

    def _labelled_detached(self, points: torch.Tensor) -> torch.Tensor:
        """Keypoints (B, C, 2) as the DiT reads them: with ``detach_labelled_keypoints`` the first
        ``LABELLED_KEYPOINTS`` (those L_kp labels) cut from L_diff's gradient, the rest as they are."""
        if not self.config.detach_labelled_keypoints:
            return points
        n = LABELLED_KEYPOINTS
        return torch.cat([points[:, :n].detach(), points[:, n:]], dim=1)

    @property
    def dtype(self) -> torch.dtype:
        """The DiT's compute dtype (its parameters')."""
        return self.action_in.weight.dtype

    @property
    def pixel_channels(self) -> int:
        """Channels of the conv memory's pixel input: 3 for [NOW], 3 more for the first frame and 3 more for the
        wrist camera's frame when it reads them (stacked in that order)."""
        return 3 * (1 + self.reads_first_frame + self.reads_wrist)

    def locate(self, pixels: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        """The conv reader's keypoints (B, C, 2) of [NOW] pixels (B, 3, S, S) (``KeypointEncoder.locate``), under
        the goal code ``goal`` with the goal reader. With the first frame (``reads_first_frame``): pixels
        (B, 6, S, S), [NOW] then the first frame, and keypoints (B, 2C, 2), [NOW]'s then the first frame's, both
        read by the same reader under the same goal; the first frame's without gradient (the reader learns on the
        [NOW] frames, which include first frames, and a step then costs one more forward of the reader, not one
        more forward and backward: ``benchmarks/stage1_step.py``). With the wrist camera (``reads_wrist``): its
        frame's 3 channels last, read by the wrist reader (with gradient; average-pooled by ``wrist_pool``), its C
        keypoints last."""
        if not self.reads_pixels:
            raise ValueError("locate: needs action_expert.observation_encoder='conv' with the observation memory")
        if pixels.ndim != 4 or pixels.shape[1] != self.pixel_channels:
            parts = ["[NOW]"] + ["the first frame"] * self.reads_first_frame + ["the wrist frame"] * self.reads_wrist
            raise ValueError(f"observation: the conv observation memory needs (B, {self.pixel_channels}, S, S) pixels"
                             f" ({', '.join(parts)}), got {tuple(pixels.shape)}")
        goal = None if goal is None else goal.to(self.dtype)
        views = pixels.to(self.dtype).split(3, dim=1)
        points = [self.keypoints.locate(views[0], goal)]
        if self.reads_first_frame:
            with torch.no_grad():
                points.append(self.keypoints.locate(views[1], None if goal is None else goal.detach()))
        if self.reads_wrist:
            points.append(self.locate_wrist(views[-1], goal))
        return torch.cat(points, dim=1)

    def locate_wrist(self, pixels: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        """The wrist reader's keypoints (B, C, 2) of wrist-frame pixels (B, 3, S, S), average-pooled by
        ``wrist_pool`` first, under the goal code ``goal`` with the goal reader."""
        if not self.reads_wrist:
            raise ValueError("locate_wrist: needs action_expert.wrist_camera=true")
        pool = self.config.wrist_pool
        return self.wrist_keypoints.locate(F.avg_pool2d(pixels, pool) if pool > 1 else pixels, goal)

    def denoise(
        self,
        noisy_actions: torch.Tensor,
        timesteps: torch.Tensor,
        memory: torch.Tensor,
        reflection: torch.Tensor | None,
    ) -> torch.Tensor:
        """The prediction (B*R, k, action_dim) of ``prediction_type`` for noisy chunks (B*R, k, action_dim) given
        their chunks' built ``memory`` (B, M, d) (see ``memory``), R noisy copies per chunk (R = 1 when sampling).

        The chunks and the prediction are float32 whatever the model's dtype: the diffusion state and L_diff stay
        in float32, the DiT computes in its own dtype in between."""
        d, dtype = self.config.hidden_size, self.dtype
        x = self.action_in(noisy_actions.to(dtype)) + self.action_pos[None]
        x = x + self.time_mlp(timestep_embedding(timesteps, d).to(dtype))[:, None, :]
        reflection = None if reflection is None else reflection.to(dtype)
        for block in self.blocks:
            x = block(x, memory, reflection)
        return self.action_out(self.norm_out(x)).float()

    def forward(
        self,
        noisy_actions: torch.Tensor,
        timesteps: torch.Tensor,
        latent_actions: torch.Tensor,
        reflection: torch.Tensor | None,
        observation: torch.Tensor | None = None,
        proprio: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The prediction (B, k, action_dim) of ``prediction_type``. ``latent_actions``: (B, K, cond_dim);
        ``reflection``: (B, cond_dim); ``observation``, ``proprio``: what the observation memory reads (``memory``)."""
        return self.denoise(noisy_actions, timesteps, self.memory(latent_actions, observation, proprio), reflection)

    # ------------------------------------------------------------------ schedules
    def _scheduler_kwargs(self) -> dict:
        return {
            "num_train_timesteps": self.config.train_timesteps,
            "beta_schedule": self.config.beta_schedule,
            "clip_sample": True,
            "clip_sample_range": 1.0,
            "prediction_type": self.config.prediction_type,
        }

    def training_scheduler(self) -> DDPMScheduler:
        return DDPMScheduler(**self._scheduler_kwargs())

    def sampling_scheduler(self, num_steps: int | None = None) -> DDIMScheduler:
        # "trailing" spacing: the first step is the last training timestep, where x_T is pure noise (with
        # "leading", 10 steps of 100 start at t=90, whose x_t the DiT learned to hold 14% signal, and 1 step runs at
        # t=0); Lin et al. 2024, "Common Diffusion Noise Schedules and Sample Steps are Flawed".
        scheduler = DDIMScheduler(**self._scheduler_kwargs(), set_alpha_to_one=True, timestep_spacing="trailing")
        scheduler.set_timesteps(num_steps or self.config.inference_steps)
        return scheduler

    # ------------------------------------------------------------------ loss and sampling
    def loss(
        self,
        actions: torch.Tensor,
        latent_actions: torch.Tensor,
        reflection: torch.Tensor | None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        timesteps: torch.Tensor | None = None,
        observation: torch.Tensor | None = None,
        proprio: torch.Tensor | None = None,
        points: torch.Tensor | None = None,
        goal: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """L_diff (eq. 6): x_s = alpha_s tau + sigma_s eps at a random s; MSE between eps and its prediction.

        Each chunk is noised ``config.noise_samples`` (R) times, at R timesteps: the DiT then learns R times
        per forward of the VLM, which costs far more than the DiT. ``noise`` (B, R, k, action_dim) or, for
        R = 1, (B, k, action_dim), and ``timesteps`` (B, R) or (B,) may be given per sample (the trainer does,
        so that multi-process runs draw what one process would); otherwise they are drawn from ``generator``.
        ``points``, ``goal``: as in ``memory``.
        """
        actions = actions.float()  # L_diff in float32 (``denoise``)
        if self.head == "flow":
            return self._flow_loss(actions, latent_actions, reflection, generator, noise, timesteps, observation,
                                   proprio, points, goal)
        scheduler = self.training_scheduler()
        b, r = actions.shape[0], self.config.noise_samples
        if noise is None:
            shape = (b, r, *actions.shape[1:])
            noise = torch.randn(shape, generator=generator, device=actions.device, dtype=actions.dtype)
        if timesteps is None:
            steps = self.config.train_timesteps
            timesteps = torch.randint(0, steps, (b, r), generator=generator, device=actions.device)
        noise = noise.to(device=actions.device, dtype=actions.dtype).reshape(b * r, *actions.shape[1:])
        t = timesteps.to(actions.device).reshape(b * r)

        def rep(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.repeat_interleave(r, dim=0)

        memory = self.memory(latent_actions, observation, proprio, points, goal)  # once per chunk, for its R copies
        if r > 1:
            actions, reflection = rep(actions), rep(reflection)
        noisy = scheduler.add_noise(actions, noise, t)
        pred = self.denoise(noisy, t, memory, reflection)
        kind = self.config.prediction_type
        if kind == "epsilon":
            target = noise
        elif kind == "sample":
            target = actions
        else:
            target = scheduler.get_velocity(actions, noise, t)
        return F.mse_loss(pred, target)

    def flow_times(self, timesteps: torch.Tensor) -> torch.Tensor:
        """Flow times tau in [0.001, 1] from integer timesteps in [0, train_timesteps): the inverse CDF of
        Beta(1.5, 1) at the step's quantile, so the trainer's per-sample timesteps (drawn uniformly, the same in
        every process) give pi0's time distribution."""
        u = (timesteps.float() + 0.5) / self.config.train_timesteps
        return u.pow(1.0 / 1.5) * 0.999 + 0.001

    def _flow_loss(
        self, actions: torch.Tensor, latent_actions: torch.Tensor, reflection: torch.Tensor | None,
        generator: torch.Generator | None, noise: torch.Tensor | None, timesteps: torch.Tensor | None,
        observation: torch.Tensor | None, proprio: torch.Tensor | None, points: torch.Tensor | None,
        goal: torch.Tensor | None,
    ) -> torch.Tensor:
        """Conditional flow matching: MSE between the predicted velocity at x_tau and eps - a (``noise_samples``
        noisy copies per chunk, as ``loss``)."""
        b, r = actions.shape[0], self.config.noise_samples
        if noise is None:
            noise = torch.randn((b, r, *actions.shape[1:]), generator=generator, device=actions.device)
        if timesteps is None:
            timesteps = torch.randint(0, self.config.train_timesteps, (b, r), generator=generator,
                                      device=actions.device)
        noise = noise.to(device=actions.device, dtype=actions.dtype).reshape(b * r, *actions.shape[1:])
        tau = self.flow_times(timesteps.to(actions.device).reshape(b * r))
        memory = self.memory(latent_actions, observation, proprio, points, goal)
        if r > 1:
            actions = actions.repeat_interleave(r, dim=0)
            reflection = None if reflection is None else reflection.repeat_interleave(r, dim=0)
        t = tau[:, None, None]
        x = t * noise + (1 - t) * actions
        v = self.denoise(x, tau * self.config.train_timesteps, memory, reflection)
        return F.mse_loss(v, noise - actions)

    @torch.no_grad()
    def _flow_sample(
        self, x: torch.Tensor, memory: torch.Tensor, reflection: torch.Tensor | None, num_steps: int | None,
        guide: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> torch.Tensor:
        """Euler integration of the velocity field from tau = 1 (x, noise) to 0; ``guide``: RTC's inpainting, on the
        clean chunk the velocity implies, x0 = x - tau v."""
        n = num_steps or self.config.flow_steps
        b = x.shape[0]
        for i in range(n):
            tau = 1.0 - i / n
            t = torch.full((b,), tau * self.config.train_timesteps, device=x.device)
            v = self.denoise(x, t, memory, reflection)
            if guide is not None:
                target, weight = guide
                x0 = x - tau * v
                v = (x - (weight * target + (1 - weight) * x0)) / tau
            x = x - v / n
        return x

    @torch.no_grad()
    def sample(
        self,
        latent_actions: torch.Tensor,
        reflection: torch.Tensor | None,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
        observation: torch.Tensor | None = None,
        proprio: torch.Tensor | None = None,
        noise_scale: float = 1.0,
        goal: torch.Tensor | None = None,
        prefix: torch.Tensor | None = None,
        prefix_weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """An action chunk (B, k, action_dim) in normalised units, from Gaussian noise by DDIM (``goal``: as in
        ``memory``).

        ``noise_scale`` multiplies the initial noise x_T (1: the sampler as trained; 0: every call starts from
        the same x_T = 0, so the chunk is a deterministic function of the conditioning, as a regressor's is).

        ``prefix`` (B, n, action_dim), n <= k, with ``prefix_weights`` (n,) in [0, 1]: inpainting for real-time
        chunking (``policy.rtc``). At every denoising step the predicted clean chunk x0 is pulled towards the
        prefix row by row, x0 <- w x0_prefix + (1 - w) x0, before the DDIM update, so later steps denoise a chunk
        consistent with it; rows of weight 1 (the committed actions) are the prefix exactly in the result."""
        if noise_scale < 0:
            raise ValueError(f"noise_scale: must be >= 0, got {noise_scale}")
        scheduler = self.sampling_scheduler(num_steps)
        b = latent_actions.shape[0]
        x = torch.randn((b, self.chunk_size, self.action_dim), generator=generator, dtype=torch.float32)
        x = (x * noise_scale).to(latent_actions.device)  # the diffusion state stays float32 (``denoise``)
        guide = None if prefix is None else self._inpainting(prefix, prefix_weights, x)
        memory = self.memory(latent_actions, observation, proprio, goal=goal)  # once, reused by every denoising step
        if self.head == "flow":
            x = self._flow_sample(x, memory, reflection, num_steps, guide)
            if guide is not None:
                x = torch.where(guide[1] >= 1.0, guide[0], x)
            return x.clamp(-1.0, 1.0)
        for t in scheduler.timesteps:
            out = self.denoise(x, t.expand(b).to(x.device), memory, reflection)
            if guide is not None:
                out = self._pull_towards(out, t, x, scheduler, *guide)
            x = scheduler.step(out, t, x).prev_sample
        if guide is not None:  # committed rows exactly (the last step's x0 already is, up to float rounding)
            target, weight = guide
            x = torch.where(weight >= 1.0, target, x)
        return x.clamp(-1.0, 1.0)

    def _inpainting(
        self, prefix: torch.Tensor, weights: torch.Tensor | None, like: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(target chunk (B, k, a), row weights (1, k, 1)) of a prefix: rows past the prefix weigh 0."""
        b, k, a = like.shape
        n = prefix.shape[1]
        if prefix.ndim != 3 or prefix.shape[0] != b or prefix.shape[2] != a or n > k:
            raise ValueError(f"prefix: expected ({b}, <= {k}, {a}), got {tuple(prefix.shape)}")
        w = torch.ones(n) if weights is None else torch.as_tensor(weights, dtype=torch.float32).flatten()
        if w.shape[0] != n or bool((w < 0).any() or (w > 1).any()):
            raise ValueError(f"prefix_weights: expected {n} weights in [0, 1], got {tuple(w.shape)}")
        target = like.new_zeros(b, k, a)
        target[:, :n] = prefix.to(like)
        weight = like.new_zeros(1, k, 1)
        weight[0, :n, 0] = w.to(like)
        return target, weight

    def _pull_towards(
        self, out: torch.Tensor, t: torch.Tensor, x: torch.Tensor, scheduler: DDIMScheduler,
        target: torch.Tensor, weight: torch.Tensor,
    ) -> torch.Tensor:
        """The DiT's output with its implied clean chunk x0 moved towards ``target`` by ``weight`` (any
        ``prediction_type``: x0 is read from the output and the output rebuilt from the new x0)."""
        alpha = scheduler.alphas_cumprod[int(t)].to(x)
        a, s = alpha.sqrt(), (1 - alpha).sqrt()
        kind = self.config.prediction_type
        if kind == "sample":
            return weight * target + (1 - weight) * out
        if kind == "epsilon":
            x0 = (x - s * out) / a
            x0 = weight * target + (1 - weight) * x0
            return (x - a * x0) / s
        x0 = a * x - s * out  # v-prediction: v = a eps - s x0, x = a x0 + s eps
        x0 = weight * target + (1 - weight) * x0
        eps = (x - a * x0) / s
        return a * eps - s * x0
