"""`dimwam export --format lerobot` (issue 25): the LeRobotDataset v3.0 layout, checked against the format as
LeRobot's loader reads it (lerobot 0.4.4, lerobot/datasets/utils.py and lerobot_dataset.py): info.json, the
features' parquet types (get_hf_features_from_features), tasks.parquet indexed by the task, the episodes'
row and video ranges, stats; and the content: every row and every decoded video frame against the zarr store.

The official loader itself cannot be installed beside this project's pins (docs/lerobot.md says why), so these
checks read the files with pyarrow and PyAV as the loader does."""
from __future__ import annotations

import json
import os

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.errors import DimwamError
from pipeline.export import export_lerobot, video_key
from pipeline.store import EpisodeStore

STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def _arrow_type(ft: dict) -> pa.DataType:
    """The arrow type of LeRobot's HF feature for a features entry (get_hf_features_from_features)."""
    t = {"float32": pa.float32(), "int64": pa.int64()}[ft["dtype"]]
    return t if ft["shape"] == [1] else pa.list_(t, ft["shape"][0])


def _decode(path) -> tuple[list[float], np.ndarray]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        frames = [(float(f.pts * s.time_base), f.to_ndarray(format="rgb24")) for f in c.decode(s)]
    return [t for t, _ in frames], np.stack([im for _, im in frames])


@pytest.fixture(scope="module")
def exported(collected, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "pbb_lerobot"
    summary = export_lerobot(collected, out, lossless=True)
    return out, summary


def test_export_is_a_lerobot_v3_dataset_equal_to_the_store(exported, collected):
    out, summary = exported
    store = EpisodeStore.open(collected / "dataset.zarr")
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == store.attrs["fps"] == 20
    n_ep = store.n_episodes
    assert info["total_episodes"] == summary["episodes"] == n_ep and info["splits"] == {"train": f"0:{n_ep}"}
    assert info["total_frames"] == store.n_steps
    feats = info["features"]
    cams = store.attrs["cameras"]
    assert {"observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index",
            *(video_key(c) for c in cams)} <= set(feats)
    assert feats["action"]["names"] == store.attrs["action_labels"] and len(feats["observation.state"]["names"]) == 9

    # data: the declared features' types, one file, rows in order
    data = pq.read_table(out / info["data_path"].format(chunk_index=0, file_index=0))
    for name, ft in feats.items():
        if ft["dtype"] != "video":
            assert data.schema.field(name).type == _arrow_type(ft), name
    cols = {k: np.asarray(data.column(k).to_pylist()) for k in data.column_names}
    assert data.num_rows == store.n_steps and (cols["index"] == np.arange(store.n_steps)).all()

    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pd.read_parquet's index
    task_of = dict(zip(tasks.column("task_index").to_pylist(), tasks.column("task").to_pylist()))
    assert info["total_tasks"] == len(task_of) == len({i["instruction"] for i in store.infos()})
    videos = {c: _decode(out / info["video_path"].format(video_key=video_key(c), chunk_index=0, file_index=0))
              for c in cams}
    for c in cams:
        assert len(videos[c][0]) == store.n_steps  # one frame per row
        assert feats[video_key(c)]["info"]["video.codec"] == "h264"
    for e, ep in enumerate(episodes):
        src = store.episode(ep["dimwam/source_episode"])
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        n = len(src["action"])
        assert ep["episode_index"] == e and ep["length"] == hi - lo == n
        assert (cols["episode_index"][lo:hi] == e).all() and (cols["frame_index"][lo:hi] == np.arange(n)).all()
        np.testing.assert_allclose(cols["timestamp"][lo:hi], np.arange(n) / 20, atol=1e-6)
        np.testing.assert_array_equal(cols["action"][lo:hi], src["action"])
        np.testing.assert_array_equal(cols["observation.state"][lo:hi],
                                      np.concatenate([src["joint_pos"], src["gripper_qpos"]], 1))
        np.testing.assert_array_equal(cols["stage"][lo:hi], src["stage"])
        assert {task_of[t] for t in cols["task_index"][lo:hi]} == set(ep["tasks"]) == {src["info"]["instruction"]}
        held = np.searchsorted(src["frame_step"], np.arange(n), side="right") - 1
        np.testing.assert_array_equal(cols["observation.image_step"][lo:hi], src["frame_step"][held])
        assert (cols["observation.image_step"][lo:hi] <= np.arange(n)).all()
        for c in cams:
            vk = f"videos/{video_key(c)}"
            t0, t1 = ep[f"{vk}/from_timestamp"], ep[f"{vk}/to_timestamp"]
            times, frames = videos[c]
            # the loader asks for from_timestamp + timestamp, within 1e-4 s
            at = np.searchsorted(times, t0 + cols["timestamp"][lo:hi] - 1e-4)
            np.testing.assert_allclose(np.asarray(times)[at], t0 + cols["timestamp"][lo:hi], atol=1e-4)
            assert abs(t1 - t0 - n / 20) < 1e-9
            np.testing.assert_array_equal(frames[at], src[f"image_{c}"][held])  # lossless: the stored pixels
            assert STAT_KEYS == {k.split("/")[-1] for k in ep if k.startswith(f"stats/{video_key(c)}/")}
            assert np.asarray(ep[f"stats/{video_key(c)}/mean"]).shape == (3, 1, 1)
        # the memory metadata, to filter or stratify by the answer
        si = src["info"]
        assert ep["dimwam/memory_variable"] == si["memory_variable"] and json.loads(ep["dimwam/value"]) == si["value"]
        assert ep["dimwam/decision_step"] == si.get("decision_step") and ep["dimwam/chance"] == si["chance"]
        assert [ep["dimwam/evidence_from_step"], ep["dimwam/evidence_to_step"]] == list(si["evidence"])
        assert ep["dimwam/seed"] == int(store.seeds()[ep["dimwam/source_episode"]])

    stats = json.loads((out / "meta/stats.json").read_text())
    for name, ft in feats.items():
        assert set(stats[name]) == STAT_KEYS, name
    np.testing.assert_allclose(stats["action"]["max"], cols["action"].max(0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["mean"], cols["action"].mean(0), rtol=1e-5, atol=1e-6)
    pixels = videos[cams[0]][1].astype(np.float64) / 255
    np.testing.assert_allclose(np.asarray(stats[video_key(cams[0])]["mean"]).reshape(3), pixels.mean((0, 1, 2)))
    np.testing.assert_allclose(np.asarray(stats[video_key(cams[0])]["q50"]).reshape(3),
                               np.quantile(pixels, 0.5, axis=(0, 1, 2)))


def test_default_video_is_lerobots_av1_and_close_to_the_store(collected, tmp_path, cli):
    out = tmp_path / "lr"
    proc = cli("export", collected, "--out", out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "exported" in proc.stdout
    info = json.loads((out / "meta/info.json").read_text())
    store = EpisodeStore.open(collected / "dataset.zarr")
    cam = store.attrs["cameras"][0]
    assert info["features"][video_key(cam)]["info"]["video.codec"] == "av1"
    _, frames = _decode(out / info["video_path"].format(video_key=video_key(cam), chunk_index=0, file_index=0))
    src = store.episode(0)
    n = len(src["action"])
    held = np.searchsorted(src["frame_step"], np.arange(n), side="right") - 1
    err = np.abs(frames[:n].astype(int) - src[f"image_{cam}"][held].astype(int))
    assert err.mean() < 4.0, err.mean()  # lossy: ~2 of 255 on average at 64 px (docs/lerobot.md)


def test_export_refuses_what_it_cannot_write_and_keeps_what_exists(collected, tmp_path, cli, user_error):
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    user_error(cli("export", collected, "--out", other), "not a LeRobot dataset")
    assert (other / "keep.txt").read_text() == "mine"
    user_error(cli("export", collected, "--out", tmp_path / "x", "--format", "rlds"), "unknown --format")
    with pytest.raises(DimwamError, match="does not exist"):
        export_lerobot(tmp_path / "nowhere", tmp_path / "x")

    out = tmp_path / "lr"
    export_lerobot(collected, out)
    before = (out / "meta/info.json").read_text()
    with pytest.raises(DimwamError, match="--overwrite"):
        export_lerobot(collected, out)
    assert (out / "meta/info.json").read_text() == before
    proc = cli("export", collected, "--out", out, "--overwrite", "--include-failed")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((out / "meta/info.json").read_text())["dimwam"]["include_failed"] is True
    assert not (tmp_path / ".lr.old").exists() and not (tmp_path / ".lr.partial").exists()


def test_an_interrupted_export_leaves_nothing_that_looks_like_a_dataset(collected, tmp_path):
    out = tmp_path / "lr"

    def stop():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        export_lerobot(collected, out, on_episode=stop)
    assert not out.exists() and not (tmp_path / ".lr.partial").exists()
    # a SIGKILL leaves the partial directory behind: the next export replaces it
    (tmp_path / ".lr.partial" / "meta").mkdir(parents=True)
    export_lerobot(collected, out)
    assert (out / "meta/info.json").exists() and not (tmp_path / ".lr.partial").exists()
    assert sorted(os.listdir(tmp_path)) == ["lr"]
