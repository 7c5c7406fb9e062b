"""The `dimwam` command line: the commands it exposes, their `--help`, and bad inputs.

Every bad input must give exactly one line on stderr starting with `error:`, a non-zero exit, no traceback,
and must not touch what was already committed. All of these fail before any simulation starts, so each
subprocess costs only the interpreter start-up.
"""
from __future__ import annotations

import json
from collections import Counter
import os
import shutil

import pytest
import typer

from pipeline.collect import BAGS_NAME, STORE_NAME
from pipeline.errors import DimwamError
from pipeline.seeds import EVAL_SEED_BASE, balanced_seeds
from pipeline.store import EpisodeStore
from pipeline.tasks import TASK_NAMES
from stages.cli import COMMANDS, app

WIDE = {"COLUMNS": "200"}  # no wrapping inside rich's help boxes


# --- commands and help ------------------------------------------------------------------------------------

def test_app_exposes_exactly_the_documented_commands():
    group = typer.main.get_command(app)
    assert sorted(group.commands) == sorted(COMMANDS)


def test_packages_export_their_public_names_without_importing_torch_first():
    """`dimwam.WorldActionModel`, `pipeline.EpisodeStore`, `stages.app`, ... resolve; importing the observation
    settings (what the simulator workers import) loads no torch (a fresh interpreter)."""
    import subprocess
    import sys

    code = ("import sys, dimwam.observation, dimwam, pipeline, stages; assert 'torch' not in sys.modules; "
            "[getattr(p, n) for p in (dimwam, pipeline, stages) for n in p.__all__]; "
            "assert dimwam.WorldActionModel.__module__ == 'dimwam.wam' and stages.app is not None")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_help_lists_every_command(cli):
    proc = cli("--help", env=WIDE)
    assert proc.returncode == 0, proc.stderr
    for name in COMMANDS:
        assert f" {name} " in proc.stdout, f"`dimwam --help` does not list {name}"


def test_no_arguments_shows_help(cli):
    proc = cli()
    assert "collect" in proc.stdout + proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("name", COMMANDS)
def test_command_help_says_what_it_reads_and_writes(cli, name):
    proc = cli(name, "--help", env=WIDE)
    assert proc.returncode == 0, proc.stderr
    assert "Reads" in proc.stdout and "Writes" in proc.stdout, f"`dimwam {name} --help`:\n{proc.stdout}"


# --- collect: bad inputs ----------------------------------------------------------------------------------

def _collect(cli, out, *extra, task="put_back_block", n=1):
    return cli("collect", "--task", task, "-n", n, "--out", out, "--workers", 0, *extra)


def test_unknown_task_lists_the_valid_ones(cli, user_error, tmp_path):
    line = user_error(_collect(cli, tmp_path / "o", task="put_back_blok"), "put_back_blok", "did you mean put_back_block")
    for name in TASK_NAMES:
        assert name in line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("n", [0, -3])
def test_episodes_must_be_positive(cli, user_error, tmp_path, n):
    user_error(_collect(cli, tmp_path / "o", n=n), "--episodes", str(n))
    assert not (tmp_path / "o").exists()


def test_seeds_in_the_evaluation_range_are_refused(cli, user_error, tmp_path):
    user_error(_collect(cli, tmp_path / "o", "--seed", EVAL_SEED_BASE - 1, n=5), f"{EVAL_SEED_BASE:d}", "evaluation")
    user_error(_collect(cli, tmp_path / "o", "--seed", EVAL_SEED_BASE), "evaluation")
    assert not (tmp_path / "o").exists()


def test_balanced_seeds_split_the_answers_evenly():
    """n // k seeds per value (one more for the first n % k values), taken in seed order from --seed, the
    same list every time; ranks shard it without overlap; a range without enough seeds of a value is refused."""
    value_of = lambda s: (s * 7 + s // 3) % 3  # noqa: E731 - a lopsided stand-in for a task's draw
    seeds = balanced_seeds(11, 5, value_of, (0, 1, 2))
    assert seeds == sorted(seeds) and seeds[0] >= 5 and len(set(seeds)) == 11
    assert sorted(Counter(map(value_of, seeds)).values()) == [3, 4, 4]
    assert [value_of(s) for s in seeds].count(2) == 3  # the last value gets the short share
    assert balanced_seeds(11, 5, value_of, (0, 1, 2)) == seeds
    shards = [balanced_seeds(11, 5, value_of, (0, 1, 2), rank=r, world=3) for r in range(3)]
    assert sorted(sum(shards, [])) == seeds
    with pytest.raises(DimwamError, match="ran out of demonstration seeds"):
        balanced_seeds(2, EVAL_SEED_BASE - 5, lambda s: 0, (0, 1))
    with pytest.raises(DimwamError, match="not one of"):
        balanced_seeds(2, 0, lambda s: 7, (0, 1))


@pytest.mark.slow  # the default tier's time budget (~10 min on 2 cores)
def test_balanced_collection_holds_each_answer_equally(cli, user_error, tmp_path):
    """`collect --balance` on rearrange_blocks: two episodes, one per mat, from the first seeds that give each;
    the dataset records the choice, and resuming it without --balance is refused with nothing lost."""
    from pipeline.tasks import task_class

    cls = task_class("rearrange_blocks")
    out = tmp_path / "o"
    p = _collect(cli, out, "--balance", task="rearrange_blocks", n=2)
    assert p.returncode == 0, p.stderr[-2000:]
    store = EpisodeStore.open(out / STORE_NAME)
    infos = store.infos()
    assert sorted(i["value"] for i in infos) == [0, 1]
    assert [i["seed"] for i in infos] == balanced_seeds(2, 0, cls.value_for_seed, cls.memory_values())
    assert store.attrs["balance"] is True
    shown = cli("info", out)
    assert shown.returncode == 0 and "answers   rearrange_blocks: 0 ×1, 1 ×1  (--balance)" in shown.stdout, shown.stdout
    before = _snapshot(out)
    user_error(_collect(cli, out, "--resume", task="rearrange_blocks", n=2), "with --balance", "--resume")
    _assert_untouched(out, before)


def _snapshot(out):
    store = EpisodeStore.open(out / STORE_NAME)
    return store.n_episodes, store.seeds().tolist(), sorted(p.name for p in (out / BAGS_NAME).iterdir())


def _assert_untouched(out, before):
    assert _snapshot(out) == before
    assert EpisodeStore.open(out / STORE_NAME).verify(out / BAGS_NAME) == []


def test_non_empty_out_without_resume_is_refused(cli, user_error, tmp_path, collected_copy):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    user_error(_collect(cli, other), str(other), "--resume")
    assert [p.name for p in other.iterdir()] == ["notes.txt"]

    before = _snapshot(collected_copy)  # a real collection: refused, and nothing in it lost
    user_error(_collect(cli, collected_copy), "not empty", "--resume")
    _assert_untouched(collected_copy, before)


@pytest.mark.parametrize("extra, needle", [
    ((), "not ['put_back_block']"),  # the collection holds every task, this asks for one
    (("--image-size", "32"), "'image_size': 32"),
    (("--cameras", "head"), "'cameras': ['head']"),
    (("--frame-stride", "2"), "'frame_stride': 2"),
])
def test_resume_of_another_task_or_config_is_refused(cli, user_error, collected_copy, extra, needle):
    before = _snapshot(collected_copy)
    user_error(_collect(cli, collected_copy, "--resume", *extra), "--resume", needle, "another --out")
    _assert_untouched(collected_copy, before)


def test_resume_with_balance_of_an_unbalanced_collection_is_refused(cli, user_error, collected_copy):
    before = _snapshot(collected_copy)  # its seeds are 0.., not chosen by answer
    user_error(_collect(cli, collected_copy, "--resume", "--balance", task="all"), "without --balance", "--resume")
    _assert_untouched(collected_copy, before)


def test_resume_of_a_finished_collection_changes_nothing_and_its_bar_starts_full(cli, collected_copy):
    """--resume with every episode already committed: nothing is simulated, and the progress bar opens at
    N/N for N tasks (not at 0/N as if nothing were done: its rate and time left count only this run's work)."""
    from pipeline.tasks import TASK_NAMES

    n = len(TASK_NAMES)
    before = _snapshot(collected_copy)
    p = _collect(cli, collected_copy, "--resume", task="all")
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"{n}/{n}" in p.stderr and f"0/{n}" not in p.stderr, p.stderr
    _assert_untouched(collected_copy, before)


def test_unwritable_out_under_a_file(cli, user_error, tmp_path):
    """A path below a regular file cannot be created, even by root (ENOTDIR)."""
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    user_error(_collect(cli, blocker / "out"), "cannot write", str(blocker / "out"))
    assert blocker.read_text() == "x"


def test_read_only_out_dir(cli, user_error, tmp_path):
    """A directory without write permission; skipped where permissions are not enforced (root)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: permissions are not enforced, so a read-only dir cannot be simulated")
        user_error(_collect(cli, ro / "out"), "cannot write")
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


# --- info: bad inputs -------------------------------------------------------------------------------------

def test_info_on_a_missing_path(cli, user_error, tmp_path):
    user_error(cli("info", tmp_path / "nothing"), "does not exist", "dimwam collect")


def test_info_on_a_garbage_directory(cli, user_error, tmp_path):
    (tmp_path / "junk.bin").write_bytes(os.urandom(256))
    user_error(cli("info", tmp_path), "not a zarr", "dimwam collect")


def test_an_error_after_an_abandoned_zarr_read_stays_one_line(user_error):
    """The timing-dependent tail of a junk-chunk read (issue 2, seen in CI): zarr's never-started chunk
    coroutines warn at interpreter exit. Made deterministic here: a command leaves one such coroutine and raises."""
    import subprocess
    import sys

    script = (
        "import stages.cli as c\n"
        "from pipeline.errors import DimwamError\n"
        "async def run(): pass\n"
        "LEFT = []\n"
        "def app():\n"
        "    LEFT.append(run())\n"
        "    raise DimwamError('x is damaged; re-create it with `dimwam collect`')\n"
        "c.app = app\n"
        "c.main()\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    user_error(proc, "damaged", "dimwam collect")


@pytest.mark.parametrize("array", ["meta/episode_ends", "meta/info", "meta/seed", "data/frame_step"])
def test_info_on_a_store_with_a_junk_chunk(cli, user_error, collected_copy, array):
    chunk = collected_copy / STORE_NAME / array / "c" / "0"
    assert chunk.is_file()
    chunk.write_bytes(b"this is not a zstd chunk")
    user_error(cli("info", collected_copy), "damaged", "dimwam collect")


def test_error_exit_silences_teardown_reports():
    """After the one-line error, what the interpreter's teardown reports (here an object whose finalizer raises,
    as zarr's pending coroutines do once its loop has closed: CI stop 35) stays off stderr."""
    import subprocess
    import sys

    code = ("import sys\nfrom stages.cli import _quiet_abandoned_reads\n"
            "class Pending:\n    def __del__(self):\n        raise RuntimeError('Event loop is closed')\n"
            "keep = Pending()\n{quiet}sys.exit(2)\n")
    loud = subprocess.run([sys.executable, "-c", code.format(quiet="")], capture_output=True, text=True)
    assert "Event loop is closed" in loud.stderr  # the report the hook exists to silence does happen
    quiet = subprocess.run([sys.executable, "-c", code.format(quiet="_quiet_abandoned_reads()\n")],
                           capture_output=True, text=True)
    assert quiet.returncode == 2 and quiet.stderr == "", quiet.stderr


def test_info_on_a_store_missing_its_commit_chunk(cli, user_error, collected_copy):
    """The commit record's chunk is gone (e.g. a copy interrupted): no episode can be read, so `info` refuses the
    store in one line naming the chunk (it used to read the fill value -1 as the record; issue 27)."""
    shutil.rmtree(collected_copy / STORE_NAME / "meta" / "episode_ends" / "c")
    user_error(cli("info", collected_copy), "meta/episode_ends chunk c/0 is missing", "dimwam collect")


def test_info_on_a_store_with_a_missing_bag(cli, collected_copy):
    first = EpisodeStore.open(collected_copy / STORE_NAME).infos()[0]["bag"]
    shutil.rmtree(collected_copy / BAGS_NAME / first)
    proc = cli("info", "--json", collected_copy)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    problems = json.loads(proc.stdout)["problems"]
    assert len(problems) == 1 and first in problems[0]


def test_progress_bar_shows_seeds_as_written(capsys):
    """A bar's postfix prints an evaluation seed in full, not in tqdm's number format ("1e+6")."""
    from stages.progress import Progress

    with Progress(2, "collect", "ep") as progress:
        progress.plan(2)
        progress.advance(postfix={"seed": 1_000_000, "success": "1/1"})
        progress.bar.refresh()
        shown = str(progress.bar)
    assert "seed=1000000" in shown and "1e+6" not in shown, shown


def test_progress_in_a_log_is_lines_not_bar_frames():
    """Written to a file that is not a terminal, the progress is one line per interval and one at the end, with no
    carriage returns; a resumed run also says where it starts, once if it had nothing left to do."""
    import io

    from stages.progress import Progress

    log = io.StringIO()
    with Progress(3, "train", "step", file=log, every_s=0) as progress:
        progress.plan(3)
        for _ in range(3):
            progress.advance(postfix={"loss": "0.1"})
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) == 3, lines  # steps 1, 2 and the end
    assert lines[-1].startswith("train: 100%") and "3/3" in lines[-1] and "loss=0.1" in lines[-1]
    for todo, want in ((0, ["3/3"]), (1, ["2/3", "3/3"])):  # --resume of a finished run, of one with 1 step left
        resumed = io.StringIO()
        with Progress(3, "train", "step", file=resumed) as progress:
            progress.plan(todo)
            if todo:
                progress.advance()
        lines = resumed.getvalue().splitlines()
        assert len(lines) == len(want) and all(w in x for w, x in zip(want, lines)), lines
