"""Any policy as a closed-loop `Driver` for `run_episode`: `dimwam replay --policy module:factory` (issue 25;
the protocol for users: docs/external_policy.md).

A policy from outside dimwam (a LeRobot ACT or diffusion policy trained on `dimwam export`, a scripted
baseline) is evaluated through the same rollout loop, verdicts, bags and tables as a dimwam checkpoint
(pipeline/evaluate.py): only the driver differs. Its factory is named by a string, "module:factory", because
that is what travels to the spawned rollout workers (pipeline/workers.py); each worker imports the module
itself, with the command's working directory first on `sys.path`.

Protocol, per rollout: `factory(task_info)` once, after the env is reset to the seed; then `act(obs)` whenever
the actions it returned last are used up, the first time at step 0. `act` returns a (k, 8) array: the next k
absolute joint + gripper actions, executed one per control step (k >= 1, k may change from call to call), or a
dict {"actions": (k, 8), "log": {name: array}} whose arrays go to the bag as /policy/<name>.

Design choices:
- The env (cameras, image size, frame stride, controller) is what the policy's training data was collected
  with: `--dataset DIR` takes that dataset's env config exactly; otherwise a preset's data contract
  (`--preset`, default `default`: head + front at 64 px, one frame every 4 steps), which is also what
  `dimwam collect` writes by default. A checkpoint, by contrast, carries its own (evaluate.py).
- Frames are rendered every frame_stride steps only (docs/design.md, "Tasks"), so `obs["images"]` are the
  newest rendered frames and `obs["frame_step"]` says at which step they were taken: a policy called between
  renders sees frames `step - frame_step` steps old. Returning a multiple of frame_stride actions keeps every
  call on a fresh frame.
- Actions are executed as returned (no binarised gripper, no clipping, as the demonstrations' action space).
- Anything wrong on the policy's side (import, factory, act, the returned shape or values) is one line naming
  the spec, the task and seed, and where it raised (file:line): rollouts run in workers, so a traceback would
  not reach the user anyway.
"""
from __future__ import annotations

import importlib
import os
import re
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.errors import DimwamError

ACTION_DIM = 8  # 7 absolute joint angles (rad) + gripper (-1 open, +1 closed): pipeline/tasks/base.py
POLICY_PREFIX = "/policy"  # /policy/<name>: the arrays a policy logs with its actions
_SPEC = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")
_LOG_NAME = re.compile(r"^[A-Za-z_]\w*(/[A-Za-z_]\w*)*$")
MODEL_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")  # a model name is a bag dir name (OUT/bags/<model>/)


def _where(err: BaseException) -> str:
    """The innermost frame of an exception as "file:line", for one-line errors."""
    tb = traceback.extract_tb(err.__traceback__)
    return f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""


def _describe(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}".replace("\n", " ") + _where(err)


@dataclass(frozen=True)
class PolicySpec:
    """A policy factory by name, "module:factory", and the dir put first on `sys.path` to import it."""

    spec: str
    path: str  # the working directory of the command (a console script's sys.path[0] is its bin dir, not it)

    @classmethod
    def parse(cls, text: str, cwd: str | None = None) -> "PolicySpec":
        text = text.strip()
        if not _SPEC.match(text):
            raise DimwamError(f"--policy {text!r}: give module:factory (e.g. my_policies.act:make_policy), the module "
                              "importable from the working directory or PYTHONPATH")
        return cls(text, str(Path(cwd or os.getcwd()).resolve()))

    @property
    def module(self) -> str:
        return self.spec.split(":")[0]

    @property
    def factory_name(self) -> str:
        return self.spec.split(":")[1]

    @property
    def default_name(self) -> str:
        """The model name in the tables and bag dirs unless --name says otherwise: the module's last part."""
        return self.module.rsplit(".", 1)[-1]

    def load(self) -> Callable:
        """Import the module and return its factory; one-line errors for every way that fails."""
        if self.path not in sys.path:
            sys.path.insert(0, self.path)
        try:
            module = importlib.import_module(self.module)
        except ModuleNotFoundError as err:
            if err.name and (self.module == err.name or self.module.startswith(err.name + ".")):
                raise DimwamError(f"--policy {self.spec}: no module {err.name!r} on sys.path (working directory "
                                  f"{self.path}); run from the dir that holds it or add it to PYTHONPATH") from None
            raise DimwamError(f"--policy {self.spec}: importing {self.module} failed, it needs {err.name!r}, which is "
                              f"not installed{_where(err)}") from None
        except Exception as err:  # noqa: BLE001 - the user's module: any error is theirs, reported in one line
            raise DimwamError(f"--policy {self.spec}: importing {self.module} raised {_describe(err)}") from None
        factory = getattr(module, self.factory_name, None)
        if factory is None:
            have = sorted(n for n, v in vars(module).items() if callable(v) and not n.startswith("_")
                          and getattr(v, "__module__", None) == module.__name__)
            raise DimwamError(f"--policy {self.spec}: module {self.module} has no {self.factory_name!r}"
                              + (f" (its callables: {', '.join(have)})" if have else ""))
        if not callable(factory):
            raise DimwamError(f"--policy {self.spec}: {self.factory_name} is a {type(factory).__name__}, not a "
                              "callable factory(task_info) -> policy")
        return factory

    def make(self, task_info: dict):
        """factory(task_info): the policy for one rollout, checked to have `act`."""
        try:
            policy = self.load()(task_info)
        except DimwamError:
            raise
        except Exception as err:  # noqa: BLE001
            raise DimwamError(f"--policy {self.spec}: the factory raised {_describe(err)} ({task_info['task']} seed "
                              f"{task_info['seed']})") from None
        if not callable(getattr(policy, "act", None)):
            raise DimwamError(f"--policy {self.spec}: the factory returned a {type(policy).__name__} without an "
                              "act(obs) method")
        return policy


def env_config_for(dataset: Path | None, preset: str | None) -> dict:
    """The env an external policy is evaluated in: the one `dataset` was collected with, else `preset`'s data
    contract (cameras, image size, frame stride) with the collection defaults for the rest."""
    from pipeline.tasks.base import EnvConfig

    if dataset is not None and preset is not None:
        raise DimwamError("give --dataset (its env config) or --preset (its cameras, image size and frame stride), "
                          "not both: they both set the env of the --policy rollouts")
    if dataset is not None:
        from pipeline.dataset import store_path
        from pipeline.store import EpisodeStore

        store = EpisodeStore.open(store_path(dataset))
        if "env_config" not in store.attrs:
            raise DimwamError(f"{dataset} records no env_config; give a dataset written by `dimwam collect`")
        return EnvConfig.from_dict(store.attrs["env_config"]).to_dict()
    from dimwam.config import PresetError, get_preset

    try:
        data = get_preset(preset or "default").data
    except PresetError as err:
        raise DimwamError(f"--preset: {err}") from None
    return EnvConfig(cameras=tuple(data.cameras), image_size=data.image_size,
                     frame_stride=data.frame_stride).to_dict()


def task_info(env, max_steps: int | None, handover: str | None = None) -> dict:
    """What the factory learns about the rollout (docs/external_policy.md): nothing of the memory answer."""
    from pipeline.tasks.base import ACTION_LABELS

    cfg = env.config
    return {"task": env.name, "seed": int(env.episode_seed), "instruction": env.instruction, "tmc": env.tmc,
            "cameras": list(cfg.cameras), "image_size": cfg.image_size, "frame_stride": cfg.frame_stride,
            "control_freq": cfg.control_freq, "max_steps": env.horizon_steps if max_steps is None else max_steps,
            "action_labels": list(ACTION_LABELS), "stage_names": list(env.stage_names), "handover": handover,
            "env_config": cfg.to_dict()}


def _read_only(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False  # the same arrays go to the bag and the rollout record after `act`
    return v


def check_actions(out, spec: str, where: str) -> tuple[np.ndarray, dict]:
    """What `act` returned as a (k, 8) float64 array and the arrays to log; one-line errors otherwise."""
    logs = {}
    if isinstance(out, dict):
        if "actions" not in out:
            raise DimwamError(f"--policy {spec}: act returned a dict without 'actions' ({where}); return a (k, "
                              f"{ACTION_DIM}) array or {{'actions': ..., 'log': {{name: array}}}}")
        logs = out.get("log") or {}
        if not isinstance(logs, dict) or not all(isinstance(n, str) and _LOG_NAME.match(n) for n in logs):
            raise DimwamError(f"--policy {spec}: act's 'log' must map names like 'value' or 'memory/slots' to arrays "
                              f"({where})")
        out = out["actions"]
    try:
        a = np.asarray(out, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise DimwamError(f"--policy {spec}: act returned a {type(out).__name__} that is not a numeric array "
                          f"({err}; {where})") from None
    if a.ndim != 2 or a.shape[1] != ACTION_DIM or a.shape[0] < 1:
        raise DimwamError(f"--policy {spec}: act returned shape {a.shape}, want (k, {ACTION_DIM}) with k >= 1: the "
                          f"next k absolute joint + gripper actions ({where})")
    bad = ~np.isfinite(a)
    if bad.any():
        row = int(np.argwhere(bad)[0, 0])
        raise DimwamError(f"--policy {spec}: act returned a non-finite action (NaN or inf) in row {row} of "
                          f"{a.shape[0]} ({where})")
    return a, logs


class ExternalDriver:
    """A user's policy behind the driver interface of `PolicyDriver` (start / act / finish), so that
    `run_episode` and `HandoverDriver` drive it alike.

    After the episode: `decisions` (act calls), `compute_s` (seconds per call), `per_decision` (the mean k).
    """

    def __init__(self, spec: PolicySpec, max_steps: int | None = None, handover: str | None = None):
        self.spec, self.max_steps, self.handover = spec, max_steps, handover
        self.stream = None  # no dimwam memory to read at a handover (HandoverDriver)

    def start(self, env):
        self.env = env
        self.J = env.config.frame_stride  # HandoverDriver hands over here: on a rendered frame
        self.policy = self.spec.make(task_info(env, self.max_steps, self.handover))
        self.queue: list[np.ndarray] = []
        self.images: dict | None = None
        self.frame_step: int | None = None
        self.prev_action: np.ndarray | None = None
        self.compute_s: list[float] = []
        self.ks: list[int] = []
        self.decisions = 0

    @property
    def per_decision(self) -> float:
        return sum(self.ks) / max(1, len(self.ks))

    def observation(self, t: int, proprio: dict) -> dict:
        """obs for act at step t (before action t): docs/external_policy.md lists the keys."""
        prev = self.prev_action
        if prev is None:  # step 0: "hold where you are, hand open"
            prev = np.concatenate([proprio["joint_pos"], [-1.0]])
        return {"images": {c: _read_only(img) for c, img in self.images.items()}, "frame_step": self.frame_step,
                "step": t, "instruction": self.env.instruction,
                **{k: np.array(v, np.float32) for k, v in proprio.items()},
                "prev_action": np.asarray(prev, np.float32).copy()}

    def act(self, t, proprio, frames, bag, execute: np.ndarray | None = None):
        """The next action; the policy is asked when its last actions are used up. `execute`: an action to run
        instead (the expert's, before a handover: pipeline/handover.py); the policy's own is then dropped."""
        if frames is not None:
            self.images, self.frame_step = frames, t
        if not self.queue:
            where = f"{self.env.name} seed {self.env.episode_seed} step {t}"
            obs = self.observation(t, proprio)
            t0 = time.perf_counter()
            try:
                out = self.policy.act(obs)
            except Exception as err:  # noqa: BLE001 - the user's code
                raise DimwamError(f"--policy {self.spec.spec}: act raised {_describe(err)} ({where})") from None
            self.compute_s.append(time.perf_counter() - t0)
            chunk, logs = check_actions(out, self.spec.spec, where)
            self.queue = list(chunk)
            self.ks.append(len(chunk))
            self.decisions += 1
            if bag is not None:
                self._log(bag, t, chunk, logs)
        a = self.queue.pop(0)
        if execute is not None:
            a = np.asarray(execute, np.float64)
        self.prev_action = a
        return a

    def _log(self, bag, t, chunk, logs):
        from pipeline.bag import PREDICTED_ACTION_TOPIC
        from pipeline.episode import stamp_ns
        from pipeline.tasks.base import ACTION_LABELS

        ts = stamp_ns(t, self.env.config.control_freq)
        bag.write_array(PREDICTED_ACTION_TOPIC, ts, chunk, ACTION_LABELS)  # the returned actions, whole
        for name, value in logs.items():
            try:
                bag.write_array(f"{POLICY_PREFIX}/{name}", ts, value)
            except (TypeError, ValueError) as err:
                raise DimwamError(f"--policy {self.spec.spec}: act's log {name!r} is not a numeric array "
                                  f"({err})") from None

    def finish(self, bag, ts):
        pass


__all__ = ["ExternalDriver", "PolicySpec", "check_actions", "env_config_for", "task_info"]
