"""An external policy for `dimwam replay --policy` (docs/external_policy.md): it plays back the scripted
expert's demonstration of the rollout's seed, so it succeeds, and it shows the protocol end to end.

    cd docs/examples && dimwam replay --policy replay_demo:make_policy --task observe_and_pick_up -n 2 --out OUT

It cheats on purpose: the factory runs the task's expert on privileged state in a private simulator, which a
real policy never sees. Everything else is what a learned policy does: `make_policy(task_info)` once per
rollout, then `act(obs)` returns the next chunk of absolute joint + gripper actions (k, 8). A seed fixes the
whole episode (docs/design.md, "Tasks"), so the recorded actions replayed open-loop reproduce the expert's
success; `act` also checks that the arm is where the demonstration had it, to show what `obs` holds and when.
"""
from __future__ import annotations

import numpy as np

_ENVS: dict = {}  # one private env per (task, env config) and worker process: building one costs ~1-2 s


def _demonstration(task_info: dict) -> dict[str, np.ndarray]:
    """The expert's demonstration of this seed, without cameras: its actions and joint positions (T, ·)."""
    from pipeline.episode import ExpertDriver, run_episode
    from pipeline.tasks import make_task
    from pipeline.tasks.base import EnvConfig

    key = (task_info["task"], repr(sorted(task_info["env_config"].items())))
    if key not in _ENVS:
        _ENVS[key] = make_task(task_info["task"], EnvConfig.from_dict(task_info["env_config"]))
    rec = run_episode(_ENVS[key], task_info["seed"], ExpertDriver(), render=False)
    return rec.steps


class ReplayDemo:
    def __init__(self, task_info: dict, chunk: int):
        demo = _demonstration(task_info)
        self.actions, self.joints = demo["action"].astype(np.float64), demo["joint_pos"]  # (T, 8), (T, 7)
        self.chunk = chunk
        self.cameras, self.size = task_info["cameras"], task_info["image_size"]

    def act(self, obs: dict) -> np.ndarray:
        t = obs["step"]
        for cam in self.cameras:  # every configured camera, at the dataset's size, from a rendered step <= t
            assert obs["images"][cam].shape == (self.size, self.size, 3) and obs["images"][cam].dtype == np.uint8
        assert obs["frame_step"] <= t
        if t < len(self.joints):  # the same seed and actions: the same arm, to float32 precision
            assert np.allclose(obs["joint_pos"], self.joints[t], atol=1e-4), (t, obs["joint_pos"], self.joints[t])
        chunk = self.actions[t:t + self.chunk]
        if len(chunk) == 0:  # past the demonstration (a --max-steps beyond it): hold its last action
            chunk = self.actions[-1:]
        return chunk  # (k, 8), 1 <= k <= self.chunk


def make_policy(task_info: dict) -> ReplayDemo:
    """One chunk per rendered frame: every call sees a fresh image (obs["frame_step"] == obs["step"])."""
    return ReplayDemo(task_info, chunk=task_info["frame_stride"])
