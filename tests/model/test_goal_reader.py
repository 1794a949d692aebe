"""The goal reader (``ActionExpertConfig.goal_reader``): a goal code FiLMs the conv reader's trunk."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla.config import CollabVLAConfig
from collabvla.errors import ConfigError, InputError
from collabvla.model.collabvla import CollabVLA
from collabvla.model.observation_encoder import GoalEncoder, KeypointEncoder
from collabvla.prompts import reader_goal
from tests.conftest import conv_config, make_sample, random_action_frames, stage1_model


def goal_config() -> CollabVLAConfig:
    cfg = conv_config(CollabVLAConfig.preset("tiny"))
    return dataclasses.replace(cfg, action_expert=dataclasses.replace(cfg.action_expert, goal_reader=True))


@pytest.fixture(scope="module")
def model() -> CollabVLA:
    return stage1_model(goal_config())


def open_goal_film(m: CollabVLA) -> None:
    """Give the reader's zero-initialised goal FiLM random weights, as training would move them."""
    with torch.no_grad():
        m.action_expert.keypoints.goal_film.weight.normal_(std=0.5)


def test_the_goal_reader_needs_the_conv_memory():
    expert = CollabVLAConfig.preset("tiny").action_expert
    with pytest.raises(ConfigError, match="goal_reader"):
        dataclasses.replace(expert, observation_encoder="patches", goal_reader=True)
    with pytest.raises(ConfigError, match="goal_reader_dim"):
        dataclasses.replace(expert, observation_encoder="conv", goal_reader=True, goal_reader_dim=6)


def test_reader_goal_is_the_goal_text_and_the_tips():
    assert reader_goal("put the carrot <image> on the plate", None) == "put the carrot on the plate"
    assert reader_goal("put the carrot on the plate", "the red carrot") == "put the carrot on the plate the red carrot"
    assert reader_goal("put the carrot on the plate", "  ") == "put the carrot on the plate"


def test_goal_code_reads_word_order_and_ignores_padding():
    torch.manual_seed(0)
    enc = GoalEncoder(embed_dim=16, dim=32)
    words = torch.randn(3, 16)
    red_blue = words[None, [0, 1, 2]]
    blue_red = words[None, [2, 1, 0]]
    mask = torch.ones(1, 3, dtype=torch.bool)
    assert (enc(red_blue, mask) - enc(blue_red, mask)).abs().max() > 1e-3  # same words, another order
    padded = torch.cat([red_blue, torch.randn(1, 2, 16)], dim=1)
    pad_mask = torch.tensor([[True, True, True, False, False]])
    torch.testing.assert_close(enc(padded, pad_mask), enc(red_blue, mask))


def test_goal_film_starts_as_the_plain_reader_and_then_moves_the_keypoints():
    torch.manual_seed(0)
    plain = KeypointEncoder(hidden=32, channels=16, keypoints=8)
    goal = KeypointEncoder(hidden=32, channels=16, keypoints=8, goal_dim=12)
    goal.load_state_dict(plain.state_dict(), strict=False)
    pixels, codes = torch.rand(2, 3, 32, 32) * 2 - 1, torch.randn(2, 12)
    torch.testing.assert_close(goal.locate(pixels, codes), plain.locate(pixels))  # zero-initialised FiLM
    with torch.no_grad():
        goal.goal_film.weight.normal_(std=0.5)
    same = pixels[:1].expand(2, -1, -1, -1)
    points = goal.locate(same, codes)
    assert (points[0] - points[1]).abs().max() > 1e-3  # one frame, two goals: two readings
    with pytest.raises(ValueError, match="goal code"):
        goal.locate(pixels)
    with pytest.raises(ValueError, match="without a goal reader"):
        plain.locate(pixels, codes)


def test_goal_reader_trains_from_l_diff_and_leaves_the_embeddings_alone(model):
    rng = np.random.default_rng(0)
    samples = [make_sample(rng, model.config, tip="the red cube") for _ in range(2)]
    for s in samples:
        frames = random_action_frames(rng, model.config, 3)
        s.action_frames = (*frames, np.zeros((3, 2, 3), np.float32),
                           np.array(["pick up the cube", "pick up the cube the red cube", "stack it"], dtype=object))
    batch = model.processor.collate(samples)
    assert batch["frame_goal_ids"].shape[0] == 6 and batch["goal_ids"].shape[0] == 2
    expected, _ = model.processor.reader_goal_ids(["pick up the red cube the red cube"])
    torch.testing.assert_close(batch["goal_ids"][0, : expected.shape[1]], expected[0])
    open_goal_film(model)
    model.zero_grad()
    model(batch)["loss"].backward()  # the main rows' and the frames' L_diff
    encoder = model.action_expert.goal_encoder
    assert encoder.embed_in.weight.grad.abs().sum() > 0 and encoder.position.grad.abs().sum() > 0
    model.zero_grad()
    model(batch, frames_only=True)["loss"].backward()  # the VLM does not run: what reaches W0 is the reader's
    assert encoder.embed_in.weight.grad.abs().sum() > 0
    embeddings = model.language_model.embed_tokens.weight
    assert embeddings.grad is None or not embeddings.grad.any()
    del batch["frame_goal_ids"]
    with pytest.raises(InputError, match="frame_goal_ids"):
        model(batch)


def test_the_human_tip_steers_the_sampled_actions(model):
    open_goal_film(model)
    rng = np.random.default_rng(1)
    sample = make_sample(rng, model.config)
    chunks = {}
    for tip in (None, "the red cube on your left"):
        sample.human_tip = tip
        chunks[tip] = model.predict_step(sample, generator=torch.Generator().manual_seed(0)).actions
    assert (chunks[None] - chunks["the red cube on your left"]).abs().max() > 1e-3
    latent = torch.zeros(model.config.num_act_queries, model.hidden_size)
    with pytest.raises(InputError, match="goal_text"):
        model.sample_actions(latent, torch.zeros(model.hidden_size), observation=torch.zeros(3, 64, 64),
                             proprio=torch.zeros(model.config.proprio_dim))


def test_the_policy_reads_the_instruction_and_the_answer_into_the_goal_reader(model, monkeypatch):
    from collabvla import CollabPolicy, Observation

    with torch.no_grad():
        model.ask_head.net[-1].bias.fill_(20.0)  # always ask

    class Human:
        def answer(self, question, image):
            return "the red cube"

    read = []
    real = model.sample_actions
    monkeypatch.setattr(model, "sample_actions", lambda *a, **k: read.append(k["goal_text"]) or real(*a, **k))
    policy = CollabPolicy(model, human=Human())
    policy.reset("pick up the cube")
    size = model.config.image_size
    obs = Observation(image=np.zeros((size, size, 3), np.uint8), proprio=np.zeros(model.config.proprio_dim, np.float32))
    assert policy.step(obs).asked
    assert read == ["pick up the cube the red cube"]


def test_deeper_trunk_widens_the_receptive_field_and_keeps_old_weights_loading():
    """``conv_blocks``: residual dilated blocks before the keypoint maps; 0 keeps the 3-layer trunk's weights."""
    torch.manual_seed(0)
    plain = KeypointEncoder(hidden=32, channels=16, keypoints=8, goal_dim=12)
    deep = KeypointEncoder(hidden=32, channels=16, keypoints=8, goal_dim=12, blocks=3)
    assert [b.conv.dilation[0] for b in deep.blocks] == [2, 4, 1]
    missing, unexpected = deep.load_state_dict(
        {k: v for k, v in plain.state_dict().items() if not k.startswith("goal_film")}, strict=False)
    assert not unexpected and all(k.startswith(("blocks.", "goal_film")) for k in missing)

    def reach(encoder: KeypointEncoder) -> int:
        """Input pixels (columns) that move the keypoint maps' logit at the centre, through the convolutions alone
        (GroupNorm's statistics span the whole image)."""
        pixels = torch.zeros(1, 3, 64, 64, requires_grad=True)
        x = torch.cat([pixels, torch.zeros(1, 2, 64, 64)], 1)
        for i, layer in enumerate(encoder.trunk):
            if i == encoder.MAPS:
                for block in encoder.blocks:
                    x = x + block.conv(x)
            if isinstance(layer, torch.nn.Conv2d):
                x = layer(x)
        x[0, :, 16, 16].sum().backward()
        return int((pixels.grad.abs().sum((0, 1, 2)) > 0).sum())

    assert reach(plain) == 11 and reach(deep) == 39
    codes, pixels = torch.randn(2, 12), torch.rand(1, 3, 32, 32).expand(2, -1, -1, -1) * 2 - 1
    torch.testing.assert_close(*deep.locate(pixels, codes))  # zero-initialised FiLM: the goal does not matter yet
    with torch.no_grad():
        deep.goal_film.weight[2 * 2 * 16:].normal_(std=0.5)  # only the blocks' FiLM rows
    points = deep.locate(pixels, codes)
    assert (points[0] - points[1]).abs().max() > 1e-3  # the goal reaches the blocks


def test_conv_blocks_are_checked_and_built_into_the_expert():
    expert = conv_config(CollabVLAConfig.preset("tiny")).action_expert
    with pytest.raises(ConfigError, match="conv_blocks"):
        dataclasses.replace(expert, conv_blocks=-1)
    cfg = goal_config()
    cfg = dataclasses.replace(cfg, action_expert=dataclasses.replace(cfg.action_expert, conv_blocks=2))
    assert len(CollabVLA(cfg).action_expert.keypoints.blocks) == 2


def test_reader_goal_leads_with_the_reflection_which_the_cut_never_takes():
    long_goal = " ".join(["put the carrot on the plate"] * 20)
    text = reader_goal(long_goal, "the red carrot", "Now reach the red carrot.")
    assert text.startswith("Now reach the red carrot. put the carrot") and text.endswith("the red carrot")
    assert reader_goal("put the carrot on the plate", None, "  ") == "put the carrot on the plate"
    with pytest.raises(ConfigError, match="goal_reader_reflection"):
        dataclasses.replace(CollabVLAConfig.preset("tiny").action_expert, goal_reader_reflection=True)


def test_a_reader_of_the_reflection_reads_the_samples_and_the_policys_reflection(model, monkeypatch):
    """goal_reader_reflection: training batches give the reader each sample's (teacher-forced) reflection before
    its goal, and the policy the reflection it just decoded; without the option neither reaches the reader."""
    from collabvla import CollabPolicy, Observation

    cfg = dataclasses.replace(model.config, action_expert=dataclasses.replace(
        model.config.action_expert, goal_reader_reflection=True))
    reads = CollabVLA(cfg).eval()
    reads.load_state_dict(model.state_dict())
    rng = np.random.default_rng(0)
    a, b = make_sample(rng, cfg), make_sample(rng, cfg)
    b.goal_text, b.human_tip, b.reflection = a.goal_text, a.human_tip, a.reflection + " Then lift it."
    with_reflection = reads.processor.collate([a, b])
    assert not torch.equal(with_reflection["goal_ids"][0], with_reflection["goal_ids"][1])
    plain = model.processor.collate([a, b])
    assert torch.equal(plain["goal_ids"][0], plain["goal_ids"][1])
    read = []
    real = reads.sample_actions
    monkeypatch.setattr(reads, "sample_actions", lambda *a, **k: read.append(k["goal_text"]) or real(*a, **k))
    policy = CollabPolicy(reads)
    policy.reset("pick up the cube")
    size = cfg.image_size
    step = policy.step(Observation(image=np.zeros((size, size, 3), np.uint8),
                                   proprio=np.zeros(cfg.proprio_dim, np.float32)))
    assert step.reflection and read == [reader_goal("pick up the cube", None, step.reflection)]
