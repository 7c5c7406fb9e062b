"""blocks_ranking_try (M(n)), after RMBench's blocks_ranking_try: a yellow, a purple and a cyan block stand on three
slots in a row. One of their six orders is right; which one is drawn per episode and never shown. The robot tests
the order on the slots by pressing a button: a lamp lights green for 1 s if it is right, red if not. While it
shows red, the robot swaps two blocks and tests again, in the fixed sequence the instruction gives (RMBench's:
first the middle and right blocks, then the left and right ones), until the lamp shows green.

What must be remembered: how many orders the robot has already tested, all red. Every test looks alike (the arm
comes down on the button, the lamp flashes red), the order on the slots is uniform whatever has been tried, and
the lamp goes dark after 1 s; so once the last test has left the window, only the remembered count says which
swap comes next (middle-right after one test, left-right after two). The memory value is the number of orders
tested before the swap that makes the right one (1 or 2, drawn per episode; chance 1/2); the choice is the
number the robot's swap after that many tests implies (1: middle-right, 2: left-right, 3: left-middle, None:
not a single swap).

Evidence interval: from the start until the press of that last red test (the arm's way to the button, from its
start pose or from the swap before, is the last thing that differs). After every red test the expert holds the
arm above the button until the press has left the local window at the M(n) input stride (`min_gap_steps`), so
that the wait itself tells nothing; the hold before the swap that makes the right order is the decision.

Every block the robot puts down lands at a pose drawn like the start poses (±1 cm, ±0.2 rad): a block placed on
the slot's centre would show that it had been moved, and with it how many swaps are done.

Where ours differs from RMBench's (docs/design.md, "Tasks"):
- one Panda instead of two arms (RMBench presses with the left arm and swaps with the right);
- a fixed yellow, purple and cyan instead of three random evenly spaced hues, and the right order drawn per
  episode instead of the hues' ranking (which a policy could in part read off the colours);
- at most two swaps instead of RMBench's tour of five through all six orders: the episode draws how many are
  needed (1 or 2) and the start order follows from the right one, so that an episode stays near cover_blocks'
  length with a wait of the M(n) window after every test;
- a lamp shows each test's verdict (RMBench's button gives none; its episode simply ends on success), and a
  press is the gripper entering the cap's zone (base.py) rather than RMBench's sprung button;
- a swap goes through a spot in front of the first block's slot (RMBench: beside it), and the verdict follows
  the instruction's order: a test counts only at the order the sequence has reached, a swap only as the next
  one of the sequence after a test, and any other press or order ends the count for good (`out_of_order`), so
  that the right order reached or tested out of turn is no success (RMBench checks the final order and a press).
"""
from __future__ import annotations

import itertools

import numpy as np

from pipeline.tasks import expert as ex
from pipeline.tasks.base import MemoryTaskEnv, Outcome, TABLE_TOP_Z

COLOURS = {"yellow": (0.95, 0.8, 0.1, 1), "purple": (0.6, 0.25, 0.8, 1), "cyan": (0.1, 0.75, 0.8, 1)}
COLOUR_NAMES = tuple(COLOURS)  # not red or green: those are the lamp's verdicts
ORDERS = tuple(itertools.permutations(range(len(COLOURS))))  # colour index per slot
SLOTS = ((0.08, 0.12), (0.08, 0.0), (0.08, -0.12))  # left, middle, right from the robot's view (+y is its left)
ASIDE = tuple((-0.06, y) for _, y in SLOTS)  # where a swap parks the first block, in front of its slot
PAIRS = ((1, 2), (0, 2))  # the instruction's swaps, in order (RMBench's first two): middle-right, left-right
PAIR_TRY = {(1, 2): 1, (0, 2): 2, (0, 1): 3}  # the choice: the tests a swap implies (left-middle: RMBench's third)
BUTTON = (-0.10, -0.26)
LAMP = (0.22, 0.0)  # far side of the table: no arm between it and either camera while it is lit
LAMP_OFF, LAMP_RIGHT, LAMP_WRONG = (0.2, 0.2, 0.2, 1), (0.1, 0.9, 0.2, 1), (0.9, 0.1, 0.1, 1)
LAMP_STEPS = 20  # the verdict shows for 1 s after a press, as press_button's count
JITTER = 0.01  # m, position noise of a block on its slot, at the start and wherever the robot puts it down
YAW = 0.2  # rad, yaw noise likewise
HALF = 0.02  # block half-size (m)
PAD = 0.004  # slot pad thickness (m)
SLOT_TOL = 0.03  # m, a block counts as on a slot with its centre this close to the slot's (slots 12 cm apart)
CARRY = 0.10  # m above the table for the eef while carrying: a carried block clears a standing one by 4 cm
MAX_TRIES = len(PAIRS)


def swapped(order, pair) -> tuple:
    """`order` (colour per slot) with the blocks on the two slots of `pair` exchanged."""
    out = list(order)
    out[pair[0]], out[pair[1]] = out[pair[1]], out[pair[0]]
    return tuple(out)


class BlocksRankingTry(MemoryTaskEnv):
    name = "blocks_ranking_try"
    instruction = ("Press the button to test the order of the blocks; while the lamp shows red, swap two blocks and "
                   "test again: first the middle and right ones, then the left and right ones.")
    tmc = "M(n)"
    horizon_steps = 1800  # the expert takes ~660 or ~1,300 steps (one swap or two), ~1,780 at --frame-stride 8
    stage_names = ("test_1", "swap_1", "test_2", "swap_2", "test_3")  # only the first 2 x tries + 1 apply
    memory_variable = "tries"
    n_choices = MAX_TRIES  # 1 or 2 orders tested before the swap that makes the right one

    def build_scene(self):
        for i, xy in enumerate(SLOTS):
            self.add_fixture(f"slot{i}", xy, (0.035, 0.035, PAD / 2), (0.45, 0.5, 0.6, 1))
        self.add_fixture("button", BUTTON, (0.025, 0.025, 0.012), (0.3, 0.3, 0.35, 1))
        self.add_fixture("lamp", LAMP, (0.025, 0.025, 0.004), LAMP_OFF, collide=False)
        for name, rgba in COLOURS.items():
            self.add_block(name, HALF, rgba)

    def sample_variant(self, rng):
        tries = int(rng.integers(1, MAX_TRIES + 1))
        right = int(rng.integers(len(ORDERS)))
        start = ORDERS[right]
        for pair in reversed(PAIRS[:tries]):  # undo the swaps the sequence will make
            start = swapped(start, pair)
        return {"right_order": right, "tries": tries, "start_order": list(start),
                "jitter": rng.uniform(-JITTER, JITTER, (len(SLOTS), 2)).tolist(),
                "yaw": rng.uniform(-YAW, YAW, len(SLOTS)).tolist(),
                # where, and at what yaw, each of the three moves of each swap puts its block: drawn like the start
                # poses, so that a block the robot has moved looks no different from one it has not
                "place_jitter": rng.uniform(-JITTER, JITTER, (MAX_TRIES, 3, 2)).tolist(),
                "place_yaw": rng.uniform(-YAW, YAW, (MAX_TRIES, 3)).tolist()}

    @classmethod
    def memory_values(cls):
        return tuple(range(1, MAX_TRIES + 1))

    def place_variant(self):
        v = self.variant
        for i, colour in enumerate(v["start_order"]):
            self.set_block_pose(COLOUR_NAMES[colour], np.array(SLOTS[i]) + v["jitter"][i], v["yaw"][i])
        self.set_rgba("lamp", LAMP_OFF)
        self.lamp_off_at = None  # the step the lamp goes dark again
        self.verdicts: list[bool] = []  # what the lamp showed at each press (True: green)
        self.last_order = tuple(v["start_order"])  # the last complete order on the slots
        self.test_steps: list[int] = []  # press steps of the tests that counted
        self.out_of_order = False  # whether the robot left the instruction's sequence (no stage counts after that)
        self.chosen = False  # whether a new order was made after `tries` tests
        self.swap_after = None  # the choice: the swap that made it, as PAIR_TRY reads it

    def sequence(self) -> list[tuple]:
        """The orders the instruction tests, in turn: the start order, then one swap of PAIRS further each time."""
        orders = [tuple(self.variant["start_order"])]
        for pair in PAIRS[:self.variant["tries"]]:
            orders.append(swapped(orders[-1], pair))
        return orders

    def order(self) -> tuple | None:
        """The colour on each slot, once every slot holds one block resting, released, on it (None otherwise)."""
        out = []
        for i in range(len(SLOTS)):
            on = [k for k, name in enumerate(COLOUR_NAMES) if self.block_on(name, f"slot{i}", tol=SLOT_TOL)]
            if len(on) != 1:
                return None
            out.append(on[0])
        return tuple(out)

    def on_step(self):
        if self.pressed_now("button"):
            right = self.order() == ORDERS[self.variant["right_order"]]
            self.verdicts.append(right)
            self.set_rgba("lamp", LAMP_RIGHT if right else LAMP_WRONG)
            self.lamp_off_at = self.step_count + LAMP_STEPS
        elif self.lamp_off_at is not None and self.step_count >= self.lamp_off_at:
            self.set_rgba("lamp", LAMP_OFF)
            self.lamp_off_at = None

    def update_stage(self):
        v, order, seq = self.variant, self.order(), self.sequence()
        changed = order is not None and order != self.last_order
        if changed and not self.chosen and len(self.test_steps) == v["tries"]:
            self.chosen = True  # the first new order after `tries` tests: the choice (None if three slots changed)
            self.swap_after = PAIR_TRY.get(tuple(i for i in range(len(SLOTS)) if order[i] != self.last_order[i]))
        if changed:
            self.last_order = order
        if self.out_of_order or self.stage == 2 * v["tries"] + 1:
            return
        # a stage counts only as the next step of the instruction's sequence (issue 28): a test (press) at the order
        # reached, then the next swap of the sequence; any other press or new order ends the count for good
        k, swapping = divmod(self.stage, 2)  # stage 2k: test k + 1 due; stage 2k + 1: swap k + 1 due
        if self.pressed_now("button"):
            if not swapping and order == seq[k]:
                self.test_steps.append(self.step_count)
                self.advance_stage()
            else:
                self.out_of_order = True
        elif changed:
            if swapping and order == seq[k + 1]:
                self.advance_stage()
            else:
                self.out_of_order = True

    def outcome(self):
        v = self.variant
        n = 2 * v["tries"] + 1
        return Outcome(success=self.stage == n and not self.out_of_order, stages_done=self.stage, n_stages=n,
                       choice=self.swap_after,
                       extra={"tests": len(self.test_steps), "verdicts": list(self.verdicts),
                              "out_of_order": self.out_of_order})

    def evidence_end(self):
        tries = self.variant["tries"]
        return self.test_steps[tries - 1] if len(self.test_steps) >= tries else None

    # --- expert -------------------------------------------------------------------------------------
    def _carry(self, c, block, xy, yaw, surface):
        """Pick `block` where it stands and put it down at (xy, yaw) on a surface `surface` m above the table."""
        pos = self.body_pos(block)
        yield from ex.move(c, [pos[0], pos[1], TABLE_TOP_Z + CARRY], ex.block_yaw(self.body_quat_xyzw(block)))
        yield from ex.move(c, pos, speed=ex.SLOW)  # down to the block's centre
        yield from ex.hold(c, ex.SETTLE)
        yield from ex.gripper(c, ex.GRIPPER_CLOSED)
        yield from ex.move(c, [pos[0], pos[1], TABLE_TOP_Z + CARRY], speed=ex.SLOW)
        yield from ex.move(c, [xy[0], xy[1], TABLE_TOP_Z + CARRY], yaw)
        yield from ex.move(c, [xy[0], xy[1], TABLE_TOP_Z + surface + HALF + 0.004], speed=ex.SLOW)
        yield from ex.hold(c, ex.SETTLE)
        yield from ex.gripper(c, ex.GRIPPER_OPEN)
        yield from ex.move(c, [xy[0], xy[1], TABLE_TOP_Z + CARRY], speed=ex.SLOW)

    def _swap(self, c, k):
        """Swap k of the sequence: the first block of PAIRS[k] aside, the second to its slot, the first to the
        second's slot, each put down at the pose drawn for that move."""
        v = self.variant
        a, b = PAIRS[k]
        first, second = (COLOUR_NAMES[self.last_order[i]] for i in (a, b))
        jit, yaw = np.array(v["place_jitter"][k]), v["place_yaw"][k]
        yield from self._carry(c, first, np.array(ASIDE[a]) + jit[0], yaw[0], surface=0.0)
        yield from self._carry(c, second, np.array(SLOTS[a]) + jit[1], yaw[1], surface=PAD)
        yield from self._carry(c, first, np.array(SLOTS[b]) + jit[2], yaw[2], surface=PAD)

    def expert(self):
        v = self.variant
        c = ex.Cursor(self)
        top, _ = self.button_zone("button")
        for k in range(v["tries"] + 1):
            if k:
                yield from self._swap(c, k - 1)
            yield from ex.press(c, top)
            if k == v["tries"]:
                break  # green
            # Red. The next swap depends on how many orders are tested, which must come from memory: hold above the
            # button until this press has left the local window at the M(n) input stride (docs/design.md, "Tasks"),
            # after every red test alike, so that the wait itself tells nothing; the last one is the decision.
            yield from ex.gripper(c, ex.GRIPPER_OPEN)
            yield from ex.hold(c, max(0, self.min_gap_steps() - (self.step_count - self.presses("button")[-1])))
            self.events.append((self.step_count, "decision" if k == v["tries"] - 1 else "recall_tries"))
        yield from ex.home(c, self)
