"""One writer per output directory (pipeline/lock.py): a second collect/replay/train into the same OUT is refused."""
import pytest

from pipeline.errors import DimwamError
from pipeline.lock import exclusive
from tests.conftest import assert_user_error, run_cli


def test_second_writer_is_refused_and_lock_released(tmp_path):
    with exclusive(tmp_path):
        with pytest.raises(DimwamError, match="another dimwam process"):
            with exclusive(tmp_path):
                pass
    with exclusive(tmp_path):  # released on exit
        pass


def test_collect_into_a_locked_dir_is_a_one_line_error(tmp_path):
    out = tmp_path / "out"
    with exclusive(out):  # a lock file alone does not make OUT "non-empty", but a live holder blocks writing
        proc = run_cli("collect", "--task", "press_button", "-n", 1, "--out", out, "--workers", 0)
    assert_user_error(proc, "another dimwam process")


def test_a_checkpoint_lock_outlives_the_dir_replaced_at_each_save(tmp_path):
    from pipeline.artifacts import atomic_dir
    from pipeline.training import checkpoint_lock

    ck = tmp_path / "ck"
    with checkpoint_lock(ck):
        for step in (1, 2):  # two saves, each replacing the whole dir by rename
            with atomic_dir(ck) as tmp:
                (tmp / "step").write_text(str(step))
        with pytest.raises(DimwamError, match="another dimwam process is writing to .*ck"):
            with checkpoint_lock(ck):
                pass
    assert [p.name for p in ck.iterdir()] == ["step"]  # the lock file is not in the checkpoint
    with checkpoint_lock(ck):  # released on exit
        pass
