import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gantree.data.episodes import list_episode_files
from gantree.errors import UsageError

from .conftest import episode_bytes, make_dataset


def test_files_load_with_plain_numpy(pong_dataset):
    meta = json.loads((pong_dataset / "meta.json").read_text())
    assert meta["game"] == "pong" and meta["protocol"] == "paper" and meta["frameskip"] == 4
    assert meta["repeat_action_probability"] == 0.0 and meta["frame_shape"] == [84, 84]
    assert meta["action_meanings"][:2] == ["NOOP", "FIRE"] and meta["seed"] == 0
    total = 0
    for path in sorted((pong_dataset / "episodes").glob("*.npz")):
        with np.load(path) as data:
            frames, actions, rewards = data["frames"], data["actions"], data["rewards"]
            assert frames.dtype == np.uint8 and frames.shape[1:] == (84, 84)
            assert actions.dtype == np.int64 and rewards.dtype == np.float32
            assert len(frames) == len(actions) + 1 == len(rewards) + 1
            assert data["terminated"].dtype == bool and data["truncated"].dtype == bool
            assert set(np.unique(rewards)) <= {-1.0, 0.0, 1.0}  # raw Pong rewards
            total += len(actions)
    assert total == 2500


def test_frames_match_the_emulator(pong_dataset):
    """Episode 0 replayed in a fresh env from its seed gives the stored frames and rewards."""
    from gantree.data.collect import episode_seed
    from gantree.envs import make_env

    with np.load(pong_dataset / "episodes" / "000000.npz") as data:
        frames, actions, rewards = data["frames"], data["actions"], data["rewards"]
    env = make_env("pong")
    observation, _ = env.reset(seed=episode_seed(0, 0)[0])
    np.testing.assert_array_equal(observation, frames[0])
    for t in range(300):
        observation, reward, *_ = env.step(int(actions[t]))
        np.testing.assert_array_equal(observation, frames[t + 1])
        assert reward == rewards[t]


def test_same_seed_identical_for_any_worker_count(tmp_path):
    a = episode_bytes(make_dataset(tmp_path / "a", steps=900, seed=7, envs=1))
    b = episode_bytes(make_dataset(tmp_path / "b", steps=900, seed=7, envs=2))
    c = episode_bytes(make_dataset(tmp_path / "c", steps=900, seed=8, envs=1))
    assert a == b
    assert a != c
    assert (tmp_path / "a" / "meta.json").read_text() == (tmp_path / "b" / "meta.json").read_text()


def test_a_negative_seed_is_refused_before_anything_is_written(tmp_path, capsys):
    from gantree.cli import main

    out = tmp_path / "d"
    assert main(["collect", "--game", "pong", "--seed", "-1", "--steps", "10", "--envs", "1", "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert error == "gantree: error: --seed must be a non-negative integer, got -1" and not out.exists()


def test_refuses_existing_dataset_without_resume(tmp_path):
    path = make_dataset(tmp_path / "d", steps=300)
    before = episode_bytes(path), (path / "meta.json").read_bytes()
    with pytest.raises(UsageError, match="already holds a dataset"):
        make_dataset(path, steps=600)
    with pytest.raises(UsageError, match="differs"):
        from gantree.data.collect import CollectOptions, RandomPolicy, collect
        from gantree.envs import env_settings

        settings = env_settings("breakout", protocol="machado")
        collect(settings, path, 600, RandomPolicy(settings.num_actions), CollectOptions(resume=True, progress=False))
    assert (episode_bytes(path), (path / "meta.json").read_bytes()) == before
    other = tmp_path / "not-a-dataset"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="not a gantree dataset"):
        make_dataset(other, steps=300)
    assert (other / "notes.txt").read_text() == "mine"


def test_resume_adds_to_the_target(tmp_path):
    from gantree.data.collect import CollectOptions, RandomPolicy, collect
    from gantree.envs import env_settings

    settings = env_settings("breakout")
    policy = RandomPolicy(settings.num_actions)
    first = collect(settings, tmp_path / "d", 500, policy, CollectOptions(progress=False))
    again = collect(settings, tmp_path / "d", 500, policy, CollectOptions(resume=True, progress=False))
    assert again.already_complete and again.steps_written == 0
    more = collect(settings, tmp_path / "d", 1500, policy, CollectOptions(resume=True, progress=False))
    assert more.total_steps == 1500 and more.total_episodes > first.total_episodes


def test_killed_collection_leaves_whole_episodes_and_resumes(tmp_path):
    """SIGKILL mid-run: only whole episode files remain; --resume gives the uninterrupted dataset."""
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "gantree.cli", "collect", "--game", "breakout", "--steps", "6000",
               "--out", str(out), "--envs", "1", "--no-progress"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and len(list_episode_files(out)) < 3:
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    files = list_episode_files(out)
    assert 3 <= len(files)
    for path in files:  # every file present is whole
        with np.load(path) as data:
            assert len(data["frames"]) == len(data["actions"]) + 1
    partial = len(files)
    subprocess.run(command + ["--resume"], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    whole = make_dataset(tmp_path / "whole", steps=6000)
    assert episode_bytes(out) == episode_bytes(whole)
    assert len(list_episode_files(out)) > partial
    assert not [p for p in (out / "episodes").iterdir() if p.name.startswith(".")]


def test_agent_policy_collects_the_agents_play_deterministically(tmp_path):
    """--policy agent: the shipped Pong DQN, epsilon-greedy; identical for any worker count."""
    from gantree.behaviour import make_policy
    from gantree.data.collect import CollectOptions, collect
    from gantree.data.episodes import open_dataset
    from gantree.envs import env_settings

    settings = env_settings("pong")
    paths = []
    for envs in (1, 2):
        policy = make_policy("agent", settings, "pretrained/pong/dqn.pt", epsilon=0.5)
        paths.append(tmp_path / f"envs{envs}")
        collect(settings, paths[-1], 400, policy, CollectOptions(seed=3, envs=envs, progress=False))
    assert episode_bytes(paths[0]) == episode_bytes(paths[1])
    meta = open_dataset(paths[0]).meta
    from gantree.files import file_digest

    assert meta["policy"] == {"name": "agent", "agent": "pretrained/pong/dqn.pt", "epsilon": 0.5,
                              "agent_sha1": file_digest("pretrained/pong/dqn.pt")}
    # Not random play: with epsilon 0 the same agent repeats its greedy choice for a given history.
    greedy = make_policy("agent", settings, "pretrained/pong/dqn.pt", epsilon=0.0)
    collect(settings, tmp_path / "greedy", 200, greedy, CollectOptions(seed=3, envs=1, progress=False))
    actions = np.load(sorted((tmp_path / "greedy" / "episodes").glob("*.npz"))[0])["actions"]
    agent = greedy.load()
    frames = np.load(sorted((tmp_path / "greedy" / "episodes").glob("*.npz"))[0])["frames"]
    agent.reset()
    replayed = [agent.act(frame) for frame in frames[: len(actions)]]
    assert replayed == actions.tolist()


def test_a_resumed_agent_collection_is_matched_by_the_checkpoint_not_its_path(tmp_path):
    """The same agent named by another path resumes; another agent retrained at the same path is refused (its
    play would be mixed into the dataset); a dataset from before the digest resumes by its path."""
    import shutil

    import torch

    from gantree.behaviour import make_policy
    from gantree.data.collect import CollectOptions, collect
    from gantree.envs import env_settings

    settings = env_settings("pong")
    agent = tmp_path / "agents" / "dqn.pt"
    agent.parent.mkdir()
    shutil.copy("pretrained/pong/dqn.pt", agent)
    out = tmp_path / "data"

    def run(path, steps, resume):
        policy = make_policy("agent", settings, str(path), epsilon=0.5)
        collect(settings, out, steps, policy, CollectOptions(seed=3, envs=1, progress=False, resume=resume))

    run(agent, 60, False)
    run(tmp_path / "agents" / ".." / "agents" / "dqn.pt", 120, True)  # the meta now names this path
    meta_file = out / "meta.json"
    meta = json.loads(meta_file.read_text())
    state = torch.load(agent, weights_only=False)
    for value in state.values():  # "retrained": one weight changed
        if isinstance(value, dict):
            tensors = [v for v in value.values() if isinstance(v, torch.Tensor) and v.is_floating_point()]
            if tensors:
                tensors[0].add_(1.0)
                break
    torch.save(state, agent)
    with pytest.raises(UsageError, match="cannot resume .*policy"):
        run(agent, 180, True)
    del meta["policy"]["agent_sha1"]  # as a dataset collected before the digest was recorded
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(UsageError, match="cannot resume .*policy"):
        run(agent, 180, True)  # by path: another string
    run(tmp_path / "agents" / ".." / "agents" / "dqn.pt", 180, True)
    assert "agent_sha1" not in json.loads(meta_file.read_text())["policy"]  # no digest vouches for its first play


def test_agent_policy_refuses_bad_options():
    from gantree.behaviour import make_policy
    from gantree.envs import env_settings

    with pytest.raises(UsageError, match="plays pong"):
        make_policy("agent", env_settings("breakout"), "pretrained/pong/dqn.pt")
    with pytest.raises(UsageError, match="needs --agent"):
        make_policy("agent", env_settings("pong"))
    with pytest.raises(UsageError, match="epsilon"):
        make_policy("agent", env_settings("pong"), "pretrained/pong/dqn.pt", epsilon=1.5)
    with pytest.raises(UsageError, match="only for --policy agent"):
        make_policy("random", env_settings("pong"), "pretrained/pong/dqn.pt")


def test_counterfactual_collection_holds_every_actions_next_frame(tmp_path):
    """--counterfactual: the taken action's sibling is the stored next frame, siblings are the emulator's own
    frames from that state, the trajectory is the plain collection's, and it resumes only as counterfactual."""
    from gantree.data.collect import CollectOptions, RandomPolicy, collect, episode_seed
    from gantree.data.episodes import open_dataset
    from gantree.envs import env_settings, make_env

    settings = env_settings("breakout")
    policy = RandomPolicy(settings.num_actions)
    result = collect(settings, tmp_path / "cf", 400, policy,
                     CollectOptions(seed=3, envs=2, progress=False, counterfactual=True))
    assert result.sibling_steps_written == 400 * 4
    plain = collect(settings, tmp_path / "plain", 400, policy, CollectOptions(seed=3, progress=False))
    dataset, twin = open_dataset(tmp_path / "cf"), open_dataset(tmp_path / "plain")
    assert dataset.counterfactual and not twin.counterfactual and dataset.sibling_steps == 1600
    assert dataset.summary()["sibling_steps"] == 1600 and plain.sibling_steps_written == 0
    episode = dataset.episode(0)
    t = np.arange(episode.steps)
    assert episode.sibling_frames.shape == (episode.steps, 4, 84, 84) and episode.sibling_rewards.shape == (episode.steps, 4)
    np.testing.assert_array_equal(episode.sibling_frames[t, episode.actions], episode.frames[1:])
    np.testing.assert_array_equal(episode.sibling_rewards[t, episode.actions], episode.rewards)
    np.testing.assert_array_equal(episode.frames, twin.episode(0).frames)  # sibling steps leave the game as it was
    with pytest.raises(ValueError, match="collect it with --counterfactual"):
        twin.windows("train", siblings=True)
    windows = dataset.windows(None, history=4, action_history=2, siblings=True)
    batch = windows.batch(np.arange(len(windows)))
    taken = batch["actions"][:, -1]
    np.testing.assert_array_equal(batch["sibling_frames"][np.arange(len(taken)), taken], batch["next_frame"])
    assert (episode.sibling_frames[:, 2] != episode.sibling_frames[:, 3]).any()  # RIGHT and LEFT differ somewhere
    env = make_env("breakout")  # step 10's siblings are what the emulator gives from that state
    env.reset(seed=episode_seed(3, 0)[0])
    for action in episode.actions[:10]:
        env.step(int(action))
    snapshot = env.clone_state()
    for action in range(4):
        env.restore_state(snapshot)
        np.testing.assert_array_equal(env.step(action)[0], episode.sibling_frames[10, action])
    with pytest.raises(UsageError, match="counterfactual"):
        collect(settings, tmp_path / "cf", 800, policy, CollectOptions(seed=3, resume=True, progress=False))
    more = collect(settings, tmp_path / "cf", 800, policy,
                   CollectOptions(seed=3, resume=True, progress=False, counterfactual=True))
    assert more.total_steps == 800 and open_dataset(tmp_path / "cf").counterfactual


def test_counterfactual_pairs_hold_the_emulators_frame_two_steps_off_the_path(tmp_path):
    """--counterfactual-pairs K: each step's pairs start with an action not taken, their frames are the
    emulator's after both actions from that state, the trajectory and siblings are the K = 0 collection's
    (any --envs), the extra emulator steps are counted, and a dataset resumes only with the same K."""
    from gantree.data.collect import CollectOptions, RandomPolicy, collect, episode_seed
    from gantree.data.episodes import open_dataset
    from gantree.envs import env_settings, make_env

    settings = env_settings("breakout")
    policy = RandomPolicy(settings.num_actions)
    result = collect(settings, tmp_path / "pairs", 300, policy,
                     CollectOptions(seed=3, envs=2, progress=False, counterfactual=True, pairs=3))
    assert result.sibling_steps_written == 300 * (4 + 2 * 3)
    collect(settings, tmp_path / "cf", 300, policy, CollectOptions(seed=3, progress=False, counterfactual=True))
    dataset, twin = open_dataset(tmp_path / "pairs"), open_dataset(tmp_path / "cf")
    assert dataset.counterfactual_pairs == 3 and twin.counterfactual_pairs == 0 and dataset.sibling_steps == 3000
    episode, plain = dataset.episode(0), twin.episode(0)
    np.testing.assert_array_equal(episode.frames, plain.frames)
    np.testing.assert_array_equal(episode.sibling_frames, plain.sibling_frames)
    assert episode.pair_actions.shape == (episode.steps, 3, 2) and episode.pair_frames.shape == (episode.steps, 3, 84, 84)
    assert (episode.pair_actions[:, :, 0] != episode.actions[:, None]).all()
    assert len(np.unique(episode.pair_actions[:, :, 1])) == 4  # the second action ranges over all
    t = 20
    env = make_env("breakout")  # step t's pairs are what the emulator gives from that state
    env.reset(seed=episode_seed(3, 0)[0])
    for action in episode.actions[:t]:
        env.step(int(action))
    snapshot = env.clone_state()
    for k, (a1, a2) in enumerate(episode.pair_actions[t]):
        env.restore_state(snapshot)
        env.step(int(a1))
        np.testing.assert_array_equal(env.step(int(a2))[0], episode.pair_frames[t, k])
    assert not episode.pair_dones[t].any()
    windows = dataset.windows("train", history=4, action_history=2, siblings=True, pairs=True)
    batch = windows.batch(np.arange(8))
    assert batch["pair_actions"].shape == (8, 3, 2) and batch["pair_frames"].shape == (8, 3, 84, 84)
    with pytest.raises(ValueError, match="--counterfactual-pairs K"):
        twin.windows("train", siblings=True, pairs=True)
    with pytest.raises(UsageError, match="counterfactual_pairs: 3 vs 1"):
        collect(settings, tmp_path / "pairs", 600, policy,
                CollectOptions(seed=3, resume=True, progress=False, counterfactual=True, pairs=1))
    with pytest.raises(UsageError, match="--counterfactual-pairs needs --counterfactual"):
        collect(settings, tmp_path / "bad", 100, policy, CollectOptions(progress=False, pairs=1))


def test_episode_with_bad_sibling_arrays_is_refused(tmp_path):
    from gantree.data.episodes import Episode, encode_episode, read_episode

    frames = np.zeros((4, 84, 84), np.uint8)
    actions, rewards = np.array([0, 1, 2]), np.zeros(3, np.float32)

    def encode(*siblings, **arrays):
        return encode_episode(Episode(frames, actions, rewards, True, False, *siblings, **arrays))

    with pytest.raises(ValueError, match="come together"):
        encode(sibling_frames=np.zeros((3, 4, 84, 84), np.uint8))
    with pytest.raises(ValueError, match="sibling_frames must be"):
        encode(np.zeros((2, 4, 84, 84), np.uint8), np.zeros((2, 4)), np.zeros((2, 4), bool))
    with pytest.raises(ValueError, match="no sibling frame"):
        encode(np.zeros((3, 2, 84, 84), np.uint8), np.zeros((3, 2)), np.zeros((3, 2), bool))
    path = tmp_path / "e.npz"  # written by hand with rewards of the wrong shape
    np.savez(path, frames=frames, actions=actions, rewards=rewards, terminated=True, truncated=False,
             sibling_frames=np.zeros((3, 4, 84, 84), np.uint8), sibling_rewards=np.zeros(3), sibling_dones=np.zeros((3, 4), bool))
    from gantree.errors import DatasetError

    with pytest.raises(DatasetError, match="sibling_rewards"):
        read_episode(path)
    siblings = dict(sibling_frames=np.zeros((3, 4, 84, 84), np.uint8), sibling_rewards=np.zeros((3, 4)),
                    sibling_dones=np.zeros((3, 4), bool))
    pairs = dict(pair_actions=np.full((3, 2, 2), 3, np.int64), pair_frames=np.zeros((3, 2, 84, 84), np.uint8),
                 pair_dones=np.zeros((3, 2), bool))
    encode(**siblings, **pairs)  # consistent: accepted
    with pytest.raises(ValueError, match="need the sibling arrays"):
        encode(**pairs)
    with pytest.raises(ValueError, match="pair_frames must be"):
        encode(**siblings, **{**pairs, "pair_frames": np.zeros((3, 1, 84, 84), np.uint8)})
    with pytest.raises(ValueError, match="pair_actions must be in"):
        encode(**siblings, **{**pairs, "pair_actions": np.full((3, 2, 2), 4, np.int64)})
    with pytest.raises(ValueError, match="must not be the action taken"):
        encode(**siblings, **{**pairs, "pair_actions": np.ones((3, 2, 2), np.int64)})  # a1 = 1 = actions[1]
    np.savez(path, frames=frames, actions=actions, rewards=rewards, terminated=True, truncated=False, **siblings,
             **{**pairs, "pair_dones": np.zeros(3, bool)})
    with pytest.raises(DatasetError, match="pair_dones"):
        read_episode(path)
    from gantree.data.episodes import read_episode_summary

    with pytest.raises(DatasetError, match="pair_dones must be"):
        read_episode_summary(path)  # what opening a dataset reads first
    np.savez(path, frames=frames, actions=actions, rewards=rewards, terminated=True, truncated=False, **siblings,
             **{**pairs, "pair_dones": np.zeros((3, 2), np.int8)})
    with pytest.raises(DatasetError, match="pair_dones bool"):
        read_episode(path)
