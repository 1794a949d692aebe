"""Fast tests of the Collab-Sim base and the four Panda families.

One env per family, shared through a module-scoped fixture (creating one takes seconds). Pure-Python parts
(scripts, variants, layout, the simulated human) are tested without the simulator.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import collabvla.sim as sim
from collabvla.sim.catalogue import CATEGORIES
from collabvla.sim.human import SimulatedHuman
from collabvla.sim.scripts import HiddenScript
from collabvla.sim.variants import resolve_variant
from tests.sim.contract import check_builds_renders_and_hides_the_script, check_seeding_is_deterministic

PANDA = ("put_spoon_on_cloth", "put_carrot_on_plate", "stack_block", "put_eggplant_in_basket")


def _script_class(task: str):
    from collabvla.sim.tasks import family_module

    return family_module(task).ENV


# ------------------------------------------------------------------ pure Python
def test_names_and_light_import():
    assert sim.TASKS[4:] == PANDA and set(sim.VARIANTS) == {"basic", "long_horizon", "ambiguous", "clutter"}


@pytest.mark.parametrize("task", PANDA)
@pytest.mark.parametrize("variant", sim.VARIANTS)
def test_scripts_deterministic_and_round_trip(task, variant):
    cls = _script_class(task)
    a, b, c = cls.sample_script(variant, 5), cls.sample_script(variant, 5), cls.sample_script(variant, 6)
    assert a.to_dict() == b.to_dict()
    assert a.to_dict() != c.to_dict()
    again = HiddenScript.from_json(a.to_json())
    assert again.to_dict() == a.to_dict()
    json.dumps(a.to_dict())  # serialisable
    n = len(a.subgoals)
    assert (n >= 2) if variant == "long_horizon" else (n == 1)
    if variant == "ambiguous":
        amb = a.ambiguity
        assert amb is not None and len(amb.candidates) >= 2 and amb.answer_object in amb.candidates
        others = [name for name in amb.candidates if name != amb.answer_object]
        # the instruction leaves out which one: it names no candidate by its full name
        assert not any(name in a.instruction for name in amb.candidates), (a.instruction, others)
        assert SimulatedHuman(a).answer(amb.question) == amb.answer
    else:
        assert a.ambiguity is None
    if variant == "clutter":
        assert sum(o.role == "distractor" for o in a.objects) >= 2


def test_mix_draws_paper_proportions():
    draws = [resolve_variant("mix", s) for s in range(2000)]
    frac = {v: draws.count(v) / len(draws) for v in ("long_horizon", "ambiguous", "clutter")}
    assert abs(frac["long_horizon"] - 0.5) < 0.05 and abs(frac["ambiguous"] - 0.3) < 0.05
    assert abs(frac["clutter"] - 0.2) < 0.05
    assert resolve_variant("mix", 11) == resolve_variant("mix", 11)


def test_layout_objects_do_not_overlap():
    cls = _script_class("put_eggplant_in_basket")
    for seed in range(30):
        objs = cls.sample_script("clutter", seed).objects
        for i, a in enumerate(objs):
            for b in objs[i + 1 :]:
                fa, fb = CATEGORIES[a.category].footprint(a.yaw), CATEGORIES[b.category].footprint(b.yaw)
                apart = (abs(a.xy[0] - b.xy[0]) >= fa[0] + fb[0]) or (abs(a.xy[1] - b.xy[1]) >= fa[1] + fb[1])
                assert apart, (seed, a.name, b.name)


def test_human_answers_from_facts():
    script = _script_class("put_spoon_on_cloth").sample_script("long_horizon", 0)
    human = SimulatedHuman(script)
    assert human.answer("In which order should I do it?") == script.facts["order"]
    assert human.answer("What now?") == script.goal  # no ambiguity: the full goal


def test_bad_task_variant_image_size():
    with pytest.raises(ValueError, match="valid tasks: pick_item"):
        sim.make("fly_to_moon")
    with pytest.raises(ValueError, match="valid variants: basic"):
        sim.make("stack_block", variant="hard")
    with pytest.raises(ValueError, match="image_size"):
        sim.make("stack_block", image_size=8)


def test_asset_download_prompt_fails_fast():
    sim.guard_asset_downloads()
    from mani_skill.utils import download_asset

    with pytest.raises(sim.MissingAssetError, match="widowx"):
        download_asset.prompt_yes_no("Robot widowx not found. Download?")


# ------------------------------------------------------------------ the simulator
@pytest.fixture(scope="module")
def envs():
    import torch

    torch.set_num_threads(1)
    made = {task: sim.make(task, variant="mix", seed=0, image_size=64) for task in PANDA}
    yield made
    for env in made.values():
        env.close()


@pytest.mark.parametrize("task", PANDA)
def test_family_builds_renders_and_hides_the_script(envs, task):
    check_builds_renders_and_hides_the_script(envs[task])


def test_seeding_is_deterministic(envs):
    env = envs["put_carrot_on_plate"]
    _, o2 = check_seeding_is_deterministic(env)
    o4, _ = env.reset()  # no seed: the next one after 7
    assert env.unwrapped.hidden_script.seed == 8
    np.testing.assert_array_equal(o4["image"], o2["image"])


def test_object_boxes_frame_a_block_at_8px(envs):
    env = envs["stack_block"]
    env.reset(seed=0)
    boxes = env.unwrapped.object_boxes()
    names = [o.name for o in env.unwrapped.hidden_script.objects]
    assert set(boxes) == set(names)
    # the block nearest the image centre spans >= ~8 px
    widths = [x1 - x0 for name, (x0, y0, x1, y1) in boxes.items() if "block" in name]
    assert max(widths) >= 7


def test_run_expert_record(envs):
    from collabvla.sim.experts import run_expert

    rec = run_expert("put_spoon_on_cloth", "ambiguous", seed=1, image_size=64)
    assert rec.variant == "ambiguous" and rec.steps
    asks = [s for s in rec.steps if s.ask]
    assert len(asks) == 1 and asks[0].question and asks[0].answer == rec.script["ambiguity"]["answer"]
    assert all(s.action.shape == (4,) and np.all(np.abs(s.action) <= 1) for s in rec.steps)
    assert all(s.plan for s in rec.steps)
    assert rec.meta()["length"] == len(rec.steps)
    again = run_expert("put_spoon_on_cloth", "ambiguous", seed=1, image_size=64)
    np.testing.assert_array_equal(np.stack([s.action for s in rec.steps]), np.stack([s.action for s in again.steps]))


@pytest.mark.parametrize("task", ["put_carrot_on_plate", "pick_item"])  # one family per robot
def test_a_wrist_camera_looks_down_at_the_table_under_the_gripper(task):
    """``wrist_camera=True``: one more frame, the policy camera's size, from the gripper; the policy camera's frame
    is the same as without it; a step moves the view with the arm. Fetch renders no stock camera of its own."""
    import sapien

    env = sim.make(task, variant="basic", seed=3, image_size=64, wrist_camera=True)
    plain = sim.make(task, variant="basic", seed=3, image_size=64)
    try:
        obs, _ = env.reset()
        ref, _ = plain.reset()
        assert set(obs) == {"image", "proprio", "instruction", "wrist_image"} and "wrist_image" not in ref
        assert env.observation_space["wrist_image"].shape == obs["wrist_image"].shape == (64, 64, 3)
        assert np.array_equal(obs["image"], ref["image"])
        assert list(env.unwrapped._sensors) == ["policy_camera", "wrist_camera"]
        camera = env.unwrapped._sensors["wrist_camera"].camera.global_pose
        view = sapien.Pose(p=camera.p[0].numpy(), q=camera.q[0].numpy()).to_transformation_matrix()[:3, 0]
        assert view[2] < -0.9  # SAPIEN cameras look along their x axis: here nearly straight down
        before, boxes = obs["wrist_image"], env.unwrapped.object_boxes(camera="wrist_camera")
        assert boxes and boxes != env.unwrapped.object_boxes()  # the objects, as the wrist sees them
        assert all(0 <= x0 < x1 <= 64 and 0 <= y0 < y1 <= 64 for x0, y0, x1, y1 in boxes.values())
        for _ in range(3):
            obs, *_ = env.step(np.array([0.5, 0.5, 0.0, 1.0], np.float32))
        assert np.abs(obs["wrist_image"].astype(int) - before).mean() > 1
        assert env.unwrapped.object_boxes(camera="wrist_camera") != boxes  # the view moved with the arm
        with pytest.raises(ValueError, match="wrist_camera=True"):
            plain.unwrapped.object_boxes(camera="wrist_camera")
    finally:
        env.close()
        plain.close()
