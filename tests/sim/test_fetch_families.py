"""Fast tests of the four Fetch families of Collab-Sim: pick_item, move_near, open_close_drawer,
stack_item.

Scripts are checked without the simulator; one env per family is shared through a module-scoped fixture
(creating one takes seconds).
"""

from __future__ import annotations

import numpy as np
import pytest

import collabvla.sim as sim
from collabvla.sim.catalogue import CATEGORIES
from collabvla.sim.human import SimulatedHuman
from collabvla.sim.names import FETCH_TASKS
from collabvla.sim.scripts import HiddenScript
from tests.sim.contract import check_builds_renders_and_hides_the_script, check_seeding_is_deterministic


def _env_class(task: str):
    from collabvla.sim.tasks import family_module

    return family_module(task).ENV


# ------------------------------------------------------------------ scripts (no simulator)
@pytest.mark.parametrize("task", FETCH_TASKS)
@pytest.mark.parametrize("variant", sim.VARIANTS)
def test_scripts_deterministic_and_well_formed(task, variant):
    cls = _env_class(task)
    a, b, c = cls.sample_script(variant, 5), cls.sample_script(variant, 5), cls.sample_script(variant, 6)
    assert a.to_dict() == b.to_dict() and a.to_dict() != c.to_dict()
    assert HiddenScript.from_json(a.to_json()).to_dict() == a.to_dict()
    assert a.task == task and a.variant == variant and a.robot == "fetch"
    for o in a.objects:  # every object has a name, a colour and a category the scripts speak of
        assert o.name == f"{o.colour} {o.category}" and o.category in CATEGORIES
    n = len(a.subgoals)
    assert n in (2, 3) if variant == "long_horizon" else n == 1
    assert a.subgoals[-1].persistent
    if variant == "ambiguous":
        amb = a.ambiguity
        assert amb is not None and len(amb.candidates) >= 2 and amb.answer_object in amb.candidates
        assert not any(name in a.instruction for name in amb.candidates), a.instruction
        assert SimulatedHuman(a).answer(amb.question) == amb.answer
    else:
        assert a.ambiguity is None
    if variant == "clutter":
        assert sum(o.role == "distractor" for o in a.objects) >= 2


@pytest.mark.parametrize("task", ("pick_item", "move_near", "stack_item"))
def test_tabletop_layouts_do_not_overlap_and_stay_in_reach(task):
    from collabvla.sim.fetch import FETCH_REGION

    x0, x1, y0, y1 = FETCH_REGION
    cls = _env_class(task)
    for seed in range(15):
        objs = cls.sample_script("clutter", seed).objects
        for i, a in enumerate(objs):
            assert x0 <= a.xy[0] <= x1 and y0 <= a.xy[1] <= y1, (seed, a.name, a.xy)
            for b in objs[i + 1 :]:
                fa, fb = CATEGORIES[a.category].footprint(a.yaw), CATEGORIES[b.category].footprint(b.yaw)
                assert abs(a.xy[0] - b.xy[0]) >= fa[0] + fb[0] or abs(a.xy[1] - b.xy[1]) >= fa[1] + fb[1]


def test_move_near_items_start_away_from_their_anchor():
    from collabvla.sim.tasks.move_near import MIN_START_DISTANCE

    cls = _env_class("move_near")
    for variant in ("basic", "long_horizon"):
        for seed in range(10):
            s = cls.sample_script(variant, seed)
            for sg in s.subgoals:
                d = np.subtract(s.object(sg.object).xy, s.object(sg.target).xy)
                assert np.linalg.norm(d) >= MIN_START_DISTANCE


def test_drawer_long_horizon_toggles_and_persistence():
    cls = _env_class("open_close_drawer")
    for seed in range(20):
        s = cls.sample_script("long_horizon", seed)
        state = {o.name: o.extra["start_open"] > 0 for o in s.objects if o.category == "drawer"}
        for k, sg in enumerate(s.subgoals):
            assert sg.relation == ("closed" if state[sg.object] else "open")  # each subgoal changes something
            state[sg.object] = not state[sg.object]
            assert sg.persistent == (sg.object not in [g.object for g in s.subgoals[k + 1 :]])


# ------------------------------------------------------------------ the simulator
@pytest.fixture(scope="module")
def envs():
    import torch

    torch.set_num_threads(1)
    made = {task: sim.make(task, variant="mix", seed=0, image_size=64) for task in FETCH_TASKS}
    yield made
    for env in made.values():
        env.close()


@pytest.mark.parametrize("task", FETCH_TASKS)
def test_family_builds_renders_and_hides_the_script(envs, task):
    check_builds_renders_and_hides_the_script(envs[task])


def test_seeding_is_deterministic(envs):
    env = envs["pick_item"]
    check_seeding_is_deterministic(env)


def test_base_and_torso_stay_still_while_the_arm_moves(envs):
    from collabvla.sim.fetch import START_QPOS

    env = envs["pick_item"]
    env.reset(seed=1)
    base = env.unwrapped
    tcp0 = base.tcp_position()
    for _ in range(4):
        env.step(np.array([0.2, 0.2, -0.2, 1.0], np.float32))
    qpos = base.agent.robot.get_qpos()[0].numpy()
    held = [0, 1, 2, 3, 4, 6]  # base x, y, yaw, torso, head pan, head tilt
    np.testing.assert_allclose(qpos[held], START_QPOS[held], atol=5e-3)
    moved = base.tcp_position() - tcp0
    assert moved[0] > 0.04 and moved[1] > 0.04 and moved[2] < -0.04, moved  # the arm follows the action


def test_a_4cm_block_spans_8px(envs):
    env = envs["stack_item"]
    env.reset(seed=0)
    boxes = env.unwrapped.object_boxes()
    widths = [x1 - x0 for name, (x0, _, x1, _) in boxes.items() if name.endswith("block")]
    assert widths and min(widths) >= 8, boxes


def test_drawer_state_and_progress(envs):
    env = envs["open_close_drawer"]
    env.reset(seed=0)
    base = env.unwrapped
    script = base.hidden_script
    for o in script.objects:
        if o.category == "drawer":
            assert base.drawer_opening(o.name) == pytest.approx(o.extra["start_open"], abs=1e-3)
    sg = script.subgoals[0]
    assert not base.subgoal_done(sg)  # the episode's first toggle is not done at the start


def test_run_expert_asks_then_acts():
    from collabvla.sim.experts import run_expert

    rec = run_expert("pick_item", "ambiguous", seed=2, image_size=64, reuse_env=False)
    asks = [s for s in rec.steps if s.ask]
    assert len(asks) == 1 and rec.steps[0].ask
    assert asks[0].answer == rec.script["ambiguity"]["answer"] and asks[0].question.startswith("Which")
    assert rec.success and rec.subgoal_fraction == 1.0 and rec.robot == "fetch"
    assert all(s.action.shape == (4,) and np.all(np.abs(s.action) <= 1) for s in rec.steps)
    assert all(s.plan for s in rec.steps)
