"""The shared robosuite environment of every memory task (docs/design.md, "Tasks").

A task is a small subclass of `MemoryTaskEnv` that declares its scene (blocks, mats, buttons, lamps), samples a
variant from the episode seed, runs a stage machine, checks success, names its memory variable, and scripts an
expert from privileged state. Everything else lives here, once:

- a Panda on a table, driven by robosuite's JOINT_POSITION controller with `input_type="absolute"`: the action
  is 7 absolute joint angles (rad) + 1 gripper command (-1 open, +1 closed), the paper's action space;
- two fixed cameras, "head" (above and behind the robot) and "front" (facing it); no wrist view by default,
  since the paper's audit shows the wrist camera leaks the answer;
- rendering only on demand (`render_frames()`), because the model sees one frame every `frame_stride` control
  steps and rendering dominates the cost (~6 ms per physics step vs ~110 ms with two cameras;
  docs/design.md, "Tasks");
  reflections and multisampling are switched off (2.8x cheaper renders, images otherwise alike);
- `hard_reset=False` (0.05 s resets instead of 1.8 s) and a per-episode numpy Generator seeded by the episode
  seed, so that a seed fixes the variant, the jitter and hence the whole demonstration;
- buttons as fixed caps whose press is the gripper entering the cap's press zone (rising edge, re-armed once the
  gripper leaves it); the cap lights up while pressed. The notes show a spring-loaded slide joint also works;
  the zone is simpler and exactly repeatable.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from dimwam import observation
from pipeline.errors import DimwamError


def _import_robosuite():
    """Import robosuite with our macros: upright images (docs/design.md, "Tasks") and a quiet console.

    robosuite reads overrides from an optional `robosuite.macros_private` module; providing one here sets the
    macros before robosuite reads them, and silences its start-up warnings about the missing file.
    """
    import sys
    import types

    if "robosuite" not in sys.modules:
        private = types.ModuleType("robosuite.macros_private")
        private.IMAGE_CONVENTION = "opencv"
        private.CONSOLE_LOGGING_LEVEL = "ERROR"
        sys.modules["robosuite.macros_private"] = private
    import robosuite
    from robosuite import macros

    macros.IMAGE_CONVENTION = "opencv"
    return robosuite


_rs = _import_robosuite()
from robosuite.controllers import load_composite_controller_config  # noqa: E402
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv  # noqa: E402
from robosuite.models.arenas import TableArena  # noqa: E402
from robosuite.models.objects import BoxObject, CompositeObject  # noqa: E402
from robosuite.models.tasks import ManipulationTask  # noqa: E402
from robosuite.utils.mjcf_utils import array_to_string, find_elements  # noqa: E402

TABLE_TOP_Z = 0.8  # robosuite's table_offset z: the table surface height (m)
JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
ACTION_LABELS = JOINT_NAMES + ("gripper",)
GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0


@dataclass(frozen=True)
class EnvConfig:
    """How the world is simulated and observed; stored in every dataset and checkpoint."""

    cameras: tuple[str, ...] = observation.CAMERAS  # defaults: dimwam/observation.py, the one source
    image_size: int = observation.IMAGE_SIZE
    frame_stride: int = observation.FRAME_STRIDE  # one rendered frame every 4 control steps = 4 actions
    control_freq: int = 20  # Hz, the paper's control rate
    kp: float = 150.0  # joint-position gain; 150 tracked scripted demos with 0.03-0.09 rad lag (notes)
    fast_render: bool = True  # no reflections / multisampling: ~2.8x cheaper renders (docs/design.md, "Tasks")

    def __post_init__(self):
        if not self.cameras:
            raise DimwamError("EnvConfig.cameras is empty: name at least one of head, front, wrist")
        unknown = set(self.cameras) - set(CAMERAS)
        if unknown:
            raise DimwamError(f"unknown camera(s) {sorted(unknown)}; valid: {', '.join(CAMERAS)}")
        if self.image_size < 16 or self.frame_stride < 1 or self.control_freq < 1:
            raise DimwamError("EnvConfig: image_size >= 16, frame_stride >= 1 and control_freq >= 1 are required")

    def to_dict(self) -> dict:
        return {"cameras": list(self.cameras), "image_size": self.image_size, "frame_stride": self.frame_stride,
                "control_freq": self.control_freq, "kp": self.kp, "fast_render": self.fast_render}

    @classmethod
    def from_dict(cls, d: dict) -> "EnvConfig":
        return cls(**{**d, "cameras": tuple(d["cameras"])})


def _look_at_quat(pos, target) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from `pos` at `target`, image up ≈ world +z."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    back = pos - target
    back /= np.linalg.norm(back)  # camera looks along its -z
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    rot = np.stack([right, up, back], axis=1)  # columns: camera x, y, z in world
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    return np.array([w, x, y, z])


# name -> (position, look-at target); "wrist" is robosuite's own eye-in-hand camera
CAMERAS = {
    "head": ((-0.12, 0.0, 1.78), (0.02, 0.0, 0.80)),
    "front": ((0.58, 0.0, 1.18), (-0.04, 0.0, 0.84)),
    "wrist": None,
}


@dataclass
class Fixture:
    """A static scene element: a mat, a button cap, a lamp or a screen (no joint; pose fixed at build)."""

    name: str
    pos: tuple[float, float]  # table-frame xy (m); z follows from the size: it rests on the table
    half: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    collide: bool = True
    z: float | None = None  # centre height above the table top, default: resting on it


@dataclass
class Block:
    """A free-jointed cube the robot manipulates, or a rigid union of boxes (e.g. swap_T's T-blocks)."""

    name: str
    half: float  # the cube's half-size; with `parts`, the half height (the body origin is then at mid height)
    rgba: tuple[float, float, float, float]
    parts: tuple = ()  # ((centre xyz, half-size xyz), ...) of boxes in the body frame, welded into one body
    densities: tuple = ()  # kg/m^3 per part (default 400 each): e.g. a weighted knob puts the centre of mass at
    # the grasp, which a body held elsewhere swings about in the fingers (cover_blocks)


@dataclass
class Outcome:
    """What a finished episode reports: the stage machine's verdict and the memory choice it made."""

    success: bool
    stages_done: int
    n_stages: int
    choice: int | None = None  # the memory-dependent choice the robot made, if the task has one
    extra: dict = field(default_factory=dict)  # task-specific details of the verdict, e.g. moved_early; stored
    # as `outcome_details` in the episode metadata (bag, store, rollouts.jsonl)


class MemoryTaskEnv(ManipulationEnv):
    """Base of every memory task. Subclasses fill in the class attributes and the hooks marked `task hook`."""

    # --- declared by each task -------------------------------------------------------------------------
    name: str = ""
    instruction: str = ""  # identical for every variant: it must not leak the answer
    tmc: str = "M(1)"  # temporal memory class of RMBench: M(1) few key events, M(n) accumulated history
    horizon_steps: int = 600  # step limit for rollouts
    stage_names: tuple[str, ...] = ()
    memory_variable: str = ""  # what must be remembered
    n_choices: int = 0  # size of the discrete memory variable (chance = 1 / n_choices), 0 if none
    # cameras that keep the evidence visible after its interval; declared, since metadata cannot show it.
    # The paper's audit (Table I) found the wrist view leaks the initial state through the arm's pose.
    leaking_cameras: dict = {"wrist": "pose-dependent leakage (paper Table I); not measured here"}
    # the expert marks a "decision" event where the memory-dependent choice begins, after the evidence has left
    # the local window: the audit's decision step and the default handover point of `dimwam replay --handover`
    has_decision: bool = True
    # a task whose evidence is still inside the local window at the decision, on purpose (press_twice: the paper's
    # ceiling-effect task): `dimwam audit` flags it and the contract tests check inside instead of outside
    evidence_in_window: bool = False

    def __init__(self, config: EnvConfig | None = None, seed: int = 0):
        self.config = config or EnvConfig()
        self.episode_seed = seed
        self.ep_rng = np.random.default_rng(seed)
        self.fixtures: dict[str, Fixture] = {}
        self.blocks: dict[str, Block] = {}
        self._objects: dict[str, BoxObject] = {}
        self._press_armed: dict[str, bool] = {}
        self.events: list[tuple[int, str]] = []
        ctrl = load_composite_controller_config(controller="BASIC", robot="Panda")
        arm = ctrl["body_parts"]["right"]
        for key in ("output_max", "output_min", "position_limits", "orientation_limits", "uncouple_pos_ori",
                    "input_ref_frame", "kp_limits", "damping_ratio_limits"):
            arm.pop(key, None)
        arm.update(type="JOINT_POSITION", input_type="absolute", kp=self.config.kp, damping_ratio=1.0,
                   impedance_mode="fixed", qpos_limits=None, interpolation=None, ramp_ratio=0.2)
        super().__init__(
            robots="Panda", controller_configs=ctrl, gripper_types="default", initialization_noise=None,
            use_camera_obs=False, has_renderer=False, has_offscreen_renderer=True, control_freq=self.config.control_freq,
            horizon=10**7, ignore_done=True, hard_reset=False, camera_names=list(self.config.cameras),
            camera_heights=self.config.image_size, camera_widths=self.config.image_size, lite_physics=True,
        )

    # --- task hooks ----------------------------------------------------------------------------------------
    def build_scene(self) -> None:
        """task hook: add fixtures and blocks with `add_fixture` / `add_block` (called once, at model load)."""
        raise NotImplementedError

    def sample_variant(self, rng: np.random.Generator) -> dict:
        """task hook: draw the variant (memory variable value, jitter) from the episode seed's generator."""
        raise NotImplementedError

    def place_variant(self) -> None:
        """task hook: put blocks and cues where `self.variant` says (called at every reset)."""
        raise NotImplementedError

    def update_stage(self) -> None:
        """task hook: advance `self.stage` from the current state and `self.events` (called every step)."""
        raise NotImplementedError

    def outcome(self) -> Outcome:
        """task hook: the stage machine's verdict so far."""
        raise NotImplementedError

    def evidence_end(self) -> int | None:
        """task hook: the control step at which the memory evidence ends (None while not yet known)."""
        raise NotImplementedError

    def memory_value(self):
        """The episode's value of the memory variable (a task whose variant names it otherwise overrides this)."""
        return self.variant[self.memory_variable]

    @classmethod
    def memory_values(cls) -> tuple:
        """Every value the memory variable can take (a task whose values are not 0 .. n_choices-1 overrides this)."""
        return tuple(range(cls.n_choices))

    @classmethod
    def value_for_seed(cls, seed: int):
        """The memory variable's value in the episode `seed` fixes, without building a simulator: the variant is
        drawn first from the seed's generator (`reset_episode`), and no task's `sample_variant` reads the scene."""
        task = object.__new__(cls)
        task.variant = task.sample_variant(np.random.default_rng(int(seed)))
        return task.memory_value()

    def min_gap_steps(self) -> int:
        """`min_gap_steps` for this task's category at this env's frame stride: the control steps the expert must
        leave between the end of the evidence and the decision so that the evidence is out of the model's window."""
        return min_gap_steps(frame_stride=self.config.frame_stride, tmc=self.tmc)

    def memory_info(self) -> dict:
        """Memory variable value, chance (1 / n_choices), evidence interval [0, end) and the step of the first
        "decision" event (None before it), for the episode metadata and `dimwam audit`."""
        decision = next((t for t, e in self.events if e == "decision"), None)
        return {"memory_variable": self.memory_variable, "value": self.memory_value(),
                "chance": 1.0 / self.n_choices, "evidence": [0, self.evidence_end()], "decision_step": decision}

    def expert(self):
        """task hook: a generator of (eef target xyz, yaw, gripper) per control step, from privileged state."""
        raise NotImplementedError

    # --- scene building -------------------------------------------------------------------------------
    def add_fixture(self, name, pos, half, rgba, collide=True, z=None) -> Fixture:
        self.fixtures[name] = Fixture(name, tuple(pos), tuple(half), tuple(rgba), collide, z)
        return self.fixtures[name]

    def add_block(self, name, half, rgba, parts=(), densities=()) -> Block:
        self.blocks[name] = Block(name, half, tuple(rgba), tuple(parts), tuple(densities))
        return self.blocks[name]

    def _load_model(self):
        super()._load_model()
        robot = self.robots[0]
        robot.robot_model.set_base_xpos(robot.robot_model.base_xpos_offset["table"](0.8))
        arena = TableArena(table_full_size=(0.8, 0.8, 0.05), table_friction=(1.0, 5e-3, 1e-4),
                           table_offset=(0, 0, TABLE_TOP_Z))
        arena.set_origin([0, 0, 0])
        for cam, spec in CAMERAS.items():
            if spec is not None:
                arena.set_camera(cam, spec[0], _look_at_quat(*spec), camera_attribs={"fovy": "50"})
        if not self.fixtures and not self.blocks:
            self.build_scene()
        objects = []
        for f in self.fixtures.values():
            obj = BoxObject(name=f.name, size=list(f.half), rgba=list(f.rgba), joints=None,
                            obj_type="all" if f.collide else "visual", duplicate_collision_geoms=False)
            z = TABLE_TOP_Z + (f.half[2] if f.z is None else f.z)
            obj.get_obj().set("pos", array_to_string([f.pos[0], f.pos[1], z]))
            self._objects[f.name] = obj
            objects.append(obj)
        for b in self.blocks.values():
            if b.parts:
                extent = np.max([np.abs(c) + h for c, h in b.parts], axis=0)  # bounding half-size about the origin
                obj = CompositeObject(name=b.name, total_size=extent.tolist(), geom_types=["box"] * len(b.parts),
                                      geom_locations=[list(c) for c, _ in b.parts],
                                      geom_sizes=[list(h) for _, h in b.parts], locations_relative_to_center=True,
                                      rgba=list(b.rgba), density=400, geom_frictions=[[1.5, 0.005, 1e-4]] * len(b.parts))
                for i, density in enumerate(b.densities):  # the collision geoms carry the mass
                    find_elements(obj.get_obj(), tags="geom", attribs={"name": f"{b.name}_g{i}"}).set("density", str(density))
            else:
                obj = BoxObject(name=b.name, size=[b.half] * 3, rgba=list(b.rgba), density=400, friction=[1.5, 0.005, 1e-4])
            self._objects[b.name] = obj
            objects.append(obj)
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot.robot_model], mujoco_objects=objects)
        if self.config.fast_render:
            root = self.model.root
            visual = root.find("visual")
            if visual is None:
                visual = root.makeelement("visual", {})
                root.append(visual)
            quality = visual.find("quality")
            if quality is None:
                quality = visual.makeelement("quality", {})
                visual.append(quality)
            quality.set("offsamples", "0")
            for mat in find_elements(root, tags="material", return_first=False) or []:
                mat.set("reflectance", "0")
            glob = visual.find("global")
            if glob is None:
                glob = visual.makeelement("global", {})
                visual.append(glob)
            glob.set("offwidth", str(max(self.config.image_size, 64)))
            glob.set("offheight", str(max(self.config.image_size, 64)))

    def _setup_references(self):
        super()._setup_references()
        m = self.sim.model
        self.body_id = {n: m.body_name2id(o.root_body) for n, o in self._objects.items()}
        self.geom_ids = {n: [m.geom_name2id(g) for g in o.visual_geoms + o.contact_geoms if g in m.geom_names]
                         for n, o in self._objects.items()}
        self.block_joint = {n: self._objects[n].joints[0] for n in self.blocks}
        self.eef_site = self.robots[0].eef_site_id["right"]

    def _setup_observables(self):
        return super()._setup_observables()  # proprioception only; object state is read directly (privileged)

    # --- episode life cycle -------------------------------------------------------------------------
    def reset_episode(self, seed: int) -> None:
        """Reset to the variant fixed by `seed` (deterministic: same seed, same episode)."""
        self.episode_seed = int(seed)
        self.ep_rng = np.random.default_rng(self.episode_seed)
        self.variant = self.sample_variant(self.ep_rng)
        self.step_count = 0
        self.stage = 0
        self.stage_steps: list[int] = []  # step at which each stage was completed
        self.events = []
        self._press_armed = {n: True for n in self.fixtures if n.startswith("button")}
        self.reset()
        self.place_variant()
        self.sim.forward()
        self._refresh_obs()

    def _refresh_obs(self):
        self._obs = self._get_observations(force_update=True)

    def step_action(self, action: np.ndarray) -> None:
        """One 20 Hz control step with an absolute joint action (8,); never clipped to action_spec (notes)."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (8,):
            raise DimwamError(f"action must have shape (8,) = 7 joints + gripper, got {action.shape}")
        self._obs, _, _, _ = self.step(action)
        self.step_count += 1
        self._detect_presses()
        self.on_step()
        self.update_stage()

    def on_step(self) -> None:
        """task hook (optional): per-step scene logic such as hiding a cue at a given step."""

    def advance_stage(self) -> None:
        """Mark the current stage complete now (for SSR and the evidence/decision bookkeeping)."""
        self.stage += 1
        self.stage_steps.append(self.step_count)

    # --- state access (privileged) -------------------------------------------------------------------------
    def proprio(self) -> dict[str, np.ndarray]:
        o = self._obs
        return {"joint_pos": o["robot0_joint_pos"].astype(np.float32), "joint_vel": o["robot0_joint_vel"].astype(np.float32),
                "gripper_qpos": o["robot0_gripper_qpos"].astype(np.float32), "eef_pos": o["robot0_eef_pos"].astype(np.float32),
                "eef_quat": o["robot0_eef_quat"].astype(np.float32)}

    def body_pos(self, name) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.body_id[name]])

    def body_quat_xyzw(self, name) -> np.ndarray:
        w, x, y, z = self.sim.data.body_xquat[self.body_id[name]]
        return np.array([x, y, z, w])

    def eef_pos(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.eef_site])

    def gripper_closed(self) -> bool:
        return float(np.mean(np.abs(self._obs["robot0_gripper_qpos"]))) < 0.035

    def set_block_pose(self, name, xy, yaw=0.0):
        half = self.blocks[name].half
        quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        self.sim.data.set_joint_qpos(self.block_joint[name], np.array([xy[0], xy[1], TABLE_TOP_Z + half + 1e-3, *quat]))

    def set_rgba(self, name, rgba):
        for g in self.geom_ids[name]:
            self.sim.model.geom_rgba[g] = rgba

    def move_fixture(self, name, xyz):
        """Move a joint-less body (e.g. raise a screen, hide a cue) by editing its model position; the fixture's
        table xy follows, so that `button_zone` and `block_over` see it where it now is."""
        self.sim.model.body_pos[self.body_id[name]] = xyz
        self.fixtures[name] = replace(self.fixtures[name], pos=(float(xyz[0]), float(xyz[1])))

    def block_over(self, block, fixture, tol=None) -> bool:
        """Whether `block` is over `fixture` (xy inside it, at any height, held or not)."""
        f = self.fixtures[fixture]
        tol = f.half[0] if tol is None else tol
        return bool(np.all(np.abs(self.body_pos(block)[:2] - np.array(f.pos)) < tol))

    def block_on(self, block, fixture, tol=None) -> bool:
        """Whether `block` rests on `fixture` (over it, low, and not held)."""
        low = self.body_pos(block)[2] < TABLE_TOP_Z + 2 * self.fixtures[fixture].half[2] + self.blocks[block].half * 1.6
        return self.block_over(block, fixture, tol) and bool(low) and not self.block_grasped(block)

    def block_grasped(self, block) -> bool:
        d = np.linalg.norm(self.eef_pos() - self.body_pos(block))
        return bool(d < self.blocks[block].half * 1.8 and self.gripper_closed())

    # --- buttons ------------------------------------------------------------------------------------
    def button_zone(self, name) -> tuple[np.ndarray, float]:
        f = self.fixtures[name]
        top = TABLE_TOP_Z + 2 * f.half[2]
        return np.array([f.pos[0], f.pos[1], top]), max(f.half[0], f.half[1])

    def _detect_presses(self):
        p = self.eef_pos()
        for name, armed in self._press_armed.items():
            centre, radius = self.button_zone(name)
            inside_xy = np.linalg.norm(p[:2] - centre[:2]) < radius
            if armed and inside_xy and p[2] < centre[2] + PRESS_DEPTH:
                self._press_armed[name] = False
                self.events.append((self.step_count, f"press:{name}"))
                self.set_rgba(name, np.minimum(np.array(self.fixtures[name].rgba) + [0.5, 0.5, 0.5, 0], 1.0))
            elif not armed and (p[2] > centre[2] + RELEASE_HEIGHT or not inside_xy):
                self._press_armed[name] = True
                self.set_rgba(name, self.fixtures[name].rgba)

    def pressed_now(self, name) -> bool:
        """Whether button `name` registered a press at this step (`update_stage` runs right after detection)."""
        return self.step_count in self.presses(name)

    def presses(self, name=None) -> list[int]:
        return [t for t, e in self.events if e.startswith("press:") and (name is None or e == f"press:{name}")]

    # --- observation ------------------------------------------------------------------------------------
    def render_frames(self) -> dict[str, np.ndarray]:
        """Render every configured camera now: {camera: (H, W, 3) uint8 RGB, upright}."""
        s = self.config.image_size
        out = {}
        for cam in self.config.cameras:
            name = "robot0_eye_in_hand" if cam == "wrist" else cam
            out[cam] = np.ascontiguousarray(self.sim.render(width=s, height=s, camera_name=name)[::-1])
        return out

    def tf_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """World poses (xyz, quat xyzw) of the gripper and every block, for the bag's /tf."""
        from robosuite.utils.transform_utils import mat2quat

        poses = {"eef": (self.eef_pos(), mat2quat(np.array(self.sim.data.site_xmat[self.eef_site]).reshape(3, 3)))}
        for b in self.blocks:
            poses[b] = (self.body_pos(b), self.body_quat_xyzw(b))
        return poses

    def reward(self, action=None):
        return float(self.outcome().success)

    def _check_success(self):
        return self.outcome().success


# press zone: the eef site is ~1 cm above the closed fingertips; entering 2.2 cm above the cap top is a press
PRESS_DEPTH = 0.022
RELEASE_HEIGHT = 0.05

DEFAULT_WINDOW = observation.WINDOW  # frames in the model's local window
GAP_MARGIN = 8  # steps beyond the window, so that jitter in stage timing never brings the evidence back
TMC_STRIDE = observation.TMC_STRIDE  # the paper's input-frame subsampling per task-memory category (Sec. IV)


def min_gap_steps(window: int = DEFAULT_WINDOW, frame_stride: int = observation.FRAME_STRIDE,
                  tmc: str = "M(1)") -> int:
    """Control steps that must separate the end of the evidence from the decision point: the local window as the
    model sees it (window frames, one every frame_stride x TMC_STRIDE[tmc] control steps) plus a margin. An M(n)
    task is trained at stride 2, so its window spans twice the control steps of an M(1) task's."""
    return window * frame_stride * TMC_STRIDE[tmc] + GAP_MARGIN
