"""A trained checkpoint as a closed-loop `Driver` for `run_episode` (docs/design.md, "Evaluation"; issue 6).

Every J control steps (J = the model's actions per segment: frame_stride × the task's input-frame stride) the
driver encodes the newest real camera frames, writes them to the model's KV cache and memory together with the J
actions executed since the previous observation (`StreamingPolicy.observe`), then denoises the imagined next
frame and the next J actions (`predict`) and executes those actions one per step. A policy whose `predict`
returns more than J actions (the BC reference, dimwam/bc.py: a receding horizon of `execute` actions; the world
action model with an action horizon: E·J of its J·H, model.flow.execute_segments) still observes every segment's
frame, and predicts again when its actions are used up. Memory is written only from
real observations; the imagined frame is only ever a cache entry for the current decision (dimwam/wam.py).

What the model thought goes into the rollout's bag beside the demonstration topics:
  /prediction/<camera>/image/compressed  the imagined next frame, decoded by the encoder
  /prediction/action                     the predicted action chunk, whole (J·H, 8; the BC reference's `chunk`),
                                         executed or not
  /memory/bank_<k>/time|mass|valid       per-bank slot timestamps, masses, validity (N,)
  /memory/tokens                         event tokens (K, N, D), every TOKENS_EVERY decisions and at the end
  /progress                              the progress head's distribution over B bins
"""
from __future__ import annotations

import numpy as np
import torch

from pipeline.bag import (MEMORY_TOKENS_TOPIC, PREDICTED_ACTION_TOPIC, PREDICTION_PREFIX, PROGRESS_TOPIC, BagWriter,
                          memory_bank_topic)
from pipeline.episode import stamp_ns

TOKENS_EVERY = 8  # decisions between /memory/tokens messages: tokens are K·N·D floats, the bag stays small


class PolicyDriver:
    def __init__(self, model, encoder, instruction: str, steps_video=None, steps_action=None, skip_video=None,
                 seed: int = 0, log_predictions: bool = True, noise_scale: float = 1.0, action_history=None,
                 binary_gripper: bool = False):
        self.model, self.encoder, self.instruction = model, encoder, instruction
        self.binary_gripper = binary_gripper  # execute the gripper command as its sign (the demonstrations' +-1)
        self.action_history = action_history  # None: the model's default (WorldActionModel.stream)
        self.steps_video, self.steps_action, self.skip_video = steps_video, steps_action, skip_video
        self.noise_scale = noise_scale
        self.J = model.cfg.backbone.actions_per_segment
        self.seed, self.log_predictions = seed, log_predictions
        self.compute_s: list[float] = []  # policy time per segment, = per decision for the WAM (bench/replay.py)
        self.per_decision = self.J  # actions executed per decision (the BC reference: its `execute`)

    def start(self, env):
        self.env = env
        self.cams = list(env.config.cameras)
        self.stream = self.model.stream(self.instruction, batch=1, action_history=self.action_history)
        self.gen = torch.Generator().manual_seed(self.seed)
        self.queue: list[np.ndarray] = []
        self.executed: list[np.ndarray] = []
        self.decisions = 0
        self.last_extras = None
        if self.J % env.config.frame_stride:
            raise ValueError(f"the model's {self.J} actions per segment are not a multiple of the env's frame stride")

    def act(self, t, proprio, frames, bag: BagWriter | None, execute: np.ndarray | None = None):
        """The next action. `execute`: an action to execute instead of the policy's own (the expert's, while the
        policy watches before a handover, pipeline/handover.py); the policy still observes and predicts as in its
        own rollouts, and the executed action is what its next observation sees."""
        import time

        if t % self.J == 0:  # a new segment: observe its frame; decide when the last chunk is used up
            t0 = time.perf_counter()
            obs = np.stack([frames[c] for c in self.cams])[None]  # (1, V, H, W, 3)
            z = self.encoder.encode(torch.from_numpy(obs))  # (1, V, C, h, w)
            done = torch.from_numpy(np.stack(self.executed)[None]).float() if self.executed else None
            self.stream.observe(z, done)
            self.executed = []
            if not self.queue:  # the world action model every E segments (E J actions); the BC reference every `execute`
                latents, actions, extras = self.stream.predict(self.steps_video, self.steps_action, self.skip_video,
                                                               self.gen, self.noise_scale)
                chunk = actions[0].cpu().numpy().astype(np.float64)
                if self.binary_gripper:  # a denoised or regressed command lands between the modes; the hand is open or closed
                    chunk[:, -1] = np.where(chunk[:, -1] > 0, 1.0, -1.0)
                self.queue = list(chunk)
                self.per_decision = len(self.queue)
                if len(self.queue) % self.J:
                    raise ValueError(f"the policy returned {len(self.queue)} actions, not a multiple of the {self.J} "
                                     "per segment")
                self.last_extras = extras
                if bag is not None and self.log_predictions:
                    self._log(bag, stamp_ns(t, self.env.config.control_freq), latents, extras.get("chunk", actions)[0],
                              extras)
                self.decisions += 1
            self.compute_s.append(time.perf_counter() - t0)
        a = self.queue.pop(0)
        if execute is not None:
            a = np.asarray(execute, np.float64)
        self.executed.append(a.astype(np.float32))
        return a

    def _log(self, bag, ts, latents, actions, extras):
        from pipeline.tasks.base import ACTION_LABELS

        if latents is not None:
            imgs = self.encoder.decode(latents)[0].cpu().numpy()  # (V, H, W, 3) uint8
            for cam, img in zip(self.cams, imgs):
                bag.write_image(cam, ts, img, prefix=PREDICTION_PREFIX)
        bag.write_array(PREDICTED_ACTION_TOPIC, ts, actions.cpu().numpy(), ACTION_LABELS)
        mem = extras.get("memory")
        if mem is not None:
            for k in range(mem.time.shape[1]):
                bag.write_array(memory_bank_topic(k, "time"), ts, mem.time[0, k].cpu().numpy())
                bag.write_array(memory_bank_topic(k, "mass"), ts, mem.mass[0, k].cpu().numpy())
                bag.write_array(memory_bank_topic(k, "valid"), ts, mem.valid[0, k].cpu().numpy().astype(np.float64))
            if self.decisions % TOKENS_EVERY == 0:
                bag.write_array(MEMORY_TOKENS_TOPIC, ts, mem.tokens[0].cpu().numpy())
        if extras.get("progress") is not None:
            bag.write_array(PROGRESS_TOPIC, ts, extras["progress"][0].cpu().numpy())

    def finish(self, bag, ts):
        """The final memory tokens, so analysis always has the end state."""
        mem = self.last_extras.get("memory") if self.last_extras else None
        if bag is not None and mem is not None:
            bag.write_array(MEMORY_TOKENS_TOPIC, ts, mem.tokens[0].cpu().numpy())
