"""The DiT action expert: FiLM and cross-attention really condition the actions; schedulers from diffusers."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from collabvla.config import ActionExpertConfig
from collabvla.data.keypoint_targets import KEYPOINT_TARGETS
from collabvla.errors import ConfigError
from collabvla.model.action_expert import ActionExpert, CrossAttention
from collabvla.model.observation_encoder import LABELLED_KEYPOINTS

D = 32


def _expert(use_film=True, **kw):
    torch.manual_seed(0)
    cfg = ActionExpertConfig(hidden_size=32, num_layers=2, num_heads=4, use_film=use_film, **kw)
    return ActionExpert(cfg, action_dim=4, chunk_size=8, num_latents=3, cond_dim=D).eval()


@pytest.fixture
def inputs():
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(2, 8, 4, generator=g),
        torch.tensor([3, 40]),
        torch.randn(2, 3, D, generator=g),
        torch.randn(2, D, generator=g),
    )


def test_film_conditions_the_output(inputs):
    x, t, z, r = inputs
    dit = _expert()
    with torch.no_grad():
        a, b = dit(x, t, z, r), dit(x, t, z, r + torch.randn_like(r))
    assert not torch.allclose(a, b, atol=1e-4)
    assert all(block.film is not None for block in dit.blocks)


def test_no_film_ignores_the_reflection(inputs):
    x, t, z, r = inputs
    dit = _expert(use_film=False)
    assert all(block.film is None for block in dit.blocks)
    with torch.no_grad():
        torch.testing.assert_close(dit(x, t, z, r), dit(x, t, z, torch.randn_like(r)))


def test_cross_attention_conditions_the_output(inputs):
    x, t, z, r = inputs
    dit = _expert()
    with torch.no_grad():
        a, b = dit(x, t, z, r), dit(x, t, z + torch.randn_like(z), r)
    assert not torch.allclose(a, b, atol=1e-4)


def test_observation_memory_conditions_the_output(inputs):
    x, t, z, r = inputs
    torch.manual_seed(0)
    cfg = ActionExpertConfig(hidden_size=32, num_layers=2, num_heads=4, observation_memory=True)
    dit = ActionExpert(cfg, action_dim=4, chunk_size=8, num_latents=3, cond_dim=D, num_observation_tokens=5).eval()
    obs = torch.randn(2, 5, D, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        a, b = dit(x, t, z, r, obs), dit(x, t, z, r, obs + torch.randn_like(obs))
        c = dit(x, t, z + torch.randn_like(z), r, obs)
    assert not torch.allclose(a, b, atol=1e-4)  # the image features reach the actions
    assert not torch.allclose(a, c, atol=1e-4)  # and z still does
    with pytest.raises(ValueError, match="observation memory needs"):
        dit(x, t, z, r)
    with pytest.raises(ValueError, match="observation memory needs"):
        dit(x, t, z, r, obs[:, :4])
    # off (the paper's expert): no observation parameters, and the features are not used
    off = _expert()
    assert off.num_observation_tokens == 0 and not hasattr(off, "observation_in")
    with torch.no_grad():
        torch.testing.assert_close(off(x, t, z, r, obs), off(x, t, z, r))


def test_timestep_conditions_the_output(inputs):
    x, t, z, r = inputs
    dit = _expert()
    with torch.no_grad():
        assert not torch.allclose(dit(x, t, z, r), dit(x, t + 30, z, r), atol=1e-4)


def test_schedulers_are_configurable_and_sampling_is_seeded(inputs):
    _, _, z, r = inputs
    dit = _expert(train_timesteps=200, inference_steps=5)
    assert dit.training_scheduler().config.num_train_timesteps == 200
    assert len(dit.sampling_scheduler().timesteps) == 5
    assert len(dit.sampling_scheduler(3).timesteps) == 3
    a = dit.sample(z, r, generator=torch.Generator().manual_seed(0))
    b = dit.sample(z, r, generator=torch.Generator().manual_seed(0))
    c = dit.sample(z, r, generator=torch.Generator().manual_seed(1))
    assert a.shape == (2, 8, 4) and torch.equal(a, b) and not torch.equal(a, c)
    assert a.abs().max() <= 1.0


@pytest.mark.parametrize("steps", [1, 4, 10])
def test_sampling_starts_from_pure_noise(steps):
    """DDIM's first step is the last training timestep, where x_T is pure noise, for any number of steps
    ("trailing" spacing; "leading" would run 1 step at t=0 and start 10 steps at t=90)."""
    dit = _expert(train_timesteps=100)
    timesteps = dit.sampling_scheduler(steps).timesteps.tolist()
    assert len(timesteps) == steps and timesteps[0] == 99 and timesteps == sorted(timesteps, reverse=True)


def test_noise_scale_zero_samples_deterministically(inputs):
    _, _, z, r = inputs
    dit = _expert()
    a = dit.sample(z, r, generator=torch.Generator().manual_seed(0), noise_scale=0.0)
    b = dit.sample(z, r, generator=torch.Generator().manual_seed(1), noise_scale=0.0)
    c = dit.sample(z, r + 1, generator=torch.Generator().manual_seed(1), noise_scale=0.0)
    assert torch.equal(a, b) and not torch.allclose(a, c)
    with pytest.raises(ValueError, match="noise_scale"):
        dit.sample(z, r, noise_scale=-1.0)


def test_denoising_loss_trains(inputs):
    _, _, z, r = inputs
    dit = _expert().train()
    actions = torch.tanh(torch.randn(2, 8, 4, generator=torch.Generator().manual_seed(2)))
    opt = torch.optim.Adam(dit.parameters(), lr=3e-3)

    def loss():
        return dit.loss(actions, z, r, generator=torch.Generator().manual_seed(5))

    before = loss().item()
    for _ in range(15):
        opt.zero_grad()
        loss().backward()
        opt.step()
    assert loss().item() < before
    assert dataclasses.is_dataclass(dit.config)


@pytest.mark.parametrize("kind", ["epsilon", "sample", "v_prediction"])
def test_loss_regresses_the_configured_target(inputs, kind, monkeypatch):
    """L_diff compares the DiT's output with eps, the clean chunk tau, or the velocity, per prediction_type; a
    denoiser that outputs exactly that target has zero loss, and the sampler reads its output the same way."""
    _, _, z, r = inputs
    dit = _expert(prediction_type=kind)
    actions = torch.rand(2, 8, 4) * 2 - 1
    noise, steps = torch.randn(2, 8, 4), torch.tensor([5, 70])
    scheduler = dit.training_scheduler()
    assert scheduler.config.prediction_type == dit.sampling_scheduler().config.prediction_type == kind
    target = {
        "epsilon": noise,
        "sample": actions,
        "v_prediction": scheduler.get_velocity(actions, noise, steps),
    }[kind]
    monkeypatch.setattr(ActionExpert, "denoise", lambda self, *a: target)
    assert float(dit.loss(actions, z, r, noise=noise, timesteps=steps)) == pytest.approx(0.0, abs=1e-10)
    monkeypatch.setattr(ActionExpert, "denoise", lambda self, *a: target + 0.5)
    assert float(dit.loss(actions, z, r, noise=noise, timesteps=steps)) == pytest.approx(0.25, rel=1e-5)


def test_noise_samples_average_the_loss_over_draws(inputs):
    """With noise_samples = R, L_diff is the mean of the R single-draw losses, each with its own noise and
    timestep; the conditioning is shared (repeated per draw)."""
    _, _, z, r = inputs
    single = _expert()
    multi = _expert(noise_samples=3)
    multi.load_state_dict(single.state_dict())
    actions = torch.rand(2, 8, 4) * 2 - 1
    noise = torch.randn(2, 3, 8, 4, generator=torch.Generator().manual_seed(7))
    steps = torch.tensor([[5, 40, 90], [70, 1, 30]])
    with torch.no_grad():
        got = multi.loss(actions, z, r, noise=noise, timesteps=steps)
        each = [single.loss(actions, z, r, noise=noise[:, i], timesteps=steps[:, i]) for i in range(3)]
    torch.testing.assert_close(got, torch.stack(each).mean())
    with pytest.raises(ConfigError, match="noise_samples"):
        ActionExpertConfig(noise_samples=0)


def test_cross_attention_shares_each_chunks_memory_across_its_noisy_copies():
    """A memory (B, M, d) read by B*R action rows gives what the memory repeated R times gives, and each row
    reads its own chunk's memory."""
    torch.manual_seed(0)
    attn = CrossAttention(D, 4)
    x, memory = torch.randn(6, 8, D), torch.randn(2, 5, D)
    with torch.no_grad():
        shared = attn(x, memory)
        torch.testing.assert_close(shared, attn(x, memory.repeat_interleave(3, dim=0)))
        assert not torch.allclose(shared[:3], attn(x[:3], memory[1:]), atol=1e-4)
        # softmax(q k^T / sqrt(dh)) v per head, written out, row i reading memory i // 3
        h, dh = 4, D // 4
        q = attn.q_proj(x).view(6, 8, h, dh).transpose(1, 2)
        mem = memory.repeat_interleave(3, dim=0)
        k, v = (p(mem).view(6, 5, h, dh).transpose(1, 2) for p in (attn.k_proj, attn.v_proj))
        by_hand = (torch.softmax(q @ k.transpose(-1, -2) / dh**0.5, -1) @ v).transpose(1, 2).reshape(6, 8, D)
        torch.testing.assert_close(shared, attn.out_proj(by_hand))
    with pytest.raises(ValueError, match="multiple"):
        attn(x[:5], memory)


def test_spatial_soft_argmax_finds_the_peak():
    """A map peaked at pixel (row 2, col 5) of an 8x8 grid gives that pixel's (x, y) in [-1, 1]."""
    from collabvla.model.observation_encoder import spatial_soft_argmax

    maps = torch.full((1, 1, 8, 8), -30.0)
    maps[0, 0, 2, 5] = 30.0
    xy = spatial_soft_argmax(maps)[0, 0]
    grid = torch.linspace(-1, 1, 8)
    torch.testing.assert_close(xy, torch.stack([grid[5], grid[2]]))


def test_conv_observation_memory_reads_the_pixels(inputs):
    """observation_encoder="conv": the memory holds keypoint tokens read from the frame's pixels; another frame
    changes the actions, z still does, and the patch-feature projection does not exist."""
    x, t, z, r = inputs
    torch.manual_seed(0)
    cfg = ActionExpertConfig(hidden_size=32, num_layers=2, num_heads=4, observation_memory=True,
                             observation_encoder="conv", conv_channels=8, conv_keypoints=6)
    dit = ActionExpert(cfg, action_dim=4, chunk_size=8, num_latents=3, cond_dim=D, num_observation_tokens=5).eval()
    assert dit.reads_pixels and dit.num_observation_tokens == 6 + 1 and not hasattr(dit, "observation_in")
    g = torch.Generator().manual_seed(3)
    pixels = torch.randn(2, 3, 16, 16, generator=g)
    with torch.no_grad():
        assert dit.memory(z, pixels).shape == (2, 3 + 7, 32)
        a, b = dit(x, t, z, r, pixels), dit(x, t, z, r, torch.randn(2, 3, 16, 16, generator=g))
        c = dit(x, t, z + torch.randn_like(z), r, pixels)
    assert not torch.allclose(a, b, atol=1e-4) and not torch.allclose(a, c, atol=1e-4)
    with pytest.raises(ValueError, match="needs \\(B, 3, S, S\\) pixels"):
        dit(x, t, z, r)
    with pytest.raises(ValueError, match="needs \\(B, 3, S, S\\) pixels"):
        dit(x, t, z, r, torch.randn(2, 5, 32))
    with pytest.raises(ConfigError, match="observation_encoder"):
        ActionExpertConfig(observation_encoder="resnet")


def test_conv_observation_memory_reads_the_proprio_as_a_token(inputs):
    """Built with proprio_dim, the conv memory holds one more token, the robot state; it conditions the actions
    and is required."""
    x, t, z, r = inputs
    torch.manual_seed(0)
    cfg = ActionExpertConfig(hidden_size=32, num_layers=2, num_heads=4, observation_memory=True,
                             observation_encoder="conv", conv_channels=8, conv_keypoints=6)
    dit = ActionExpert(cfg, action_dim=4, chunk_size=8, num_latents=3, cond_dim=D, proprio_dim=5).eval()
    assert dit.num_observation_tokens == 6 + 1 + 1
    g = torch.Generator().manual_seed(3)
    pixels, proprio = torch.randn(2, 3, 16, 16, generator=g), torch.randn(2, 5, generator=g)
    with torch.no_grad():
        a, b = dit(x, t, z, r, pixels, proprio), dit(x, t, z, r, pixels, proprio + 1.0)
    assert not torch.allclose(a, b, atol=1e-4)
    with pytest.raises(ValueError, match="needs \\(B, 5\\) proprioception"):
        dit(x, t, z, r, pixels)


def test_closed_condition_gates_make_the_dit_ignore_z_and_the_reflection(inputs):
    x, t, z, r = inputs
    dit = _expert(condition_gate=True)
    with torch.no_grad():
        torch.testing.assert_close(dit(x, t, z, r), dit(x, t, torch.zeros_like(z), torch.zeros_like(r)))
    loss = dit.train().loss(x, z, r, torch.Generator().manual_seed(0))
    loss.backward()
    gates = [dit.memory_gate] + [block.film.gate for block in dit.blocks]
    assert all(g.grad is not None and float(g.grad.abs()) > 0 for g in gates)  # the condition can come in
    with torch.no_grad():
        for g in gates:
            g.fill_(0.5)
        a, b = dit.eval()(x, t, z, r), dit(x, t, z + torch.randn_like(z), r + torch.randn_like(r))
    assert not torch.allclose(a, b, atol=1e-4)  # open gates condition the actions again


def test_condition_gates_are_off_by_default(inputs):
    dit = _expert()
    assert dit.memory_gate is None and all(block.film.gate is None for block in dit.blocks)


def test_first_frame_joins_the_memory_read_by_the_same_reader(inputs):
    """action_expert.first_frame: the conv memory also holds the first frame's keypoint tokens (B, 6, S, S
    pixels: [NOW], then the first frame), read by the same reader and marked by their own code; the first frame
    conditions the actions."""
    x, t, z, r = inputs
    torch.manual_seed(0)
    cfg = ActionExpertConfig(hidden_size=32, num_layers=2, num_heads=4, observation_memory=True,
                             observation_encoder="conv", conv_channels=8, conv_keypoints=6, first_frame=True)
    dit = ActionExpert(cfg, action_dim=4, chunk_size=8, num_latents=3, cond_dim=D, proprio_dim=5).eval()
    assert dit.reads_first_frame and dit.pixel_channels == 6 and dit.num_observation_tokens == 2 * (6 + 1) + 1
    g = torch.Generator().manual_seed(3)
    now, first, proprio = (torch.randn(2, 3, 16, 16, generator=g), torch.randn(2, 3, 16, 16, generator=g),
                           torch.randn(2, 5, generator=g))
    with torch.no_grad():
        points = dit.locate(torch.cat([now, first], 1))
        assert points.shape == (2, 12, 2)
        torch.testing.assert_close(points[:, :6], dit.keypoints.locate(now))
        torch.testing.assert_close(points[:, 6:], dit.keypoints.locate(first))
        assert dit.memory(z, torch.cat([now, first], 1), proprio).shape == (2, 3 + 15, 32)
        a = dit(x, t, z, r, torch.cat([now, first], 1), proprio)
        b = dit(x, t, z, r, torch.cat([now, torch.randn(2, 3, 16, 16, generator=g)], 1), proprio)
        same = dit(x, t, z, r, torch.cat([now, now], 1), proprio)
        dit.first_frame_code.zero_()  # unmarked, the first frame's tokens are the [NOW] frame's when they agree
        unmarked = dit.memory(z, torch.cat([now, now], 1), proprio)
    assert not torch.allclose(a, b, atol=1e-4) and not torch.allclose(a, same, atol=1e-4)
    torch.testing.assert_close(unmarked[:, 3:10], unmarked[:, 10:17])
    with pytest.raises(ValueError, match="needs \\(B, 6, S, S\\) pixels"):
        dit(x, t, z, r, now, proprio)
    with pytest.raises(ConfigError, match="first_frame"):
        ActionExpertConfig(first_frame=True)
    pixels = torch.cat([now, first], 1).requires_grad_(True)  # the reader learns on [NOW] alone
    dit.train().loss(x, z, r, torch.Generator().manual_seed(0), observation=pixels, proprio=proprio).backward()
    assert pixels.grad[:, :3].abs().sum() > 0 and torch.all(pixels.grad[:, 3:] == 0)


@pytest.mark.parametrize("first_frame", [False, True])
def test_detached_labelled_keypoints_take_no_gradient_from_l_diff(inputs, first_frame):
    """``detach_labelled_keypoints``: L_diff reaches every keypoint but the labelled ones (0 and 1, of each frame
    the reader reads), which only L_kp then places; off, L_diff reaches them too."""
    x, _, z, r = inputs
    grads = {}
    for detach in (False, True):
        torch.manual_seed(0)
        cfg = ActionExpertConfig(hidden_size=32, num_layers=2, num_heads=4, observation_memory=True,
                                 observation_encoder="conv", conv_channels=8, conv_keypoints=6,
                                 first_frame=first_frame, detach_labelled_keypoints=detach)
        dit = ActionExpert(cfg, action_dim=4, chunk_size=8, num_latents=3, cond_dim=D, proprio_dim=5)
        channels = 6 if first_frame else 3
        pixels = torch.randn(2, channels, 16, 16, generator=torch.Generator().manual_seed(3))
        points = dit.locate(pixels).detach().requires_grad_(True)
        dit.loss(x, z, r, torch.Generator().manual_seed(0), proprio=torch.zeros(2, 5), points=points).backward()
        grads[detach] = points.grad.abs().sum(-1)  # (B, C or 2C)
    frames = grads[True].view(2, 2 if first_frame else 1, 6)
    assert torch.all(frames[..., :LABELLED_KEYPOINTS] == 0) and torch.all(frames[..., LABELLED_KEYPOINTS:] > 0)
    assert torch.all(grads[False] > 0)


def test_the_labelled_keypoints_are_the_keypoint_targets():
    assert LABELLED_KEYPOINTS == len(KEYPOINT_TARGETS)


def _eval_and_train_memories(inputs, channels: int, **options):
    """A small conv-memory DiT with ``options``, a function giving its memory of 64 fixed rows in eval mode, and
    that memory in eval mode and in one training draw."""
    z = inputs[2]
    torch.manual_seed(0)
    cfg = ActionExpertConfig(hidden_size=32, num_layers=2, num_heads=4, observation_memory=True,
                             observation_encoder="conv", conv_channels=8, conv_keypoints=6, **options)
    dit = ActionExpert(cfg, action_dim=4, chunk_size=8, num_latents=3, cond_dim=D, proprio_dim=5)
    g = torch.Generator().manual_seed(3)
    b = 64
    pixels, proprio = torch.randn(b, channels, 16, 16, generator=g), torch.randn(b, 5, generator=g)
    zz = z[:1].expand(b, -1, -1)

    def memory() -> torch.Tensor:
        with torch.no_grad():
            return dit.eval().memory(zz, pixels, proprio)

    shown = memory()
    torch.manual_seed(1)
    with torch.no_grad():
        trained = dit.train().memory(zz, pixels, proprio)
    return dit, memory, shown, trained


def test_now_keypoint_dropout_hides_the_now_frame_in_training_only(inputs):
    """action_expert.now_keypoint_dropout: in training, a row's [NOW] keypoint tokens become the learned absent
    code with the given chance (the first frame's and the proprio token stay); in eval mode never."""
    dit, memory, shown, trained = _eval_and_train_memories(inputs, 6, first_frame=True, now_keypoint_dropout=0.5)
    now = slice(3, 3 + 7)  # the 6 keypoints' tokens and the reader's summary token
    hidden = (trained[:, now] == dit.now_absent_code).all(-1).all(-1)
    assert 16 <= int(hidden.sum()) <= 48  # about half of 64 rows
    torch.testing.assert_close(trained[~hidden], shown[~hidden])
    torch.testing.assert_close(trained[hidden][:, 10:], shown[hidden][:, 10:])  # first frame, proprio: as read
    assert not torch.allclose(trained[hidden][:, now], shown[hidden][:, now])
    torch.testing.assert_close(memory(), shown)  # eval: never hidden
    with pytest.raises(ConfigError, match="needs the first frame"):
        ActionExpertConfig(observation_memory=True, observation_encoder="conv", now_keypoint_dropout=0.3)
    with pytest.raises(ConfigError, match=r"in \[0, 1\)"):
        ActionExpertConfig(observation_memory=True, observation_encoder="conv", first_frame=True,
                           now_keypoint_dropout=1.0)
    assert not hasattr(_expert(), "now_absent_code")  # off: the module is as before (older checkpoints load)


def test_proprio_dropout_hides_the_proprio_token_in_training_only(inputs):
    """action_expert.proprio_dropout: in training, a row's proprio token (the memory's last) becomes the learned
    absent code with the given chance (the keypoint tokens stay); in eval mode never."""
    dit, memory, shown, trained = _eval_and_train_memories(inputs, 3, proprio_dropout=0.5)
    hidden = (trained[:, -1] == dit.proprio_absent_code).all(-1)
    assert 16 <= int(hidden.sum()) <= 48  # about half of 64 rows
    torch.testing.assert_close(trained[~hidden], shown[~hidden])
    torch.testing.assert_close(trained[hidden][:, :-1], shown[hidden][:, :-1])  # z and the keypoints: as read
    assert not torch.allclose(trained[hidden][:, -1], shown[hidden][:, -1])
    torch.testing.assert_close(memory(), shown)  # eval: never hidden
    with pytest.raises(ConfigError, match="conv observation memory's proprio token"):
        ActionExpertConfig(proprio_dropout=0.3)
    with pytest.raises(ConfigError, match=r"in \[0, 1\)"):
        ActionExpertConfig(observation_memory=True, observation_encoder="conv", proprio_dropout=1.0)
    assert not hasattr(_expert(), "proprio_absent_code")  # off: the module is as before (older checkpoints load)
