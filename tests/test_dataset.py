import numpy as np
import pytest

from gantree import open_dataset
from gantree.data.episodes import split_of_episodes
from gantree.errors import DatasetError

from .conftest import make_dataset


def test_open_and_summary(breakout_dataset):
    dataset = open_dataset(breakout_dataset)
    summary = dataset.summary()
    assert summary["steps"] == dataset.steps == 2500
    assert summary["episodes"] == len(dataset) >= 10
    assert sum(summary["action_histogram"].values()) == 2500
    assert summary["protocol"] == "paper" and summary["game"] == "breakout"
    returns = [e.episode_return for e in dataset]
    assert summary["mean_return"] == pytest.approx(np.mean(returns))


def test_split_is_deterministic_by_episode():
    assert split_of_episodes(20) == (["train"] * 8 + ["val", "test"]) * 2
    assert split_of_episodes(12)[:10] == split_of_episodes(30)[:10]
    small = split_of_episodes(4)
    assert small == ["train", "train", "val", "test"]


def test_windows_never_cross_episodes_and_match_arrays(breakout_dataset):
    dataset = open_dataset(breakout_dataset)
    windows = dataset.windows("train", history=4, action_history=2)
    episodes = {i: dataset.episode(i) for i in dataset.episode_indices("train")}
    expected = sum(e.steps - 3 for e in episodes.values())
    assert len(windows) == expected
    # Walk every window and find it in its episode: frames, actions, next frame, reward, done.
    offsets, offset = {}, 0
    for index, episode in episodes.items():
        offsets[index] = offset
        offset += episode.steps + 1
    starts = np.array(list(offsets.values()))
    for k in range(0, len(windows), 7):
        item = windows[k]
        position = windows.positions[k]
        number = np.searchsorted(starts, position, side="right") - 1
        episode = list(episodes.values())[number]
        t = position - starts[number]
        assert 3 <= t <= episode.steps - 1
        np.testing.assert_array_equal(item["frames"].numpy(), episode.frames[t - 3 : t + 1])
        np.testing.assert_array_equal(item["actions"].numpy(), episode.actions[t - 1 : t + 1])
        np.testing.assert_array_equal(item["next_frame"].numpy(), episode.frames[t + 1])
        assert item["reward"].item() == episode.rewards[t]
        assert item["done"].item() == (episode.terminated and t == episode.steps - 1)


def test_multistep_windows(breakout_dataset):
    dataset = open_dataset(breakout_dataset)
    windows = dataset.windows("test", history=2, action_history=3, horizon=5)
    episode = dataset.episode(dataset.episode_indices("test")[0])
    item = windows[0]  # first window of the first test episode: t = 2
    np.testing.assert_array_equal(item["frames"].numpy(), episode.frames[1:3])
    np.testing.assert_array_equal(item["actions"].numpy(), episode.actions[0:3])
    np.testing.assert_array_equal(item["next_frames"].numpy(), episode.frames[3:8])
    np.testing.assert_array_equal(item["future_actions"].numpy(), episode.actions[3:7])
    assert item["next_frames"].shape == (5, 84, 84) and item["dones"].shape == (5,)


def test_sample_with_crops_and_movement(pong_dataset, rng):
    windows = open_dataset(pong_dataset).windows("train", history=4, action_history=2)
    batch = windows.sample(16, rng, crop=32)
    assert batch["frames"].shape == (16, 4, 32, 32) and batch["next_frame"].shape == (16, 32, 32)
    plain = windows.sample(400, np.random.default_rng(1), crop=32)
    moving = windows.sample(400, np.random.default_rng(1), crop=32, movement=True, movement_threshold=5.0)

    def score(b):
        clip = np.concatenate([b["frames"].numpy(), b["next_frame"].numpy()[:, None]], 1).astype(np.float32) / 127.5
        return (np.diff(clip, axis=1) ** 2).reshape(len(clip), -1).sum(1)

    assert (score(moving) > 5.0).mean() > 0.9 > (score(plain) > 5.0).mean()


def test_corrupt_and_truncated_files_are_named(tmp_path):
    path = make_dataset(tmp_path / "d", steps=800)
    files = sorted((path / "episodes").glob("*.npz"))
    data = files[1].read_bytes()
    files[1].write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(DatasetError, match=files[1].name):
        open_dataset(path)
    with pytest.warns(UserWarning, match=files[1].name):
        dataset = open_dataset(path, skip_corrupt=True)
    assert len(dataset) == len(files) - 1
    garbage = bytearray(files[2].read_bytes())
    garbage[100:400] = bytes(300)  # corrupt inside the compressed frames
    files[2].write_bytes(bytes(garbage))
    with pytest.warns(UserWarning):
        dataset = open_dataset(path, skip_corrupt=True)  # the zip directory is intact: found on load
    with pytest.warns(UserWarning, match=files[2].name):
        assert len(list(dataset)) == len(files) - 2
    with pytest.raises(DatasetError, match=files[2].name):
        open_dataset(path, skip_corrupt=True).episode(1)


def test_a_skipped_episode_moves_no_other_episodes_split(tmp_path):
    """The split goes by each episode's number: with episode 2 of 12 corrupt, 8 is still val and 9 test."""
    import shutil

    path = make_dataset(tmp_path / "d", steps=400)
    files = sorted((path / "episodes").glob("*.npz"))
    for number in range(len(files), 12):  # copies of real episodes, numbered on
        shutil.copy(files[number % len(files)], files[0].with_name(f"{number:0{len(files[0].stem)}d}.npz"))
    files = sorted((path / "episodes").glob("*.npz"))
    assert len(files) == 12 and open_dataset(path).splits == split_of_episodes(12)
    files[2].write_bytes(files[2].read_bytes()[:100])
    with pytest.warns(UserWarning, match=files[2].name):
        dataset = open_dataset(path, skip_corrupt=True)
    assert dataset.splits == [s for i, s in enumerate(split_of_episodes(12)) if i != 2]
    assert [f.name for f, s in zip(dataset.files, dataset.splits, strict=True) if s != "train"] == [
        files[8].name, files[9].name]
    files[2].unlink()  # removed by hand: the same splits, by file name
    assert open_dataset(path).splits == [s for i, s in enumerate(split_of_episodes(12)) if i != 2]
    files[11].unlink()
    assert [f.name for f, s in zip(open_dataset(path).files, open_dataset(path).splits, strict=True)
            if s != "train"] == [files[8].name, files[9].name]


def test_missing_dataset(tmp_path):
    with pytest.raises(DatasetError, match="no such dataset"):
        open_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a gantree dataset"):
        open_dataset(tmp_path / "empty")


def test_open_dataset_expands_the_home_folder(breakout_dataset, monkeypatch):
    """`open_dataset("~/gantree-runs/...")` as README writes it: ``~`` is the home folder, as a shell reads it."""
    monkeypatch.setenv("HOME", str(breakout_dataset.parent))
    assert len(open_dataset(f"~/{breakout_dataset.name}")) == len(open_dataset(breakout_dataset))
