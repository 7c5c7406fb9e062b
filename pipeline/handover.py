"""Handover evaluation (`dimwam replay --handover`; issue 23): the task's scripted expert drives the robot up to
a handover point while the policy under test watches, then the policy takes control to the end of the episode.

A full-task rollout reaches the memory decision only if every motor stage before it succeeds; with an oracle
prefix the choice the policy makes measures its memory, and the motor skill is needed only after the handover.

- Point `decision` (the default): the expert's "decision" event, which every task's expert marks where the
  memory evidence has already left the local window (`MemoryTaskEnv.min_gap_steps`, the audit's rule). A
  memory-free model cannot read the answer in its window there, so its choice is a guess.
- Point `stage:N`: once N stages are complete. Earlier than the decision, the evidence may still be in the
  window, so a memory-free model may choose right without memory; the tables say so beside every such row.

While the expert drives, the policy observes every segment exactly as in its own rollouts (`PolicyDriver.act`
with the expert's action to execute): its KV cache streams the real frames and the executed expert actions, its
memory is written from the real frames, and it predicts (imagined frame, chunk, memory, progress in the bag) at
its own cadence; its actions are not executed. Nothing of the expert's privileged state reaches the model.

The handover happens at a segment boundary, where the policy observes a frame and predicts: the expert's
decision event (or the stage) falls anywhere inside a segment, so from that step until the boundary the arm
holds the expert's last action (every expert holds still right before its decision; at a stage boundary the arm
pauses for at most J - 1 steps). The expert's actions after the decision are never executed: they would show
the answer. The bag marks the step on /task/event ("handover"), after the expert's own "decision" event.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import DimwamError

DECISION = "decision"


@dataclass(frozen=True)
class Handover:
    """Where control passes from the expert to the policy: `decision`, or `stage:N` (N stages completed)."""

    point: str

    @classmethod
    def parse(cls, text: str) -> "Handover":
        text = text.strip()
        if text == DECISION:
            return cls(DECISION)
        head, _, n = text.partition(":")
        if head == "stage" and n.isdigit() and int(n) >= 1:
            return cls(f"stage:{int(n)}")
        raise DimwamError(f"--handover {text!r}: give `decision` (the expert's decision event) or `stage:N` "
                          "(after N >= 1 completed stages)")

    @property
    def stage(self) -> int | None:
        return None if self.point == DECISION else int(self.point.split(":")[1])

    @property
    def before_decision(self) -> bool:
        """An earlier handover than the decision: the evidence may still be in a memory-free model's window."""
        return self.point != DECISION

    def check_task(self, task_cls) -> None:
        """Refuse a point the task cannot reach: no decision event, or N not below its number of stages."""
        if self.point == DECISION and not task_cls.has_decision:
            raise DimwamError(f"task {task_cls.name} has no decision event, so `--handover decision` has no point "
                              "to hand over at; use --handover stage:N")
        n = len(task_cls.stage_names)
        if self.stage is not None and self.stage >= n:
            raise DimwamError(f"--handover {self.point}: task {task_cls.name} has {n} stages; hand over after "
                              f"1..{n - 1} of them")

    def reached(self, env) -> bool:
        if self.stage is None:
            return any(e == DECISION for _, e in env.events)
        return env.stage >= self.stage


class HandoverDriver:
    """The expert until the handover point, then the policy (a `PolicyDriver`), which observes throughout.

    After the episode: `handover_step` is the control step the policy took over (None if it never did: the
    step cap came first), `memory_at_handover` the policy's memory state then (None for a memory-free model).
    """

    def __init__(self, policy, handover: Handover):
        self.policy, self.handover = policy, handover

    def start(self, env):
        from pipeline.tasks.expert import JointExpert

        self.env = env
        self.policy.start(env)
        self.expert = JointExpert(env)
        self.last: np.ndarray | None = None  # the expert's last executed action, held until the boundary
        self.holding = False
        self.handover_step: int | None = None
        self.memory_at_handover = None

    def act(self, t, proprio, frames, bag):
        if self.handover_step is not None:
            return self.policy.act(t, proprio, frames, bag)
        if not self.holding:
            action = next(self.expert, None)
            if action is None:
                raise DimwamError(f"the expert of {self.env.name} (seed {self.env.episode_seed}) finished without "
                                  f"reaching the handover point {self.handover.point}; pick an earlier --handover")
            if self.handover.reached(self.env):
                self.holding = True  # the expert's action after the point is never executed
            else:
                self.last = action
        if self.holding and self.last is None:
            raise DimwamError(f"the handover point {self.handover.point} of {self.env.name} came before the expert's "
                              "first action; pick a later --handover")
        if self.holding and t % self.policy.J == 0:  # a segment boundary: the policy takes over
            self.handover_step = t
            self.env.events.append((t, "handover"))
            self.policy.queue = []  # a chunk predicted while watching is not executed
            action = self.policy.act(t, proprio, frames, bag)
            self.memory_at_handover = getattr(self.policy.stream, "memory", None)  # the BC reference has none
            return action
        return self.policy.act(t, proprio, frames, bag, execute=self.last)

    def finish(self, bag, ts):
        self.policy.finish(bag, ts)


def handover_label(point: str | None) -> str:
    """How the tables name a handover point."""
    if point is None:
        return "none (full task)"
    return point if point == DECISION else f"{point} (before the decision: the evidence may be in the window)"
