"""Contract tests for the task suite (docs/design.md, "Tasks"), run over every registered task (`TASK_NAMES`), so a
task added to the registry is covered without touching this file:

- the scripted expert succeeds (no cameras: the expert and the success check do not need them);
- demonstrations are deterministic given the seed: seed 0, run in an env that ran seed 1 before, matches what
  `dimwam collect` recorded for seed 0 in a fresh worker env with cameras on (no state leaks across resets,
  rendering does not perturb the simulation), and rerunning a seed in the same process is bit for bit;
- replaying the recorded actions open-loop from the seed reproduces success and the final simulator state;
- the memory evidence ends more than one default local window before the decision point (30 frames x stride 4
  = 120 control steps for M(1) tasks, twice that for M(n) tasks, which the model sees at input stride 2), so
  every episode tests memory (press_twice, the paper's ceiling-effect task, declares the opposite,
  `evidence_in_window`, and is checked for it);
- one instruction per task, the same for every value of the memory variable.

The slow tier runs 100 seeds per task (>= 95% success, evidence outside the window in every episode).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.collect import STORE_NAME
from pipeline.episode import ExpertDriver, replay_actions, run_episode
from pipeline.tasks import TASK_NAMES, make_task, task_class
from pipeline.store import EpisodeStore
from pipeline.tasks.base import DEFAULT_WINDOW, TMC_STRIDE, EnvConfig

FAST_SEEDS = (1, 0)  # seed 0 runs second, in an env that already ran seed 1; `collected` holds seed 0
WINDOW_FRAMES, FRAME_STRIDE = 30, 4  # the default local window of the issue: 30 frames, one per 4 control steps
WINDOW_STEPS = WINDOW_FRAMES * FRAME_STRIDE  # = 120 control steps at input stride 1


def window_steps(name):
    """The control steps the default window spans for this task: M(n) tasks are trained at input stride 2."""
    return WINDOW_STEPS * {"M(1)": 1, "M(n)": 2}[task_class(name).tmc]


def _expert(env, seed):
    """One camera-less expert episode and the full simulator state (qpos: robot and objects) at its end."""
    rec = run_episode(env, seed, ExpertDriver(), render=False)
    return rec, np.array(env.sim.data.qpos)


# tasks whose contract tests below run in the slow tier only (the default tier's ~10 min budget on 2 cores):
# battery_try's two expert episodes (seeds 1 and 0: two and three turns, ~2,650 steps) and its replay took 325 s
# beside two trainings (~28 s of CPU); test_collect and a wrong-behaviour check still run it in the default tier
# find_blue_block (~620 steps), line_swap and triangle_swap (~1,000 steps each) likewise (session 22): their
# wrong-behaviour checks below stay in the default tier
SLOW_CONTRACT = ("battery_try", "find_blue_block", "line_swap", "triangle_swap")


@pytest.fixture(scope="module", params=[pytest.param(n, marks=pytest.mark.slow if n in SLOW_CONTRACT else ())
                                        for n in TASK_NAMES])
def runs(request):
    """Per task: one env and the expert episodes of FAST_SEEDS, run back to back in that env."""
    env = make_task(request.param)
    recs, qpos = {}, {}
    for s in FAST_SEEDS:
        recs[s], qpos[s] = _expert(env, s)
    yield SimpleNamespace(name=request.param, env=env, recs=recs, qpos=qpos)
    env.close()


def test_window_defaults_are_the_issues():
    """The gap test below is only meaningful if the library's defaults are the 30 x 4 of the issue, and the
    tasks' strides per memory category are the ones the model is trained at (the paper's 1 and 2)."""
    from dimwam.config import DataConfig, get_preset

    assert DEFAULT_WINDOW == WINDOW_FRAMES and EnvConfig().frame_stride == FRAME_STRIDE
    assert TMC_STRIDE == {"M(1)": 1, "M(n)": 2}
    for preset in ("default", "paper"):
        data: DataConfig = get_preset(preset).data
        assert {tmc: data.stride(tmc) for tmc in TMC_STRIDE} == TMC_STRIDE, preset


def test_expert_succeeds_without_cameras(runs):
    for seed, rec in runs.recs.items():
        info = rec.info
        assert info["success"], f"{runs.name} seed {seed}: expert failed at stage {info['stages_done']}/{info['n_stages']}"
        assert info["stages_done"] == info["n_stages"]
        assert 0 < info["n_steps"] <= runs.env.horizon_steps
        assert info["n_frames"] == 0 and len(rec.frames["frame_step"]) == 0  # render=False renders nothing
        assert rec.steps["action"].shape == (info["n_steps"], 8)
        assert np.all(np.isfinite(rec.steps["action"]))
        # the task's own verdict details, in the metadata beside success (e.g. why a rollout failed)
        details = {"observe_and_pick_up": {"moved_early": False}}.get(runs.name)
        keys = {"rearrange_blocks": {"presses"}, "swap_blocks": {"stacked", "presses"},
                "cover_blocks": {"lift_order", "out_of_order"}, "find_blue_block": {"lift_order", "out_of_order"},
                "line_swap": {"stacked", "presses", "out_of_order"},
                "triangle_swap": {"stacked", "presses", "out_of_order"},
                "battery_try": {"out_of_order"},
                "blocks_ranking_try": {"tests", "verdicts", "out_of_order"}}.get(runs.name, set(details or ()))
        assert set(info["outcome_details"]) == keys and (details is None or info["outcome_details"] == details)
        assert set(np.unique(rec.steps["action"][:, 7])) <= {-1.0, 1.0}  # binary gripper (paper action space)


def test_evidence_ends_outside_the_local_window(runs):
    for seed, rec in runs.recs.items():
        info = rec.info
        start, end = info["evidence"]
        decision = info["decision_step"]
        assert decision is not None, f"{runs.name} seed {seed}: no decision step in the metadata"
        assert 0 <= start < end <= decision < info["n_steps"], (start, end, decision, info["n_steps"])
        gap = window_steps(runs.name)
        if task_class(runs.name).evidence_in_window:  # press_twice: inside on purpose (the paper's ceiling effect)
            assert decision - end < gap, f"{runs.name} seed {seed}: evidence [{start}, {end}) left the window"
            continue
        assert decision - end > gap, f"{runs.name} seed {seed}: evidence [{start}, {end}) is within " \
                                     f"{gap} steps of the decision at {decision}"


def test_same_seed_same_actions(runs):
    """Seed 1 again, in the env that ran seed 0 since: bit-identical (the first 80 steps, to keep it cheap;
    the whole episode is compared below against the collected one)."""
    seed, n = FAST_SEEDS[0], 80
    rec = run_episode(runs.env, seed, ExpertDriver(), render=False, max_steps=n)
    first = runs.recs[seed]
    assert rec.info["n_steps"] == n
    np.testing.assert_array_equal(rec.steps["action"], first.steps["action"][:n])
    np.testing.assert_array_equal(rec.steps["joint_pos"], first.steps["joint_pos"][:n])
    assert rec.info["variant"] == first.info["variant"]


def test_same_seed_same_actions_as_collected(runs, collected):
    """Seed 0 here (after seed 1, no cameras) == seed 0 as `dimwam collect` recorded it (a fresh worker env,
    cameras on), over the whole episode.
    Not bit for bit: workers pin OMP_NUM_THREADS=1 and a different BLAS thread count changes the IK's last
    bits (observe_and_pick_up: 7e-16 at most over a whole episode), so compare to well below float32 noise."""
    store = EpisodeStore.open(collected / STORE_NAME)
    [i] = [i for i, info in enumerate(store.infos()) if info["task"] == runs.name and info["seed"] == 0]
    stored, rec = store.episode(i), runs.recs[0]
    assert stored["action"].shape == rec.steps["action"].shape
    np.testing.assert_allclose(rec.steps["action"], stored["action"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(rec.steps["joint_pos"], stored["joint_pos"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(rec.steps["stage"], stored["stage"])
    assert rec.info["variant"] == stored["info"]["variant"]


def test_different_seeds_differ(runs):
    """Determinism must not come from ignoring the seed."""
    a, b = (runs.recs[s].steps["action"] for s in FAST_SEEDS)
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_open_loop_replay_reproduces_the_episode(runs):
    ok = [s for s in FAST_SEEDS if runs.recs[s].info["success"]]
    if not ok:
        pytest.skip(f"{runs.name}: no successful expert episode to replay (test_expert_succeeds_* fails)")
    seed = ok[0]
    rec = runs.recs[seed]
    replay = replay_actions(runs.env, seed, rec.steps["action"])
    assert replay.info["success"]
    assert replay.info["n_steps"] == rec.info["n_steps"]
    np.testing.assert_array_equal(replay.steps["stage"], rec.steps["stage"])  # same stage at every step
    # the stored actions are float32 (the expert's are float64): measured final-state error ~3e-8
    np.testing.assert_allclose(np.array(runs.env.sim.data.qpos), runs.qpos[seed], rtol=0, atol=1e-5)
    np.testing.assert_allclose(replay.steps["joint_pos"], rec.steps["joint_pos"], rtol=0, atol=1e-5)


def test_one_instruction_for_every_variant(runs):
    """The instruction is one class-level string; over 16 seeds the memory variable takes several values while
    the env's instruction stays that string (it cannot leak the answer)."""
    cls, env = task_class(runs.name), runs.env
    assert isinstance(cls.instruction, str) and cls.instruction.strip()
    assert cls.memory_variable and cls.n_choices >= 2
    values = set()
    for seed in range(16):
        env.reset_episode(seed)
        mem = env.memory_info()
        values.add(repr(mem["value"]))
        assert env.instruction == cls.instruction
        assert mem["memory_variable"] == cls.memory_variable
        assert mem["chance"] == pytest.approx(1.0 / cls.n_choices)
    if len(cls.memory_values()) == 1:  # press_twice: what is remembered is progress (one press made), not a
        assert values == {repr(cls.memory_values()[0])}  # per-episode value; the seed varies the scene only
        return
    assert len(values) >= 2, f"{runs.name}: 16 seeds gave only the memory value(s) {values}"


def test_value_for_seed_is_the_episodes_memory_value(runs):
    """`value_for_seed` (what `collect --balance` chooses seeds by) reads, without a simulator, the value that
    resetting the env to that seed gives, and it is one of `memory_values()`; over 24 seeds every value occurs."""
    cls, env = task_class(runs.name), runs.env
    seen = set()
    for seed in range(24):
        env.reset_episode(seed)
        assert cls.value_for_seed(seed) == env.memory_value(), f"{runs.name} seed {seed}"
        assert env.memory_value() in cls.memory_values()
        seen.add(env.memory_value())
    assert seen == set(cls.memory_values()), (runs.name, seen)


def test_instruction_in_episode_info_is_the_same(runs):
    assert {rec.info["instruction"] for rec in runs.recs.values()} == {task_class(runs.name).instruction}


@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n == "observe_and_pick_up" else pytest.mark.slow)
                                  for n in TASK_NAMES if not task_class(n).evidence_in_window])
def test_the_evidence_gap_follows_a_non_default_frame_stride(name):
    """At --frame-stride 8 the model's window spans twice the control steps: the expert must wait out that window
    (its gap comes from the env's own stride, not the default 4), and still succeed within the horizon."""
    env = make_task(name, EnvConfig(frame_stride=8))
    try:
        info = run_episode(env, 0, ExpertDriver(), render=False).info
    finally:
        env.close()
    gap = WINDOW_FRAMES * 8 * TMC_STRIDE[task_class(name).tmc]
    assert env.min_gap_steps() > gap and info["success"]
    assert info["decision_step"] - info["evidence"][1] > gap, info


@pytest.mark.slow
@pytest.mark.parametrize("name", TASK_NAMES)
def test_expert_100_seeds(name):
    """>= 95% expert success over seeds 0..99, and the evidence outside the window in every episode."""
    env = make_task(name)
    wins, gaps = 0, []
    for seed in range(100):
        info = run_episode(env, seed, ExpertDriver(), render=False).info
        wins += info["success"]
        assert info["decision_step"] is not None, f"{name} seed {seed}: no decision step"
        gaps.append(info["decision_step"] - info["evidence"][1])
    env.close()
    assert wins >= 95, f"{name}: expert succeeded on {wins}/100 seeds"
    if task_class(name).evidence_in_window:  # press_twice: inside in every episode, as designed
        assert max(gaps) < window_steps(name), f"{name}: largest evidence-to-decision gap {max(gaps)} steps"
        return
    assert min(gaps) > window_steps(name), f"{name}: smallest evidence-to-decision gap {min(gaps)} steps"


def _scripted(name, moves):
    """One camera-less episode of task `name` whose expert makes `moves(env, cursor)` and only then goes home:
    (the episode's info, the env after it). The caller closes the env."""
    from pipeline.tasks import expert as ex

    env = make_task(name)

    def expert():
        c = ex.Cursor(env)
        yield from moves(env, c)
        yield from ex.gripper(c, ex.GRIPPER_OPEN)
        yield from ex.home(c, env)

    env.expert = expert
    return run_episode(env, 3, ExpertDriver(), render=False).info, env


def _out_of_order(name, moves):
    """`_scripted` with the button pressed after `moves`; the press itself must register."""
    from pipeline.tasks import expert as ex

    def then_press(env, c):
        yield from moves(env, c)
        yield from ex.press(c, env.button_zone("button")[0])

    info, env = _scripted(name, then_press)
    assert info["events"] and info["events"][-1][1] == "press:button"  # the press itself registered
    return info, env


def test_put_back_block_counts_its_stages_only_in_the_instructions_order():
    """A rollout once put the block back before its press registered and was credited (issue 28): centre, back on
    its start mat, then the press. The press counts only with the block at the centre, so that is one stage."""
    from pipeline.tasks import expert as ex
    from pipeline.tasks.put_back_block import CENTRE, HALF, MATS

    def moves(env, c):
        yield from ex.pick(c, env.body_pos("block")[:2], HALF, env.variant["yaw"])
        yield from ex.place(c, CENTRE, HALF, surface=0.004)
        yield from ex.pick(c, env.body_pos("block")[:2], HALF, 0.0)
        yield from ex.place(c, MATS[env.variant["start_mat"]], HALF, surface=0.004)

    info, env = _out_of_order("put_back_block", moves)
    assert env.mat_under_block() == env.variant["start_mat"]
    assert info["stages_done"] == 1 and not info["success"]
    env.close()


def test_rearrange_blocks_counts_the_press_only_before_the_block_goes_to_the_middle():
    """The same hole as put_back_block's (issue 28): first move, then the block from the start mat to the middle,
    then the press. The press counts only while that block is still on its mat, so that is one stage."""
    from pipeline.tasks import expert as ex
    from pipeline.tasks.rearrange_blocks import HALF, MATS, MIDDLE

    def moves(env, c):
        for block, target in (("moved", MATS[env.empty_mat]), ("first", MIDDLE)):
            yield from ex.pick(c, env.body_pos(block)[:2], HALF, ex.block_yaw(env.body_quat_xyzw(block)))
            yield from ex.place(c, target, HALF, surface=0.004)

    info, env = _out_of_order("rearrange_blocks", moves)
    assert env.block_on("first", "middle") and env.block_on("moved", f"mat{env.empty_mat}")
    assert info["stages_done"] == 1 and not info["success"]
    env.close()


def test_swap_blocks_counts_the_press_only_after_the_swap():
    """Audit of issue 28's hole: the press after the first move, then the rest of the swap, no press after it. The
    instruction says swap, then press; stage 4 needs a press after the swap, so this is three stages and a failure."""
    from pipeline.tasks import expert as ex

    def moves(env, c):
        v = env.variant
        for k, (block, pad) in enumerate((("red", v["free_pad"]), ("blue", v["red_pad"]), ("red", v["blue_pad"]))):
            yield from env._move(c, k, block, pad)
            if k == 0:
                yield from ex.press(c, env.button_zone("button")[0])
                yield from ex.gripper(c, ex.GRIPPER_OPEN)  # a press closes the gripper

    info, env = _scripted("swap_blocks", moves)
    v = env.variant
    assert env.layout() == (v["blue_pad"], v["red_pad"])  # swapped
    assert [e for _, e in info["events"]].count("press:button") == 1
    assert info["stages_done"] == 3 and not info["success"]
    env.close()


def test_press_button_counts_red_presses_only_before_the_green_one():
    """Audit of issue 28's hole: green (confirm) first, then red as many times as the lamps showed. Only red presses
    before the confirm count, so nothing is done."""
    from pipeline.tasks import expert as ex

    def moves(env, c):
        yield from ex.press(c, env.button_zone("button_green")[0])
        for _ in range(env.variant["count"]):
            yield from ex.press(c, env.button_zone("button_red")[0])

    info, env = _scripted("press_button", moves)
    assert len(env.presses("button_red")) == env.variant["count"] and env.presses("button_green")
    assert info["stages_done"] == 0 and not info["success"]
    env.close()


def test_observe_and_pick_up_fails_a_pick_made_while_the_target_is_shown():
    """Audit of issue 28's hole: the right block, picked and lifted before the cue is gone (watch, *then* pick up).
    It is flagged as moved early, and the stage of watching is never done."""
    from pipeline.tasks import expert as ex
    from pipeline.tasks.observe_and_pick_up import HALF, TABLE_TOP_Z

    def moves(env, c):
        name = f"cand{env.variant['target_slot']}"
        yield from ex.pick(c, env.body_pos(name)[:2], HALF, ex.block_yaw(env.body_quat_xyzw(name)))
        yield from ex.move(c, [c.pos[0], c.pos[1], TABLE_TOP_Z + 0.2], speed=ex.SLOW)

    info, env = _scripted("observe_and_pick_up", moves)
    assert env.first_lifted == env.variant["target_slot"]  # the right block
    assert info["outcome_details"]["moved_early"] and info["stages_done"] == 0 and not info["success"]
    env.close()


def _carry(env, c, block, xy, yaw, surface=0.0):
    """swap_T: pick `block` where it lies and put it down at (xy, yaw)."""
    from pipeline.tasks import expert as ex
    from pipeline.tasks.swap_T import HALF

    yield from env._pick(c, block)
    yield from ex.place(c, xy, HALF, surface=surface, yaw=yaw)


def test_swap_T_counts_its_stages_only_in_the_instructions_order():
    """Issue 28's hole, in swap_T: blue onto the free mat first, then red to blue's start pose, then blue to red's.
    The end state is the swap RMBench's check credits, but the instruction says red first: nothing is done."""
    def moves(env, c):
        v = env.variant
        yield from _carry(env, c, "blue", v["park_xy"], v["park_yaw"], surface=0.004)
        yield from _carry(env, c, "red", v["start_xy"]["blue"], v["start_yaw"]["blue"])
        yield from _carry(env, c, "blue", v["start_xy"]["red"], v["start_yaw"]["red"])

    info, env = _scripted("swap_T", moves)
    assert env.at_start_pose_of("blue", "red") and env.at_start_pose_of("red", "blue")  # swapped all the same
    assert info["stages_done"] == 0 and not info["success"]
    env.close()


def test_swap_T_fails_blue_put_down_at_the_wrong_heading():
    """The memory-dependent choice gone wrong: red parked, blue put down in red's place at the next of the four
    headings, red to blue's start pose. One stage done, a failure, and the choice reads the heading blue got."""
    from pipeline.tasks.swap_T import HEADINGS

    wrong = {}

    def moves(env, c):
        v = env.variant
        wrong["heading"] = (v["red_heading"] + 1) % len(HEADINGS)
        yield from _carry(env, c, "red", v["park_xy"], v["park_yaw"], surface=0.004)
        yield from _carry(env, c, "blue", v["start_xy"]["red"], HEADINGS[wrong["heading"]])
        yield from _carry(env, c, "red", v["start_xy"]["blue"], v["start_yaw"]["blue"])

    info, env = _scripted("swap_T", moves)
    assert env.at_start_pose_of("red", "blue")  # the last move itself was right
    assert info["choice"] == wrong["heading"] != info["value"]
    assert info["stages_done"] == 1 and not info["success"]
    env.close()


def _cover(env, c, slot):
    """cover_blocks: put the cover in front of block `slot` over it."""
    from pipeline.tasks import expert as ex

    block = f"block{slot}"
    yield from env._take(c, f"cover{slot}")
    yield from env._put(c, env.body_pos(block)[:2], ex.block_yaw(env.body_quat_xyzw(block)))


def _uncover(env, c, slot):
    """cover_blocks: lift the cover off block `slot` and put it back on its spot."""
    from pipeline.tasks.cover_blocks import SPOTS

    v = env.variant
    yield from env._take(c, f"cover{slot}")
    yield from env._put(c, SPOTS[slot] + np.array(v["jitter"][1][slot]), v["yaw"][1][slot])


def test_cover_blocks_fails_uncovering_in_the_wrong_order():
    """The memory-dependent choice gone wrong: all three covered left to right, then green's cover lifted first,
    red's second, blue's last. Every block ends uncovered, but only the covering counts (three stages), and the
    choice reads the order the lifts implied: green's cover taken for red's."""
    from pipeline.tasks.cover_blocks import ORDERS

    def moves(env, c):
        for slot in range(3):
            yield from _cover(env, c, slot)
        red, green, blue = env.uncover_order()
        for slot in (green, red, blue):
            yield from _uncover(env, c, slot)

    info, env = _scripted("cover_blocks", moves)
    red, green, blue = env.uncover_order()
    assert env.uncovered() == {0, 1, 2}  # every cover off all the same
    assert info["outcome_details"] == {"lift_order": [green, red, blue], "out_of_order": True}
    implied = [2, 2, 2]
    implied[green], implied[red] = 0, 1
    assert info["choice"] == ORDERS.index(tuple(implied)) != info["value"]
    assert info["stages_done"] == 3 and not info["success"]
    env.close()


def test_cover_blocks_counts_its_stages_only_in_the_instructions_order():
    """Issue 28's hole, in cover_blocks: the blocks covered right to left, then uncovered red, green, blue. The
    uncovering is right and the end state is a success's, but the instruction says left to right: nothing is done."""
    def moves(env, c):
        for slot in (2, 1, 0):
            yield from _cover(env, c, slot)
        for slot in env.uncover_order():
            yield from _uncover(env, c, slot)

    info, env = _scripted("cover_blocks", moves)
    assert env.uncovered() == {0, 1, 2} and info["choice"] == info["value"]  # the right colour order
    assert info["outcome_details"]["out_of_order"] and info["stages_done"] == 0 and not info["success"]
    env.close()



def test_find_blue_block_fails_a_wrong_cover_lifted_first():
    """find_blue_block (cover_blocks' scene, one uncovering): all three covered left to right, then a cover that
    does not hide blue lifted and put back on its spot. The covering counts (three stages); the choice is that
    cover, not blue's; no success, and the count ends there (a lift out of the instruction's path)."""
    def moves(env, c):
        for slot in range(3):
            yield from _cover(env, c, slot)
        yield from _uncover(env, c, (env.variant["blue_slot"] + 1) % 3)

    info, env = _scripted("find_blue_block", moves)
    wrong = (env.variant["blue_slot"] + 1) % 3
    assert info["choice"] == wrong != info["value"] == env.variant["blue_slot"]
    assert info["outcome_details"] == {"lift_order": [wrong], "out_of_order": True}
    assert info["stages_done"] == 3 and not info["success"]
    env.close()

@pytest.mark.slow  # the default tier's time budget (~10 min on 2 cores)
def test_cover_blocks_does_not_credit_a_wrong_cover_put_back():
    """RMBench fails any lift out of order: a wrong cover (green's) lifted and put back over its block, then the
    right order. The later stages would hold, but a stage counts only while every lift was in order: three stages."""
    from pipeline.tasks import expert as ex

    def moves(env, c):
        for slot in range(3):
            yield from _cover(env, c, slot)
        red, green, blue = env.uncover_order()
        yield from env._take(c, f"cover{green}")
        block = f"block{green}"
        yield from env._put(c, env.body_pos(block)[:2], ex.block_yaw(env.body_quat_xyzw(block)))
        for slot in (red, green, blue):
            yield from _uncover(env, c, slot)

    info, env = _scripted("cover_blocks", moves)
    red, green, blue = env.uncover_order()
    assert info["outcome_details"]["lift_order"] == [green, red, blue] and env.uncovered() == {0, 1, 2}
    assert info["stages_done"] == 3 and not info["success"]
    env.close()


def _test_order(env, c):
    """blocks_ranking_try: press the button (a test) and open the gripper the press closed."""
    from pipeline.tasks import expert as ex

    yield from ex.press(c, env.button_zone("button")[0])
    yield from ex.gripper(c, ex.GRIPPER_OPEN)


@pytest.mark.slow  # the default tier's budget: its heaviest wrong-behaviour check (~770 steps; 92 s beside trainings)
def test_blocks_ranking_try_fails_the_swap_of_the_other_count():
    """The memory-dependent choice gone wrong: the orders tested and swapped as the sequence says up to the last red
    test, then the swap that follows the other count of tests (seed 3 has two: middle-right again, which undoes the
    first swap and brings back the order already tested), and a test. Only the steps before the wrong swap count,
    the lamp shows red, and the choice reads the count the swap implied."""
    from pipeline.tasks.blocks_ranking_try import ORDERS, PAIRS, swapped

    MAX = len(PAIRS)

    def moves(env, c):
        tries = env.variant["tries"]
        for k in range(tries):
            yield from _test_order(env, c)
            if k < tries - 1:
                yield from env._swap(c, k)
        yield from env._swap(c, MAX - tries)  # PAIRS[0] after two tests, PAIRS[1] after one
        yield from _test_order(env, c)

    info, env = _scripted("blocks_ranking_try", moves)
    tries = info["value"]
    assert tries == env.variant["tries"] == 2  # seed 3: the undo is the wrong swap
    assert env.order() == swapped(env.sequence()[tries - 1], PAIRS[MAX - tries]) == env.sequence()[0]
    assert env.order() != ORDERS[env.variant["right_order"]]
    assert info["outcome_details"] == {"tests": tries, "verdicts": [False] * (tries + 1), "out_of_order": True}
    assert info["choice"] == MAX + 1 - tries != tries
    assert info["stages_done"] == 2 * tries - 1 and not info["success"]
    env.close()


def test_blocks_ranking_try_counts_its_stages_only_in_the_instructions_order():
    """Issue 28's hole, in blocks_ranking_try: both swaps of the sequence made without testing first, then one test.
    The order is the right one and the lamp shows green, but the instruction says test, then swap: nothing is done."""
    from pipeline.tasks.blocks_ranking_try import ORDERS

    def moves(env, c):
        for k in range(env.variant["tries"]):
            yield from env._swap(c, k)
        yield from _test_order(env, c)

    info, env = _scripted("blocks_ranking_try", moves)
    assert env.order() == ORDERS[env.variant["right_order"]]
    assert info["outcome_details"] == {"tests": 0, "verdicts": [True], "out_of_order": True}
    assert info["stages_done"] == 0 and not info["success"] and info["choice"] is None
    env.close()


def _batteries_in(env, c):
    """battery_try: both batteries into the holder, as the expert puts them (the first, always failed, try)."""
    for slot in range(2):
        yield from env._insert(c, slot)


def test_battery_try_counts_its_turns_only_in_the_instructions_order():
    """Issue 28's hole, in battery_try: both batteries in, then the right one turned first. Seed 3's right
    combination is (0, 1), the right battery turned round, so the holder holds it and the dashboard lights green;
    but the instruction turns the left one first: only the filling counts."""
    from pipeline.tasks.battery_try import DASH_RIGHT, TRIES

    def moves(env, c):
        yield from _batteries_in(env, c)
        yield from env._turn(c, 1)

    info, env = _scripted("battery_try", moves)
    assert info["value"] == 3 and env.combination() == TRIES[3] == env.right()  # the right combination ...
    for g in env.geom_ids["dashboard"]:  # ... and the dashboard is green
        np.testing.assert_allclose(env.sim.model.geom_rgba[g], DASH_RIGHT)
    assert info["choice"] == info["value"] and info["outcome_details"] == {"out_of_order": True}
    assert info["stages_done"] == 1 and not info["success"]
    env.close()


@pytest.mark.slow  # the default tier's budget: the heavier of battery_try's two (~720 steps; 79 s beside trainings)
def test_battery_try_fails_turning_the_same_battery_twice():
    """The memory-dependent choice gone wrong, as a policy that cannot tell how many tries failed makes it: both
    in, the left battery turned (a failed try), then the left one again instead of the right. The holder is back at
    the first combination: the count stops after the first turn, and the choice reads the combination it stopped at."""
    def moves(env, c):
        yield from _batteries_in(env, c)
        yield from env._turn(c, 0)
        yield from env._turn(c, 0)

    info, env = _scripted("battery_try", moves)
    assert env.combination() == (0, 0) and info["choice"] == 0 != info["value"]
    assert info["outcome_details"] == {"out_of_order": True}
    assert info["stages_done"] == 2 and not info["success"]
    env.close()


def test_press_twice_fails_a_third_press_and_an_early_confirm():
    """press_twice: three red presses then green is the wrong count (choice 3, stage 2 of 3); green after one red
    press confirms too early (choice 1); neither is a success."""
    from pipeline.tasks import expert as ex

    def presses(k):
        def moves(env, c):
            red, green = env.button_zone("button_red")[0], env.button_zone("button_green")[0]
            for _ in range(k):
                yield from ex.press(c, red)
            yield from ex.press(c, green)
        return moves

    for k, done in ((3, 2), (1, 1)):
        info, env = _scripted("press_twice", presses(k))
        env.close()
        assert (info["success"], info["choice"], info["stages_done"], info["n_stages"]) == (False, k, done, 3), info
        assert [e for _, e in info["events"]].count("press:button_red") == k


def _swap_moves(env, c, moves):
    """line_swap / triangle_swap: (block, pad) moves with the expert's primitive and poses."""
    for k, (block, pad) in enumerate(moves):
        yield from env._move(c, k, block, pad)


def test_line_swap_fails_a_press_after_the_first_swap():
    """The memory-dependent choice gone wrong: the blocks swapped once (three moves, a legal swapped layout) and
    the button pressed, as if the swap back were done. Three stages; the choice is the layout at the press (the
    swapped one, declared the start), not the start layout."""
    from pipeline.tasks import expert as ex
    from pipeline.tasks.swap_blocks import LAYOUTS

    def moves(env, c):
        v = env.variant
        yield from _swap_moves(env, c, [("red", v["free_pad"]), ("blue", v["red_pad"]), ("red", v["blue_pad"])])
        yield from ex.press(c, env.button_zone("button")[0])

    info, env = _scripted("line_swap", moves)
    v = env.variant
    assert info["choice"] == LAYOUTS.index((v["blue_pad"], v["red_pad"])) != info["value"] == v["layout"]
    assert info["stages_done"] == 3 and not info["success"] and info["outcome_details"]["presses"] == 1
    env.close()


@pytest.mark.slow  # the default tier's budget (~1,000 steps)
def test_triangle_swap_counts_its_stages_only_in_the_instructions_order():
    """Issue 28's hole, in triangle_swap: red to the free pad and straight back to its start (a layout off the
    instruction's path), then the six moves and the press. The blocks end where a success leaves them, but the
    count stopped at one stage."""
    from pipeline.tasks import expert as ex

    def moves(env, c):
        v = env.variant
        r, b, f = v["red_pad"], v["blue_pad"], v["free_pad"]
        yield from _swap_moves(env, c, [("red", f), ("red", r)])
        yield from _swap_moves(env, c, [("red", f), ("blue", r), ("red", b), ("red", f), ("blue", b), ("red", r)])
        yield from ex.press(c, env.button_zone("button")[0])

    info, env = _scripted("triangle_swap", moves)
    v = env.variant
    assert env.layout() == (v["red_pad"], v["blue_pad"]) and info["choice"] == info["value"]  # a success's end
    assert info["outcome_details"]["out_of_order"] and info["stages_done"] == 1 and not info["success"]
    env.close()
