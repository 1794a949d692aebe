"""The Collab-Sim environment base class and the gymnasium wrapper the policy sees (paper Sec. 4).

``CollabSimEnv`` is a ManiSkill3 ``BaseEnv`` for one task family. A family subclasses it (one module in
``collabvla.sim.tasks``) and writes ``sample_script`` — the hidden script of an episode drawn from its seed
— and, where the generic relations are not enough, ``subgoal_done``. The base does the rest:

* physics on the CPU (``physx_cpu``), 100 Hz simulation, 10 Hz control;
* the table scene (ManiSkill's ``TableSceneBuilder``, shipped in the wheel), the robot, and the script's
  objects built from primitives, rebuilt every reset (episodes differ in their objects);
* one policy camera (``policy_camera``) with square RGB frames of ``image_size`` pixels, framed so a 4 cm
  object spans >= 8 px at 64x64;
* progress from simulator state: subgoals are checked in order and latched once done; ``success`` when all
  are done and the persistent ones still hold; ``subgoal_fraction`` is Table 2's LEN.

``CollabSimWrapper`` turns it into what the policy gets: ``{"image", "proprio", "instruction"}`` numpy
observations, ``info`` with only ``success``, ``subgoal_fraction``, ``subgoals_done`` and ``elapsed_steps``,
and truncation at the script's step budget. The hidden script is reachable only through
``env.unwrapped.hidden_script`` (the simulated human and the evaluator use it), never through obs or info.

Seeding: ``make(..., seed=s)`` makes the first ``reset()`` play episode seed ``s``, the next ``s + 1``, and so
on; ``reset(seed=k)`` plays ``k`` (then ``k + 1``...). The same seed always gives the same episode.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.types import SimConfig

from collabvla.sim.catalogue import CATEGORIES
from collabvla.sim.primitives import build_scene_object
from collabvla.sim.scripts import HiddenScript, Subgoal, with_place_hint
from collabvla.sim.variants import resolve_variant
from collabvla.sim.vulkan import default_render_backend

POLICY_CAMERA = "policy_camera"
WRIST_CAMERA = "wrist_camera"
HAND_RADIUS = 0.04  # metres from the tool centre point within which a carried item counts as in the hand
LIFT_CLEARANCE = 0.01  # metres above the table an item's bottom must be to count as carried
_TEXT_CHARSET = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ,.;:'?!-()")


def _np(x) -> np.ndarray:
    """A ManiSkill batched tensor (batch of one) as a numpy array without the batch axis."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim > 0 and x.shape[0] == 1 else x


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


class CollabSimEnv(BaseEnv):
    """Base of every Collab-Sim task family (see the module docstring). Subclasses set the class variables
    and implement :meth:`sample_script`."""

    SUPPORTED_ROBOTS: ClassVar[list[str]] = ["panda", "fetch"]
    task_name: ClassVar[str] = ""
    robot_uid: ClassVar[str] = "panda"
    control_mode_default: ClassVar[str] = "pd_ee_delta_pos"
    agent_pose: ClassVar[tuple[float, float, float]] = (-0.615, 0.0, 0.0)
    # policy camera: in front of the table looking back at the robot, a narrow field of view on the workspace
    camera_eye: ClassVar[tuple[float, float, float]] = (0.25, 0.0, 0.40)
    camera_target: ClassVar[tuple[float, float, float]] = (-0.03, 0.0, 0.0)
    camera_fov: ClassVar[float] = np.deg2rad(36)
    # wrist camera (``wrist_camera=True``): mounted on the tool centre point, placed and aimed in world axes while
    # the gripper points down (as both robots' controllers keep it): behind and above the fingers, looking down
    # past them at the table under the gripper
    wrist_camera_eye: ClassVar[tuple[float, float, float]] = (-0.06, 0.0, 0.10)
    wrist_camera_target: ClassVar[tuple[float, float, float]] = (0.0, 0.0, -0.06)
    wrist_camera_fov: ClassVar[float] = np.deg2rad(70)
    tcp_rest_q: ClassVar[tuple[float, float, float, float]] = (0.0, 1.0, 0.0, 0.0)  # tcp orientation, gripper down
    # generic relation thresholds (metres)
    near_distance: ClassVar[float] = 0.10
    lift_height: ClassVar[float] = 0.05
    settle_speed: ClassVar[float] = 0.05  # an object counts as placed once slower than this (m/s)

    def __init__(self, *args, variant: str = "basic", image_size: int = 64, first_seed: int | None = None,
                 wrist_camera: bool = False, **kwargs):
        self.variant = variant
        self.image_size = int(image_size)
        self.wrist_camera = bool(wrist_camera)
        self._script: HiddenScript | None = None
        self.actors: dict[str, Any] = {}
        self._done_count = 0
        kwargs.setdefault("robot_uids", self.robot_uid)
        kwargs.setdefault("control_mode", self.control_mode_default)
        kwargs.setdefault("sim_backend", "physx_cpu")
        kwargs.setdefault("render_backend", default_render_backend())
        kwargs.setdefault("obs_mode", "rgb")
        kwargs.setdefault("reconfiguration_freq", 1)
        super().__init__(*args, **kwargs)
        # ManiSkill's constructor played one episode (seed 2022) to size the spaces; start the sequence here.
        self._next_seed = int(first_seed) if first_seed is not None else int(np.random.SeedSequence().entropy % 2**31)

    # ----------------------------------------------------------------- what a family writes
    @classmethod
    def sample_script(cls, variant: str, seed: int) -> HiddenScript:
        """The hidden script of the episode ``seed`` of concrete variant ``variant`` (not "mix")."""
        raise NotImplementedError(f"{cls.__name__} must implement sample_script(variant, seed)")

    # ----------------------------------------------------------------- the script
    @property
    def hidden_script(self) -> HiddenScript:
        """The current episode's hidden script, for the simulated human and the evaluator only."""
        if self._script is None:
            raise RuntimeError("no episode yet: call reset() first")
        return self._script

    @property
    def instruction(self) -> str:
        return self.hidden_script.instruction

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is None:
            seed = getattr(self, "_next_seed", 2022)
        if isinstance(seed, (list, tuple)):  # ManiSkill's constructor passes [2022]
            if len(seed) != 1:
                raise ValueError("Collab-Sim runs one environment per process: pass one int seed")
            seed = seed[0]
        seed = int(seed)
        self._next_seed = seed + 1
        # the human names the meant object and says where it stands (scripts.with_place_hint)
        self._script = with_place_hint(self.sample_script(resolve_variant(self.variant, seed), seed))
        options = dict(options or {})
        options["reconfigure"] = True  # episodes differ in their objects, so the scene is rebuilt
        return super().reset(seed=seed, options=options)

    # ----------------------------------------------------------------- ManiSkill hooks
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=10)

    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=list(self.camera_eye), target=list(self.camera_target))
        s = self.image_size
        cameras = [CameraConfig(POLICY_CAMERA, pose, s, s, self.camera_fov, 0.01, 5.0)]
        if self.wrist_camera:
            cameras.append(CameraConfig(WRIST_CAMERA, self.wrist_camera_mount(), s, s, self.wrist_camera_fov,
                                        0.01, 5.0, mount=self.agent.tcp))
        return cameras

    def wrist_camera_mount(self) -> sapien.Pose:
        """The wrist camera's pose in the tool-centre-point frame: ``wrist_camera_eye`` looking at
        ``wrist_camera_target`` (offsets from the tcp in world axes, image top towards +x), turned into the tcp's
        frame at its rest orientation ``tcp_rest_q``."""
        world = sapien_utils.look_at(eye=list(self.wrist_camera_eye), target=list(self.wrist_camera_target),
                                     up=[1.0, 0.0, 0.0])
        return sapien.Pose(q=list(self.tcp_rest_q)).inv() * world.sp

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.45, 0.45, 0.55], target=[-0.1, 0.0, 0.05])
        return CameraConfig("render_camera", pose, 256, 256, 1.0, 0.01, 5.0)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=list(self.agent_pose)))

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=0.02)
        self.table_scene.build()
        self.actors = {}
        for obj in self.hidden_script.objects:
            self.actors[obj.name] = build_scene_object(self.scene, obj)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        self.table_scene.initialize(env_idx)
        self._done_count = 0

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.agent.tcp_pose.raw_pose)

    def compute_dense_reward(self, obs, action, info):
        return info["subgoal_fraction"]

    def compute_normalized_dense_reward(self, obs, action, info):
        return info["subgoal_fraction"]

    def evaluate(self) -> dict[str, torch.Tensor]:
        """Progress from simulator state: subgoals in order, each latched once done (Table 2's LEN)."""
        subgoals = self.hidden_script.subgoals
        while self._done_count < len(subgoals) and self.subgoal_done(subgoals[self._done_count]):
            self._done_count += 1
        all_done = self._done_count == len(subgoals)
        success = all_done and all(self.subgoal_done(sg) for sg in subgoals if sg.persistent)
        return {
            "success": torch.tensor([success], dtype=torch.bool),
            "subgoal_fraction": torch.tensor([self._done_count / len(subgoals)], dtype=torch.float32),
            "subgoals_done": torch.tensor([self._done_count], dtype=torch.int32),
        }

    # ----------------------------------------------------------------- simulator state, for experts and checks
    def object_position(self, name: str) -> np.ndarray:
        return _np(self.actors[name].pose.p).astype(np.float64)

    def object_quat(self, name: str) -> np.ndarray:
        return _np(self.actors[name].pose.q).astype(np.float64)

    def object_speed(self, name: str) -> float:
        actor = self.actors[name]
        if not hasattr(actor, "linear_velocity"):
            return 0.0
        return float(np.linalg.norm(_np(actor.linear_velocity)))

    def half_extents(self, name: str) -> np.ndarray:
        return np.array(CATEGORIES[self.hidden_script.object(name).category].half_extents)

    def object_top_z(self, name: str) -> float:
        return float(self.object_position(name)[2] + self.half_extents(name)[2])

    def tcp_position(self) -> np.ndarray:
        return _np(self.agent.tcp_pose.p).astype(np.float64)

    def is_grasping(self, name: str) -> bool:
        return bool(_np(self.agent.is_grasping(self.actors[name])))

    def object_in_hand(self, name: str) -> bool:
        """Whether ``name``'s centre is within ``HAND_RADIUS`` of the tool centre point (an expert that carries
        it notices a drop when it is not: ``ScriptedExpert.watch_drops``)."""
        return float(np.linalg.norm(self.object_position(name) - self.tcp_position())) < HAND_RADIUS

    def carried_object(self) -> str | None:
        """The item the gripper holds off the table (grasped, and its bottom ``LIFT_CLEARANCE`` above the table),
        or None: what the evaluator's injected faults wait for (``collabvla eval --fault``)."""
        for obj in self.hidden_script.objects:
            if CATEGORIES[obj.category].receptacle or obj.name not in self.actors:
                continue
            lifted = self.object_position(obj.name)[2] - self.half_extents(obj.name)[2] > LIFT_CLEARANCE
            if lifted and self.is_grasping(obj.name):
                return obj.name
        return None

    def proprio(self) -> np.ndarray:
        """The robot state the policy gets: joint positions then the tool-centre-point position."""
        qpos = _np(self.agent.robot.get_qpos()).astype(np.float32)
        return np.concatenate([qpos, self.tcp_position().astype(np.float32)])

    def _in_footprint(self, name: str, target: str, margin: float) -> bool:
        """Whether ``name``'s centre lies over ``target``'s footprint, shrunk by ``margin`` (target's own frame)."""
        rel = self.object_position(name) - self.object_position(target)
        local = quat_to_matrix(self.object_quat(target)).T @ rel
        hx, hy, _ = self.half_extents(target)
        spec = CATEGORIES[self.hidden_script.object(target).category]
        if spec.shape == "disc":
            return float(np.hypot(local[0], local[1])) <= hx - margin
        return abs(local[0]) <= hx - margin and abs(local[1]) <= hy - margin

    def _released(self, name: str) -> bool:
        return not self.is_grasping(name) and self.object_speed(name) < self.settle_speed

    def subgoal_done(self, sg: Subgoal) -> bool:
        """Whether ``sg`` holds now. Generic relations; a family overrides for its own (e.g. a drawer's)."""
        if sg.relation == "lifted":
            bottom = self.object_position(sg.object)[2] - self.half_extents(sg.object)[2]
            return bottom > self.lift_height
        if sg.relation == "near":
            d = self.object_position(sg.object)[:2] - self.object_position(sg.target)[:2]
            return float(np.linalg.norm(d)) < self.near_distance and self._released(sg.object)
        if sg.relation == "on":
            bottom = self.object_position(sg.object)[2] - self.half_extents(sg.object)[2]
            top = self.object_top_z(sg.target)
            return (self._in_footprint(sg.object, sg.target, margin=0.005) and top - 0.01 < bottom < top + 0.02
                    and self._released(sg.object))
        if sg.relation == "in":
            spec = CATEGORIES[self.hidden_script.object(sg.target).category]
            wall = spec.dims[3] if spec.shape == "basket" else 0.0
            inside = self._in_footprint(sg.object, sg.target, margin=wall)
            bottom = self.object_position(sg.object)[2] - self.half_extents(sg.object)[2]
            below_rim = bottom < self.object_top_z(sg.target)  # items may pile up inside
            return inside and below_rim and self._released(sg.object)
        raise NotImplementedError(f"{type(self).__name__} does not implement relation {sg.relation!r}")

    # ----------------------------------------------------------------- camera geometry
    def camera_matrices(self, camera: str = POLICY_CAMERA) -> tuple[np.ndarray, np.ndarray]:
        """(intrinsic 3x3, extrinsic 3x4 world->camera, OpenCV convention) of ``camera``: the policy camera, or
        ``WRIST_CAMERA`` (made with ``wrist_camera=True``; it moves with the tool, so its extrinsic is this step's)."""
        if camera not in self._sensors:
            raise ValueError(f"camera {camera!r}: this env has {sorted(self._sensors)} (a wrist camera needs "
                             "sim.make(..., wrist_camera=True))")
        params = self._sensors[camera].get_params()
        return _np(params["intrinsic_cv"]).astype(np.float64), _np(params["extrinsic_cv"]).astype(np.float64)

    def object_boxes(self, names: list[str] | None = None,
                     camera: str = POLICY_CAMERA) -> dict[str, tuple[int, int, int, int]]:
        """Pixel boxes (x0, y0, x1, y1), inclusive-exclusive, of objects in ``camera``'s image (the policy
        camera's by default, or the wrist camera's: ``WRIST_CAMERA``).

        The box of an object's bounding-box corners projected through the camera, clipped to the image. Objects
        entirely out of view, or with a corner behind the camera, are left out.
        """
        K, E = self.camera_matrices(camera)
        s = self.image_size
        boxes: dict[str, tuple[int, int, int, int]] = {}
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        for name in names if names is not None else list(self.actors):
            if name not in self.actors:
                continue
            corners = signs * self.half_extents(name)
            world = corners @ quat_to_matrix(self.object_quat(name)).T + self.object_position(name)
            cam = world @ E[:, :3].T + E[:, 3]
            if np.any(cam[:, 2] <= 1e-3):
                continue
            uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
            x0, y0 = np.floor(uv.min(axis=0)).astype(int)
            x1, y1 = np.ceil(uv.max(axis=0)).astype(int)
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, s), min(y1, s)
            if x1 > x0 and y1 > y0:
                boxes[name] = (int(x0), int(y0), int(x1), int(y1))
        return boxes


class CollabSimWrapper(gym.Wrapper):
    """What the policy sees of a :class:`CollabSimEnv`: RGB image, proprio, instruction; nothing hidden.

    ``observation``: ``{"image": (S, S, 3) uint8, "proprio": (P,) float32, "instruction": str}``;
    ``info``: ``success`` (bool), ``subgoal_fraction`` (float), ``subgoals_done`` (int), ``elapsed_steps`` (int).
    ``truncated`` once ``elapsed_steps`` reaches the script's ``max_steps`` (plus ``reset(options={"extra_steps":
    n})``'s ``n`` for that episode: the re-grasps of an injected fault, ``collabvla.sim.faults.extra_steps``);
    ``terminated`` on success.
    """

    INFO_KEYS = ("success", "subgoal_fraction", "subgoals_done")

    def __init__(self, env: CollabSimEnv):
        super().__init__(env)
        base = env.unwrapped
        s = base.image_size
        proprio_dim = int(base.proprio().shape[0])
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (s, s, 3), np.uint8),
            **({"wrist_image": gym.spaces.Box(0, 255, (s, s, 3), np.uint8)} if base.wrist_camera else {}),
            "proprio": gym.spaces.Box(-np.inf, np.inf, (proprio_dim,), np.float32),
            "instruction": gym.spaces.Text(max_length=1000, min_length=0, charset=_TEXT_CHARSET),
        })
        low, high = env.action_space.low, env.action_space.high
        self.action_space = gym.spaces.Box(np.asarray(low, np.float32).reshape(-1),
                                           np.asarray(high, np.float32).reshape(-1), dtype=np.float32)
        self._elapsed = 0
        self._extra_steps = 0

    def _obs(self, raw: dict) -> dict[str, Any]:
        base = self.env.unwrapped
        image = _np(raw["sensor_data"][POLICY_CAMERA]["rgb"]).astype(np.uint8)
        obs = {"image": image, "proprio": base.proprio(), "instruction": base.instruction}
        if base.wrist_camera:
            obs["wrist_image"] = _np(raw["sensor_data"][WRIST_CAMERA]["rgb"]).astype(np.uint8)
        return obs

    def _info(self, raw: dict) -> dict[str, Any]:
        return {
            "success": bool(_np(raw["success"])),
            "subgoal_fraction": float(_np(raw["subgoal_fraction"])),
            "subgoals_done": int(_np(raw["subgoals_done"])),
            "elapsed_steps": self._elapsed,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        extra = int(options.pop("extra_steps", 0))
        if extra < 0:
            raise ValueError(f"options['extra_steps']: expected an integer >= 0, got {extra}")
        raw_obs, raw_info = self.env.reset(seed=seed, options=options or None)
        self._elapsed, self._extra_steps = 0, extra
        return self._obs(raw_obs), self._info(raw_info)

    def step(self, action):
        action = np.asarray(action, dtype=np.float32).reshape(self.action_space.shape)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        raw_obs, _, _, _, raw_info = self.env.step(action)
        self._elapsed += 1
        info = self._info(raw_info)
        truncated = self._elapsed >= self.env.unwrapped.hidden_script.max_steps + self._extra_steps
        reward = info["subgoal_fraction"]
        return self._obs(raw_obs), reward, info["success"], truncated, info
