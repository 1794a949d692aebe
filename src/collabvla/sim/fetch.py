"""The Fetch workspace shared by Collab-Sim's four Fetch families (paper Table 2, "Google Robot" tasks).

ManiSkill 3 ships Fetch (a mobile manipulator) in its wheel. Collab-Sim uses it as a fixed-base arm:

* **Action** (4-D, the same layout as Panda's ``pd_ee_delta_pos``): ``(dx, dy, dz, gripper)`` in [-1, 1]; the
  first three move the gripper by up to 0.1 m per control step in the robot-base frame (which is aligned
  with the world: the base never turns), the last sets the finger opening (-1 closed, +1 open, ManiSkill's
  ``PDJointPosMimicController`` mapping to [-0.01, 0.05] m per finger).
* **Gripper-down**: the arm controller (:class:`FixedOrientationEEPosController`) solves IK for the commanded
  position with the gripper's orientation held at its start (pointing straight down), so orientation does
  not drift over an episode; a top-down grasp is always available.
* **Still body**: torso, head and the mobile base's three virtual joints are held at their start positions
  by a zero-dimensional controller (:class:`HoldJointsController`), so the policy never drives them.

Geometry: with ManiSkill's ``TableSceneBuilder`` (table top at z = 0, its front edge at x = -0.72) Fetch's base
stands at x = -1.05. Within the joint limits (the shoulder-lift limit binds near the body) a gripper-down
pose reaches x in [-0.49, -0.31] up to 15 cm above the table and [-0.46, -0.34] at 25 cm (y within +-14 cm);
the workspace is centred at ``WORKSPACE_CENTRE`` and the policy camera looks at it from the robot's right,
high, so a 4 cm cube spans >= 8 px at 64x64 (docs/sim.md, "Fetch families").
"""

from __future__ import annotations

from copy import deepcopy
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import sapien
import torch
from gymnasium import spaces
from mani_skill.agents.controllers import PDEEPosController, PDEEPosControllerConfig, PDJointPosController
from mani_skill.agents.controllers.pd_joint_pos import PDJointPosControllerConfig
from mani_skill.agents.registration import register_agent
from mani_skill.agents.robots.fetch.fetch import FETCH_WHEELS_COLLISION_BIT, Fetch
from mani_skill.utils.structs import Pose

from collabvla.sim.catalogue import CATEGORIES, Category, SceneObject, object_name, register_category
from collabvla.sim.env import CollabSimEnv
from collabvla.sim.layout import sample_poses

ARM_HEAD_COLLISION_BIT = 29  # collision-group-2 bit shared by Fetch's shoulder and head links (see below)
FETCH_UID = "fetch_collab"  # the ManiSkill agent uid of the variant below
ROBOT = "fetch"  # how scripts and episode records name the robot
# Fetch's base pose that ManiSkill's TableSceneBuilder uses (in front of the table, facing +x).
BASE_POSE = (-1.05, 0.0, -0.9196429)
# Joint positions at the start of every episode (ManiSkill's active-joint order: base x, y, yaw, torso,
# head pan, shoulder pan, head tilt, shoulder lift, upper-arm roll, elbow, forearm roll, wrist flex, wrist roll,
# fingers): torso fully up, the gripper 0.2 m above the table at x = -0.40 pointing straight down
# (solved once with the arm's IK, see docs/sim.md).
START_QPOS = np.array([0.0, 0.0, 0.0, 0.386, 0.0, 0.0, 0.0, -1.0258, 0.0, 1.1759, 0.0, 1.4206, 0.0, 0.04, 0.04])
# Indices of the 7 arm joints and the 2 fingers in START_QPOS / the articulation's active joints.
ARM_AND_FINGER_JOINTS = [5, 7, 8, 9, 10, 11, 12, 13, 14]
# Where objects go (table frame, metres): a gripper-down grasp reaches all of it, the camera sees all of it.
WORKSPACE_CENTRE = (-0.40, 0.0)
WORKSPACE_HALF = (0.08, 0.12)
FETCH_REGION = (WORKSPACE_CENTRE[0] - WORKSPACE_HALF[0], WORKSPACE_CENTRE[0] + WORKSPACE_HALF[0],
                WORKSPACE_CENTRE[1] - WORKSPACE_HALF[1], WORKSPACE_CENTRE[1] + WORKSPACE_HALF[1])
# Highest the expert carries things (above the table); higher gets out of reach near x = -0.35.
CARRY_HEIGHT = 0.16


class HoldJointsController(PDJointPosController):
    """Holds its joints at the positions they have at reset, stiffly; takes no action (0-dim)."""

    def _initialize_action_space(self):
        self.single_action_space = spaces.Box(np.empty(0, np.float32), np.empty(0, np.float32), dtype=np.float32)

    def reset(self):
        super().reset()
        self.set_drive_targets(self._target_qpos)

    def set_action(self, action):
        pass

    def before_simulation_step(self):
        pass


@dataclass
class HoldJointsControllerConfig(PDJointPosControllerConfig):
    controller_cls = HoldJointsController


class FixedOrientationEEPosController(PDEEPosController):
    """ManiSkill's ee delta-position controller, but the target orientation stays the one at reset.

    The stock controller re-targets the current orientation every step, so it drifts with tracking error;
    here the IK target is (current position + delta, start orientation).
    """

    _hold_q: torch.Tensor | None = None

    def reset(self):
        super().reset()
        self._hold_q = self.ee_pose_at_base.q.clone()

    def compute_target_pose(self, prev_ee_pose_at_base: Pose, action):
        return Pose.create_from_pq(prev_ee_pose_at_base.p + action, self._hold_q)


@dataclass
class FixedOrientationEEPosControllerConfig(PDEEPosControllerConfig):
    controller_cls = FixedOrientationEEPosController


@register_agent()
class FetchCollab(Fetch):
    """Fetch with one control mode, ``pd_ee_delta_pos``: 4-D (ee delta xyz + gripper), body and base held."""

    uid = FETCH_UID

    @property
    def _controller_configs(self):
        stock = super()._controller_configs["pd_ee_delta_pos"]
        arm = stock["arm"]
        fixed_arm = FixedOrientationEEPosControllerConfig(
            joint_names=arm.joint_names, pos_lower=arm.pos_lower, pos_upper=arm.pos_upper,
            stiffness=arm.stiffness, damping=arm.damping, force_limit=arm.force_limit, ee_link=arm.ee_link,
            urdf_path=arm.urdf_path, root_link_name=arm.root_link_name)
        hold = HoldJointsControllerConfig(self.body_joint_names + self.base_joint_names, None, None,
                                          stiffness=1e5, damping=1e4, force_limit=1e5, normalize_action=False)
        return {"pd_ee_delta_pos": dict(arm=fixed_arm, gripper=deepcopy(stock["gripper"]), hold=hold)}

    @property
    def _sensor_configs(self):
        """None: the stock Fetch renders a head and a hand camera (128x128 each) at every step, which no Collab-Sim
        observation reads; dropping them makes a Fetch step about 3x faster on the CPU renderer (68 -> ~22 ms).
        The env's own cameras (``CollabSimEnv._default_sensor_configs``) are all the policy sees."""
        return []

    def _after_init(self):
        super()._after_init()
        # Reaching far and low raises the shoulder into the (still) head; let the two pass through each other
        # (links sharing a bit of collision group 2 do not collide).
        for name in ("shoulder_pan_link", "shoulder_lift_link", "upperarm_roll_link", "head_pan_link",
                     "head_tilt_link"):
            self.robot.links_map[name].set_collision_group_bit(group=2, bit_idx=ARM_HEAD_COLLISION_BIT, bit=1)


class FetchTableEnv(CollabSimEnv):
    """Base of the Fetch families: the Fetch agent above, its start pose, and a camera on the workspace."""

    SUPPORTED_ROBOTS: ClassVar[list[str]] = [FETCH_UID]
    robot_uid: ClassVar[str] = FETCH_UID
    agent_pose: ClassVar[tuple[float, float, float]] = BASE_POSE
    # policy camera: high on the robot's right, looking across the workspace (it sees a drawer's front and
    # how far it is out, which a camera facing the robot would not)
    camera_eye: ClassVar[tuple[float, float, float]] = (-0.54, -0.40, 0.55)
    camera_target: ClassVar[tuple[float, float, float]] = (-0.40, 0.0, 0.03)
    camera_fov: ClassVar[float] = np.deg2rad(36)
    tcp_rest_q: ClassVar[tuple[float, float, float, float]] = (0.70711, 0.0, 0.70711, 0.0)  # gripper_link, down

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        # Fetch's wheels must not touch the floor (as TableSceneBuilder does for the stock "fetch" uid).
        self.table_scene.ground.set_collision_group_bit(group=2, bit_idx=FETCH_WHEELS_COLLISION_BIT, bit=1)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        self.agent.reset(torch.tensor(START_QPOS[None], dtype=torch.float32))
        self.agent.robot.set_pose(sapien.Pose(p=list(BASE_POSE)))

    def proprio(self) -> np.ndarray:
        """The 7 arm joints, the 2 fingers, then the tool-centre-point position: 12 values, like Panda's.

        The base, torso and head joints are held still, so they carry no information and are left out.
        """
        qpos = self.agent.robot.get_qpos()[0, ARM_AND_FINGER_JOINTS].detach().cpu().numpy().astype(np.float32)
        return np.concatenate([qpos, self.tcp_position().astype(np.float32)])


# ---------------------------------------------------------------------------------------------- objects
# Everyday items of the Fetch ("Google Robot") tasks, from primitives; sized for Fetch's 10 cm gripper.
for _c in (
    Category("can", "disc", (0.022, 0.04), ("red", "green", "blue", "yellow", "orange", "white")),
    Category("sponge", "box", (0.035, 0.022, 0.015), ("yellow", "green", "pink", "blue", "orange")),
    Category("apple", "sphere", (0.024,), ("red", "green", "yellow")),
):
    register_category(_c)

FETCH_ITEMS = ("can", "block", "sponge", "apple")


def pick_distractors(rng: np.random.Generator, k: int, categories: tuple[str, ...],
                     taken: set[str]) -> list[tuple[str, str]]:
    """``k`` (category, colour) pairs from ``categories`` whose names are not in ``taken`` (which grows)."""
    out: list[tuple[str, str]] = []
    for _ in range(1000):
        if len(out) == k:
            return out
        cat = categories[int(rng.integers(len(categories)))]
        colours = CATEGORIES[cat].colours
        colour = colours[int(rng.integers(len(colours)))]
        if object_name(colour, cat) not in taken:
            taken.add(object_name(colour, cat))
            out.append((cat, colour))
    raise ValueError(f"cannot find {k} distinct distractors among {categories} besides {sorted(taken)}")


def layout_objects(rng: np.random.Generator, entries: list[tuple[str, str, str]], region=FETCH_REGION,
                   gap: float = 0.025) -> list[SceneObject]:
    """SceneObjects for (category, colour, role) entries at non-overlapping positions in the Fetch workspace."""
    poses = sample_poses(rng, [c for c, _, _ in entries], region=region, gap=gap)
    return [SceneObject(object_name(colour, cat), cat, colour, (x, y), yaw, role)
            for (cat, colour, role), (x, y, yaw) in zip(entries, poses, strict=True)]
