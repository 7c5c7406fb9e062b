"""One episode in a task env, driven by the scripted expert or by a policy, recorded into a ROS 2 bag and into
the arrays the zarr store holds. Collection and closed-loop evaluation share this loop, so a rollout is
observed exactly as a demonstration was: same cameras, same frame stride, same controller
(docs/design.md, "Evaluation").

Time bases: step t is the observation *before* action t; frame k is rendered at step k * frame_stride.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from pipeline.bag import ACTION_TOPIC, EVENT_TOPIC, STAGE_INDEX_TOPIC, STAGE_TOPIC, BagWriter
from pipeline.tasks.base import ACTION_LABELS, JOINT_NAMES, MemoryTaskEnv
from pipeline.tasks.expert import JointExpert

STEP_KEYS = ("joint_pos", "joint_vel", "gripper_qpos", "eef_pos", "eef_quat", "action", "stage")
FINGER_NAMES = ("panda_finger_joint1", "panda_finger_joint2")


class Driver(Protocol):
    """Chooses the action at each control step. `frames` is given on rendered steps only."""

    def start(self, env: MemoryTaskEnv) -> None: ...

    def act(self, t: int, proprio: dict, frames: dict | None, bag: BagWriter | None) -> np.ndarray | None:
        """The (8,) absolute joint action, or None when the driver is done."""


class ExpertDriver:
    """The task's scripted expert (privileged state + differential IK)."""

    def start(self, env):
        self.it = JointExpert(env)

    def act(self, t, proprio, frames, bag):
        return next(self.it, None)


class ReplayDriver:
    """Open-loop replay of a recorded action sequence (used to check that demonstrations are reproducible)."""

    def __init__(self, actions: np.ndarray):
        self.actions = np.asarray(actions)

    def start(self, env):
        pass

    def act(self, t, proprio, frames, bag):
        return self.actions[t] if t < len(self.actions) else None


@dataclass
class EpisodeRecord:
    steps: dict[str, np.ndarray]
    frames: dict[str, np.ndarray]
    info: dict
    bag: str | None = None
    extra: dict = field(default_factory=dict)


def stamp_ns(t: int, control_freq: int) -> int:
    return int(round(t * 1e9 / control_freq)) + 1  # +1 ns: some tools treat a zero stamp as unset


def run_episode(env: MemoryTaskEnv, seed: int, driver: Driver, bag_path: str | Path | None = None,
                max_steps: int | None = None, stop_on_success: bool = False, render: bool = True,
                bag_meta: dict | None = None) -> EpisodeRecord:
    """Run one episode from `seed` and record it. The bag (if any) only appears once complete."""
    cfg = env.config
    max_steps = env.horizon_steps if max_steps is None else max_steps
    env.reset_episode(seed)
    driver.start(env)
    meta = {"task": env.name, "seed": int(seed), "instruction": env.instruction, "tmc": env.tmc,
            "env_config": cfg.to_dict(), **(bag_meta or {})}
    writer = BagWriter(bag_path, meta).open() if bag_path is not None else None
    rows: dict[str, list] = {k: [] for k in STEP_KEYS}
    frames: dict[str, list] = {f"image_{c}": [] for c in cfg.cameras}
    frame_step: list[int] = []
    try:
        t, last_stage = 0, -1
        while t < max_steps:
            p = env.proprio()
            shot = env.render_frames() if render and t % cfg.frame_stride == 0 else None
            n_events = len(env.events)  # events of this step, the driver's included (the expert's "decision")
            action = driver.act(t, p, shot, writer)
            if action is None:
                break
            ts = stamp_ns(t, cfg.control_freq)
            if shot is not None:
                frame_step.append(t)
                for cam, img in shot.items():
                    frames[f"image_{cam}"].append(img)
            for k, v in p.items():
                rows[k].append(v)
            rows["action"].append(np.asarray(action, np.float32))
            rows["stage"].append(env.stage)
            if writer is not None:
                _log_step(writer, env, ts, p, shot, action, last_stage)
            last_stage = env.stage
            env.step_action(action)
            t += 1
            if writer is not None:
                for when, what in env.events[n_events:]:
                    writer.write_string(EVENT_TOPIC, stamp_ns(when, cfg.control_freq), what)
            if stop_on_success and env.outcome().success:
                break
        finish = getattr(driver, "finish", None)
        if finish is not None:
            finish(writer, stamp_ns(t, cfg.control_freq))
        out = env.outcome()
        info = {"task": env.name, "seed": int(seed), "instruction": env.instruction, "tmc": env.tmc,
                "success": bool(out.success), "stages_done": out.stages_done, "n_stages": out.n_stages,
                "choice": out.choice, "outcome_details": dict(out.extra), "n_steps": t, "n_frames": len(frame_step),
                "stage_names": list(env.stage_names), "stage_steps": list(getattr(env, "stage_steps", [])),
                "events": [[int(w), e] for w, e in env.events], "variant": env.variant, **env.memory_info()}
        info["n_choices"] = env.n_choices
        if writer is not None:
            writer.write_string(STAGE_TOPIC, stamp_ns(t, cfg.control_freq), f"end:{'success' if out.success else 'failure'}")
            writer.update_metadata(**info)
            bag = str(writer.close())
            writer = None
        else:
            bag = None
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    steps = {k: np.asarray(v) for k, v in rows.items()}
    steps["stage"] = steps["stage"].astype(np.int16)
    fr = {k: np.asarray(v, np.uint8).reshape(-1, cfg.image_size, cfg.image_size, 3) for k, v in frames.items()}
    fr["frame_step"] = np.asarray(frame_step, np.int32)
    return EpisodeRecord(steps=steps, frames=fr, info=info, bag=bag)


def _log_step(writer: BagWriter, env: MemoryTaskEnv, ts: int, p: dict, shot, action, last_stage: int) -> None:
    writer.write_joint_state(ts, JOINT_NAMES + FINGER_NAMES, np.concatenate([p["joint_pos"], p["gripper_qpos"]]),
                             np.concatenate([p["joint_vel"], np.zeros(2, np.float32)]))
    writer.write_tf(ts, env.tf_poses())
    writer.write_array(ACTION_TOPIC, ts, action, ACTION_LABELS)
    writer.write_int(STAGE_INDEX_TOPIC, ts, int(env.stage))
    if env.stage != last_stage:
        name = env.stage_names[env.stage] if env.stage < len(env.stage_names) else "done"
        writer.write_string(STAGE_TOPIC, ts, name)
    if shot is not None:
        for cam, img in shot.items():
            writer.write_image(cam, ts, img)


def replay_actions(env: MemoryTaskEnv, seed: int, actions: np.ndarray) -> EpisodeRecord:
    """Replay recorded actions open-loop from the same seed, without cameras (docs/design.md, "Tasks")."""
    return run_episode(env, seed, ReplayDriver(actions), render=False, max_steps=len(actions))


__all__ = ["EpisodeRecord", "ExpertDriver", "ReplayDriver", "run_episode", "replay_actions", "stamp_ns"]
