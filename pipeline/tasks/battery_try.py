"""battery_try (M(n)), after RMBench's battery_try: two batteries lie on the table beside a holder with two slots
and a dashboard. The robot puts both batteries into the holder and then turns them round one at a time, in a
fixed order (the left one, then the right one, then the left one again), until the dashboard lights green. The
dashboard is grey while the holder is not full, red while it holds a wrong combination and green while it holds
the right one. The seed picks the right combination: one of the three that the turns reach (never the first
placement, as RMBench), so there is at least one failed try.

What must be remembered: how many tries have already failed, and hence which battery to turn next. A battery
is a plain box that looks the same either way round, so every failed try leaves the same scene: both batteries
centred in their slots, the dashboard red, the arm waiting at the same ready pose (seed 0: the frames at its
three decisions differ in at most 6 of 64 x 64 pixels per camera, a battery's edge put back ~2 mm off). The
failed feedback of each try is waited out of the local window before the next turn, so at every decision only
the memory of the tries made so far tells turn-left from turn-right. The memory variable is the right
combination (its index in the order of tries, 1-3; chance 1/3): a policy that cannot tell the decisions apart
turns the same battery at each of them (a deterministic one must) and finds the right combination only when it
is the first turn; one that turns the left battery with probability p at random reaches it with (2p - p^3) / 3,
at most 36%. The choice is the combination the holder held last (its index in the order of tries, 0 if never
turned), the one the robot stopped at.

Evidence interval: from the start until the holder is first full and the dashboard shows the first failure
(stage 1). The expert then waits at the ready pose until that has left the local window at the M(n) input stride
(`min_gap_steps`), marks the decision and turns the left battery; after every further failed try it waits the
same way (event `recall_tries`, not counted in the audit) before the next turn.

Where ours differs from RMBench's (docs/design.md, "Tasks"):
- one Panda instead of two arms (RMBench inserts the two batteries with one arm each);
- a battery is a plain box (6 x 3 x 3 cm), and "turning it round" is a half turn about the vertical; its
  polarity does not show (a terminal mark would be a pixel or less at our 64 px) and is read, as RMBench's check
  reads it, from the body's heading. Were it visible, the scene after each try would tell which
  tries were made (the order of tries visits each combination once) and the task would need no memory;
- the slots are flat pads, not a cradle; the dashboard is a lamp that changes colour, not a gauge needle, and
  it also shows red for a wrong full holder (RMBench's needle only moves for the right one);
- the verdict as RMBench's (both batteries in their slots within 2 cm, the right combination, dashboard on), and
  in addition the instruction's order: a full holder counts only as the next combination in the order of tries
  (a stage each), and any other full holder ends the count for good (`out_of_order`): turning the right battery
  first, turning the same battery twice, or turning on past green is credited nothing further.
"""
from __future__ import annotations

import numpy as np

from pipeline.tasks import expert as ex
from pipeline.tasks.base import MemoryTaskEnv, Outcome, TABLE_TOP_Z

# combinations (left slot's polarity, right slot's), 0 as put in, 1 turned round, in the order of tries
# (RMBench's combination_lst): each try turns one battery, the left, the right, then the left again
TRIES = ((0, 0), (1, 0), (1, 1), (0, 1))
TURNS = tuple(next(s for s in range(2) if a[s] != b[s]) for a, b in zip(TRIES, TRIES[1:]))  # (0, 1, 0)
SLOTS = ((0.06, 0.05), (0.06, -0.05))  # left (+y, the robot's left) and right slot, battery lengthwise along x
STARTS = ((-0.12, 0.16), (-0.12, -0.16))  # where the left and right battery start, nearer the robot
DASHBOARD = (0.22, 0.0)
JITTER = 0.01  # m, start position noise (modest, as the other tasks)
YAW = 0.3  # rad, start heading noise; a battery starts as it goes in (polarity 0), it is only set straight
HALF = 0.015  # half height of a battery (m)
BATTERY_PARTS = (((0.0, 0.0, 0.0), (0.03, 0.015, HALF)),)  # one 6 x 3 x 3 cm box, long along its x
SLOT_HALF = (0.045, 0.025, 0.002)  # a slot pad: 9 x 5 cm
BATTERY_RGBA = (0.85, 0.55, 0.15, 1)  # both alike: which battery sits in which slot does not matter
SLOT_RGBA = (0.3, 0.3, 0.35, 1)
DASH_OFF, DASH_WRONG, DASH_RIGHT = (0.25, 0.25, 0.25, 1), (0.85, 0.1, 0.1, 1), (0.1, 0.8, 0.2, 1)
SLOT_TOL = 0.02  # m, a battery's centre this close to its slot's counts as in it (RMBench's check)
ALIGN_TOL = np.deg2rad(20.0)  # and its long axis within 20° of the slot's (full rotation: a tipped one fails)
TURN_LIFT = 0.05  # m a battery is lifted off its pad to be turned: clear of the pad, far from the other battery
SPIN_RATE = 0.04  # rad per step of a half turn (peak 1.5x): at `ex.move`'s 0.12 the arm sagged 2 cm and the wrist
# lagged, and the battery came back 32° short of the half turn
TURN = np.pi  # rad of wrist yaw for a half turn: +pi takes joint 7 down to -2.1 rad, -pi up to 3.7 (limit 2.9)
READY = (-0.10, 0.0, TABLE_TOP_Z + 0.21)  # where the arm waits out the window: about its start pose, over nothing;
# nearer the holder it hid the slots from the head camera


def _angle_to_yaw(quat_xyzw, yaw) -> float:
    """Rotation angle (rad) between a body orientation and the upright orientation at `yaw`."""
    target = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    return float(2 * np.arccos(np.clip(abs(np.dot(quat_xyzw, target)), 0.0, 1.0)))


def _grasp_yaw(quat_xyzw) -> float:
    """Wrist yaw to take a battery across its width: its heading folded onto its half-turn symmetry, [-pi/2, pi/2)."""
    x, y, z, w = quat_xyzw
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


def _spin(c, yaw):
    """Turn the wrist to `yaw` in place at SPIN_RATE (smoothstep, as `ex.move`)."""
    yaw0 = c.yaw
    n = max(1, int(np.ceil(abs(yaw - yaw0) / SPIN_RATE)))
    for k in range(1, n + 1):
        a = k / n
        c.yaw = yaw0 + a * a * (3 - 2 * a) * (yaw - yaw0)
        yield c.pos.copy(), c.yaw, c.grip


class BatteryTry(MemoryTaskEnv):
    name = "battery_try"
    instruction = ("Put both batteries into the holder, then turn them round one at a time, the left one, then the "
                   "right one, then the left one again, until the dashboard lights green.")
    tmc = "M(n)"
    # the expert takes ~710, ~1,120 or ~1,530 steps (one, two or three turns, each after a 248-step wait), up to
    # ~2,280 at --frame-stride 8 (its waits double)
    horizon_steps = 2400
    stage_names = ("fill_holder", "turn_left", "turn_right", "turn_left_again")  # the first 1 + right ones apply
    memory_variable = "right_combination"
    n_choices = len(TRIES) - 1  # 3: the first placement is never right

    def build_scene(self):
        for i, xy in enumerate(SLOTS):
            self.add_fixture(f"slot{i}", xy, SLOT_HALF, SLOT_RGBA)
        self.add_fixture("dashboard", DASHBOARD, (0.025, 0.06, 0.02), DASH_OFF, collide=False)
        for i in range(len(SLOTS)):
            self.add_block(f"battery{i}", HALF, BATTERY_RGBA, parts=BATTERY_PARTS)

    def sample_variant(self, rng):
        return {"right_combination": int(rng.integers(1, len(TRIES))),
                "start_xy": (np.array(STARTS) + rng.uniform(-JITTER, JITTER, (len(STARTS), 2))).tolist(),
                "start_yaw": rng.uniform(-YAW, YAW, len(STARTS)).tolist()}

    @classmethod
    def memory_values(cls):
        return tuple(range(1, len(TRIES)))

    def place_variant(self):
        v = self.variant
        for i in range(len(SLOTS)):
            self.set_block_pose(f"battery{i}", v["start_xy"][i], v["start_yaw"][i])
        # this episode's stages: filling, then as many turns as the right combination takes
        self.stage_names = type(self).stage_names[:1 + v["right_combination"]]
        self.out_of_order = False  # whether the holder held a combination off the order of tries (nothing counts then)
        self.last_combination = None  # the combination the holder held last (the choice)
        self._dash = None
        self._set_dashboard(DASH_OFF)

    # --- state ---------------------------------------------------------------------------------------
    def _set_dashboard(self, rgba):
        if rgba != self._dash:
            self.set_rgba("dashboard", rgba)
            self._dash = rgba

    def resting(self, battery) -> bool:
        low = self.body_pos(battery)[2] < TABLE_TOP_Z + 2 * SLOT_HALF[2] + 1.6 * HALF
        return bool(low) and not self.block_grasped(battery)

    def polarity(self, battery) -> int | None:
        """0 as put in (heading ~0), 1 turned round (heading ~pi), None if not lying along x (or tipped)."""
        q = self.body_quat_xyzw(battery)
        for p, yaw in ((0, 0.0), (1, np.pi)):
            if _angle_to_yaw(q, yaw) < ALIGN_TOL:
                return p
        return None

    def in_slot(self, battery, slot) -> bool:
        near = np.linalg.norm(self.body_pos(battery)[:2] - np.array(SLOTS[slot])) < SLOT_TOL
        return bool(near) and self.resting(battery) and self.polarity(battery) is not None

    def battery_in(self, slot) -> str | None:
        here = [b for b in self.blocks if self.in_slot(b, slot)]
        return here[0] if len(here) == 1 else None

    def combination(self) -> tuple | None:
        """(polarity in the left slot, in the right slot) while both slots hold a battery, released, else None."""
        batteries = [self.battery_in(s) for s in range(len(SLOTS))]
        return None if None in batteries else tuple(self.polarity(b) for b in batteries)

    def right(self) -> tuple:
        return TRIES[self.variant["right_combination"]]

    def on_step(self):
        combo = self.combination()
        self._set_dashboard(DASH_OFF if combo is None else DASH_RIGHT if combo == self.right() else DASH_WRONG)

    def update_stage(self):
        combo = self.combination()
        if combo is None:
            return
        self.last_combination = combo
        path = TRIES[:1 + self.variant["right_combination"]]
        if self.out_of_order:
            return
        # a full holder counts only as the next combination in the order of tries (issue 28); any other full
        # holder than the current one ends the count for good (the right battery turned first, one battery
        # turned twice, a turn past green)
        if self.stage < len(path) and combo == path[self.stage]:
            self.advance_stage()
        elif self.stage == 0 or combo != path[self.stage - 1]:
            self.out_of_order = True

    def outcome(self):
        n = 1 + self.variant["right_combination"]
        choice = None if self.last_combination is None else TRIES.index(self.last_combination)
        success = self.stage == n and not self.out_of_order and self.combination() == self.right()
        return Outcome(success=success, stages_done=self.stage, n_stages=n, choice=choice,
                       extra={"out_of_order": self.out_of_order})

    def evidence_end(self):
        return self.stage_steps[0] if self.stage_steps else None

    # --- expert -------------------------------------------------------------------------------------
    def _insert(self, c, i):
        """Battery i from its start spot into slot i, set straight (heading 0: polarity 0)."""
        pos = self.body_pos(f"battery{i}")
        yield from ex.pick(c, pos[:2], HALF, _grasp_yaw(self.body_quat_xyzw(f"battery{i}")))
        yield from ex.place(c, SLOTS[i], HALF, surface=2 * SLOT_HALF[2], yaw=0.0)

    def _turn(self, c, slot):
        """Lift the battery in `slot` a little, turn it round about the vertical, put it back, go up."""
        battery = min(self.blocks, key=lambda b: np.linalg.norm(self.body_pos(b)[:2] - np.array(SLOTS[slot])))
        pos, yaw = self.body_pos(battery), _grasp_yaw(self.body_quat_xyzw(battery))
        top = TABLE_TOP_Z + 2 * SLOT_HALF[2] + HALF  # the eef at the battery's mid height, as `ex.pick`
        x, y = SLOTS[slot]
        # the hand turns to the grasp at the hover height and at SPIN_RATE: after a turn at `ex.move`'s rate the
        # wrist lagged 90° behind and, turning on as it came down, pushed the battery off its slot (the same
        # battery turned twice). From the ready pose the grasp needs no turn.
        yield from ex.move(c, [pos[0], pos[1], TABLE_TOP_Z + ex.HOVER])
        yield from _spin(c, yaw)
        yield from ex.move(c, [pos[0], pos[1], top], speed=ex.SLOW)
        yield from ex.hold(c, ex.SETTLE)
        yield from ex.gripper(c, ex.GRIPPER_CLOSED)
        yield from ex.move(c, [x, y, top + TURN_LIFT], speed=ex.SLOW)
        yield from _spin(c, yaw + TURN)
        yield from ex.hold(c, ex.SETTLE)
        yield from ex.move(c, [x, y, top + 0.004], speed=ex.SLOW)
        yield from ex.hold(c, ex.SETTLE)
        yield from ex.gripper(c, ex.GRIPPER_OPEN)
        yield from ex.move(c, [x, y, TABLE_TOP_Z + ex.HOVER], speed=ex.SLOW)

    def _wait_out(self, c, since: int):
        """At the ready pose, hold still until the evidence that ended at step `since` has left the local window."""
        yield from ex.move(c, READY, 0.0)
        yield from ex.hold(c, max(0, self.min_gap_steps() - (self.step_count - since)))

    def expert(self):
        c = ex.Cursor(self)
        for i in range(len(SLOTS)):
            yield from self._insert(c, i)
        # Every decision (which battery to turn) must come after the feedback of the try before has left the local
        # window at the M(n) input stride (docs/design.md, "Tasks"): the scene then looks the same after every
        # failed try, and only the memory of the tries made tells the next turn.
        for k, slot in enumerate(TURNS[:self.variant["right_combination"]]):
            since = self.stage_steps[k] if len(self.stage_steps) > k else self.step_count
            yield from self._wait_out(c, since)
            self.events.append((self.step_count, "decision" if k == 0 else "recall_tries"))
            yield from self._turn(c, slot)
        yield from ex.home(c, self)
