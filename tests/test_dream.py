"""Dream mode: a learned model as a Gymnasium env, and `gantree dream` (the real game beside the dream)."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import gantree
from gantree.configs import DreamConfig
from gantree.dream.compare import compose, dream_beside_real, psnr
from gantree.dream.env import DreamEnv, DreamStart, real_game, start_from_dataset, start_from_env
from gantree.envs import action_meanings, make_env
from gantree.errors import UsageError
from gantree.games import FULL_ACTION_SET
from gantree.models.dynamics import Step

from .conftest import make_dataset
from .test_cli import gantree as run_gantree
from .test_cli import one_line_error

# check_env cannot try other render modes of an env not made by gymnasium.make: a dream has one.
pytestmark = pytest.mark.filterwarnings("ignore:.*not having a spec")

ROOT = Path(__file__).resolve().parents[1]
PONG_GAN = ROOT / "pretrained" / "pong" / "gan.pt"
PONG_REWARD_GAN = ROOT / "pretrained" / "pong" / "gan-reward.pt"
PONG_DQN = ROOT / "pretrained" / "pong" / "dqn.pt"


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class ShiftDynamics:
    """A cheap model that depends on its whole input: the last frame rolled right by the action, plus the
    number of frames; reward 1 and game over when the action is 5."""

    history, action_history, num_actions, frame_shape, name = 3, 2, 6, (84, 84), "shift"

    def step(self, frames, actions):
        assert frames.dtype == torch.uint8 and frames.shape[1:] == (3, 84, 84) and actions.shape[1:] == (2,)
        nxt = torch.roll(frames[:, -1], shifts=int(actions[0, -1]), dims=-1)
        nxt = (nxt.int() + int(actions[0, 0]) + 1).clamp(0, 255).to(torch.uint8)
        return Step(next_frame=nxt, reward=(actions[:, -1] == 5).float(), done=actions[:, -1] == 5)


class WideCopy:
    """Copy-last-frame over the full 18-action set, as a model of ``collect --full-action-space`` data."""

    history, action_history, num_actions, frame_shape, name = 1, 1, 18, (84, 84), "wide"

    def step(self, frames, actions):
        assert 0 <= int(actions.min()) and int(actions.max()) < 18
        return Step(next_frame=frames[:, -1].clone())


def real_history(game="pong", history=4, seed=0):
    env = make_env(game)
    env.reset(seed=seed)
    return start_from_env(env, history)


def test_default_start_is_a_real_reset_then_noops_and_passes_check_env():
    env = gantree.dream_env(gantree.copy_dynamics(), game="pong")
    check_env(env, skip_render_check=False)
    observation, info = env.reset(seed=0)
    expected = real_history("pong", history=1)  # copy: history 1, the reset's own frame
    assert observation.dtype == np.uint8 and observation.shape == (84, 84) and info == {"agent_steps": 0}
    assert np.array_equal(observation, expected.frames[-1]) and observation.std() > 10  # a real Pong screen
    for _ in range(3):  # the copy model: the frame stays; no reward, never ends by itself
        frame, reward, terminated, truncated, _ = env.step(2)
        assert np.array_equal(frame, observation) and reward == 0.0 and not terminated and not truncated
    rgb = env.render()
    assert rgb.shape == (84, 84, 3) and np.array_equal(rgb[..., 1], observation)


def test_a_model_history_starts_from_real_frames_and_steps_feed_it():
    env = gantree.dream_env(ShiftDynamics(), game="pong", max_episode_steps=3)
    check_env(env)
    observation, _ = env.reset(seed=0)
    start = real_history("pong", history=3)
    assert np.array_equal(observation, start.frames[-1]) and len(start.actions) == 2 and not start.actions.any()
    assert not np.array_equal(start.frames[0], start.frames[-1])  # the ball moved: three real frames
    frame, reward, terminated, truncated, _ = env.step(2)  # roll 2, + the past action NOOP + 1
    assert np.array_equal(frame, np.clip(np.roll(observation, 2, axis=-1).astype(int) + 1, 0, 255))
    assert (reward, terminated, truncated) == (0.0, False, False)
    frame2, _, _, truncated, info = env.step(1)  # roll 1, + the past action 2 + 1
    assert np.array_equal(frame2, np.clip(np.roll(frame, 1, axis=-1).astype(int) + 3, 0, 255))
    assert not truncated and info["agent_steps"] == 2
    _, _, _, truncated, _ = env.step(0)
    assert truncated  # max_episode_steps 3
    env.reset(seed=0)
    _, reward, terminated, truncated, _ = env.step(5)  # the model's game over
    assert reward == 1.0 and terminated and not truncated


def test_the_gan_dream_is_deterministic_given_a_seed_and_passes_check_env():
    model = gantree.load_dynamics(PONG_GAN)
    first, second = gantree.dream_env(model), gantree.dream_env(PONG_GAN)  # a model or its checkpoint
    check_env(first)
    actions = [0, 2, 3, 2, 5]
    runs = []
    for env in (first, second, first):
        observation, _ = env.reset(seed=3)
        runs.append([observation] + [env.step(a)[0] for a in actions])
    assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1])) and all(
        np.array_equal(a, b) for a, b in zip(runs[0], runs[2]))
    real = make_env("pong")
    real.reset(seed=3)
    start = start_from_env(real, model.history)
    assert np.array_equal(runs[0][0], start.frames[-1])
    for k, action in enumerate(actions[:2]):  # the first predictions are close to the real game
        observation = real.step(action)[0]
        assert psnr(runs[0][k + 1], observation) > 40, k
    assert not np.array_equal(runs[0][1], runs[0][0])  # and they are predictions, not copies


def test_a_reward_head_gives_the_dream_rewards_and_game_overs(pong_dataset):
    """At the real steps where a point was scored, the dream's reward and game over are the head's predictions
    on the same frames and actions, and the head names the point's sign at some of them."""
    model = gantree.load_dynamics(PONG_REWARD_GAN)
    assert model.reward_head is not None
    dataset = gantree.open_dataset(pong_dataset)
    i, j = model.history, model.action_history
    context = max(i, j)
    checked, right = 0, 0
    for index in range(len(dataset)):
        episode = dataset.episode(index)
        for t in np.flatnonzero(episode.rewards)[:4]:
            if t < context - 1:
                continue
            start = DreamStart(episode.frames[t - context + 1:t + 1], episode.actions[t - context + 1:t])
            env = gantree.dream_env(model, start=start, max_episode_steps=2)
            env.reset()
            _, reward, terminated, truncated, _ = env.step(int(episode.actions[t]))
            predicted = model.step(torch.from_numpy(episode.frames[None, t - i + 1:t + 1]),
                                   torch.from_numpy(episode.actions[None, t - j + 1:t + 1]))
            assert reward == float(predicted.reward[0]) and terminated == bool(predicted.done[0]) and not truncated
            checked += 1
            right += reward == np.sign(episode.rewards[t])
    assert checked >= 3 and right >= 1, (checked, right)


def test_starts_from_a_dataset_a_snapshot_and_a_history(pong_dataset):
    dataset = gantree.open_dataset(pong_dataset)
    episode = dataset.episode(dataset.episode_indices("test")[0])
    env = gantree.dream_env(ShiftDynamics(), start=dataset)
    check_env(env)
    observation, _ = env.reset(seed=1)
    assert np.array_equal(observation, episode.frames[2])  # history 3: the first full history
    start = start_from_dataset(pong_dataset, history=3, episode=0, agent_step=10)
    recorded = dataset.episode(0)
    assert np.array_equal(start.frames, recorded.frames[8:11]) and np.array_equal(start.actions, recorded.actions[8:10])
    # A live env's snapshot: the dream starts there, and the env is left as it was.
    live = make_env("pong", seed=0)
    for _ in range(30):
        live.step(3)
    before = live.clone_state()
    env = gantree.dream_env(ShiftDynamics(), start=live)
    observation, _ = env.reset()
    assert np.array_equal(live.observation, before[2]) and live.clone_state()[1] == before[1]
    live.step(0)
    live.step(0)
    assert np.array_equal(observation, live.observation)  # two NOOPs on from the snapshot
    # Any history: a short one is padded as an agent's episode start is.
    frame = np.full((84, 84), 7, np.uint8)
    env = gantree.dream_env(ShiftDynamics(), start=DreamStart(frame[None], np.zeros(0, np.int64)))
    observation, _ = env.reset()
    assert np.array_equal(observation, frame) and np.array_equal(env._frames, np.stack([frame] * 3))


def test_a_start_from_a_dataset_says_which_episode_it_took(pong_dataset, tmp_path):
    """The first test-split episode; a dataset with no test split (one or two episodes) starts from its first."""
    tested = gantree.open_dataset(pong_dataset).episode_indices("test")[0]
    start = start_from_dataset(pong_dataset, history=3)
    assert start.description == f"{pong_dataset} episode {tested}, the first of the test split: frames 0..2"
    small = make_dataset(tmp_path / "small", game="pong", steps=40)
    assert gantree.open_dataset(small).episode_indices("test") == []
    start = start_from_dataset(small, history=3)
    assert start.description == f"{small} episode 0; the dataset has no test split: frames 0..2"
    assert np.array_equal(start.frames, gantree.open_dataset(small).episode(0).frames[:3])


def test_dream_resets_take_numpy_integer_seeds():
    env = gantree.dream_env(ShiftDynamics(), game="pong", noop_max=30)
    observation, _ = env.reset(seed=np.int64(3))
    assert np.array_equal(observation, env.reset(seed=3)[0])
    with pytest.raises(UsageError, match="^seed must be a non-negative integer, got -1$"):
        env.reset(seed=-1)


def test_the_real_game_beside_a_dream_has_the_models_action_set(tmp_path):
    """An action index must press the same buttons in the dream and in the real game: the real game takes
    the model's recorded action set, and a model of another action count than the game's is refused."""
    config = DreamConfig(dynamics="wide", out=tmp_path / "d.gif", agent_steps=12)
    with pytest.raises(UsageError, match=re.escape("the model takes 18 actions, pong's minimal action set has 6")
                       ) as error:
        dream_beside_real(WideCopy(), config, "pong")
    assert "\n" not in str(error.value) and not config.out.exists()
    record = dream_beside_real(WideCopy(), config, "pong", actions={"action_meanings": FULL_ACTION_SET})
    assert record["action_meanings"] == list(FULL_ACTION_SET) and record["agent_steps"] == 12
    assert max(record["actions"]) >= 6  # random actions of all 18 (uint8 frames: the real game took them too)
    assert record["psnr_db"][0] is None  # the same start
    with pytest.raises(UsageError, match=re.escape("the model takes 6 actions, pong's full action set has 18")):
        real_game(ShiftDynamics(), "pong", action_meanings=FULL_ACTION_SET)
    with pytest.raises(UsageError, match="neither pong's minimal set"):
        real_game(ShiftDynamics(), "pong", action_meanings=("NOOP", "FIRE", "UP", "DOWN", "UPFIRE", "DOWNFIRE"))
    assert real_game(ShiftDynamics(), "pong").settings.action_meanings == action_meanings("pong")


def test_dream_command_takes_the_action_set_the_checkpoints_record(tmp_path):
    """The dynamics checkpoint's dataset meta and the agent's env settings say which action set their indices
    mean; the real game is built with it, and a net of another action count is refused."""
    from gantree.checkpoints import load_checkpoint, save_checkpoint

    full = list(FULL_ACTION_SET)
    model = load_checkpoint(PONG_GAN)
    model.pop("format")
    model["dataset"] = {**model["dataset"], "action_meanings": full}
    save_checkpoint(model, tmp_path / "wide-gan.pt")
    agent = load_checkpoint(PONG_DQN)
    agent.pop("format")
    agent["env"] = {**agent["env"], "full_action_space": True, "action_meanings": full}
    save_checkpoint(agent, tmp_path / "wide-dqn.pt")
    out = tmp_path / "d.mp4"
    one_line_error(run_gantree("dream", "--dynamics", tmp_path / "wide-gan.pt", "--out", out), 2,
                   "the model takes 6 actions, pong's full action set has 18")
    one_line_error(run_gantree("dream", "--dynamics", "copy", "--game", "pong", "--agent", tmp_path / "wide-dqn.pt",
                               "--out", out), 2, "the agent takes 6 actions, pong's full action set has 18")
    one_line_error(run_gantree("dream", "--dynamics", PONG_GAN, "--agent", tmp_path / "wide-dqn.pt", "--out", out),
                   2, "the agent plays the actions ['NOOP', 'FIRE', 'UP'")
    assert not out.exists()


@pytest.mark.parametrize("make,needle", [
    (lambda: gantree.dream_env(gantree.copy_dynamics()), "pass game="),
    (lambda: gantree.dream_env(gantree.load_dynamics(PONG_GAN), game="breakout"), "dreams pong, not breakout"),
    (lambda: gantree.dream_env(gantree.load_dynamics(PONG_GAN), start=make_env("breakout", seed=0)),
     "dreams pong, the start is from breakout"),
    (lambda: gantree.dream_env(gantree.load_dynamics(PONG_GAN), start=DreamStart(np.zeros((4, 42, 42), np.uint8),
                                                                                   np.zeros(1, np.int64))),
     "the model's (84, 84)"),
    (lambda: gantree.dream_env(object(), game="pong"), "needs a Dynamics model"),
    (lambda: gantree.dream_env(ShiftDynamics(), start=42), "got int"),
    (lambda: gantree.dream_env(ShiftDynamics(), start=make_env("pong")), "has been reset"),
    (lambda: DreamStart(np.zeros((2, 84, 84), np.float32), np.zeros(1, np.int64)), "uint8"),
    (lambda: gantree.dream_env(ShiftDynamics(), game="pong", max_episode_steps=0), "max_episode_steps"),
    (lambda: DreamEnv(ShiftDynamics()), "one of them"),
])
def test_bad_dreams_are_one_line_usage_errors(make, needle):
    with pytest.raises(UsageError, match=re.escape(needle)) as error:
        make()
    assert "\n" not in str(error.value)


def test_bad_actions_are_usage_errors():
    env = gantree.dream_env(ShiftDynamics(), game="pong")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    for action, needle in ((6, "out of range 0..5"), (-1, "out of range"), (1.5, "must be an integer"),
                           (True, "got True"), (np.True_, "must be an integer")):
        with pytest.raises(UsageError, match=needle):
            env.step(action)


class LongActionHistory(ShiftDynamics):
    """History 2, action history 4: a start needs 4 frames for its 3 past actions."""

    history, action_history = 2, 4

    def step(self, frames, actions):
        self.seen = actions.clone()
        return Step(next_frame=frames[:, -1].clone())


def test_a_start_keeps_every_real_past_action_a_long_action_history_needs(pong_dataset):
    """A model whose action history is longer than its frame history gets the real past actions, not NOOPs."""
    start = DreamStart(np.zeros((3, 84, 84), np.uint8), np.array([4, 5]))
    assert start.history(3, 3)[1].tolist() == [0, 4, 5]
    assert DreamStart(np.zeros((4, 84, 84), np.uint8), np.array([1, 2, 3])).history(2, 5)[1].tolist() == [0, 0, 1, 2, 3]
    dataset = gantree.open_dataset(pong_dataset)
    episode = dataset.episode(dataset.episode_indices("test")[0])
    model = LongActionHistory()
    env = gantree.dream_env(model, start=dataset)
    observation, _ = env.reset()
    assert np.array_equal(observation, episode.frames[3])  # four frames of context, the last one shown
    env.step(2)
    assert model.seen[0].tolist() == [*episode.actions[:3].tolist(), 2]


def test_dream_env_takes_num_actions_where_the_model_does_not_say():
    class Blind:
        history, action_history = 1, 1

        def step(self, frames, actions):
            return Step(next_frame=frames[:, -1].clone())

    start = DreamStart(np.zeros((1, 84, 84), np.uint8), np.zeros(0, np.int64))
    with pytest.raises(UsageError, match="pass num_actions"):
        gantree.dream_env(Blind(), start=start)
    assert gantree.dream_env(Blind(), start=start, num_actions=9).action_space.n == 9
    with pytest.raises(UsageError, match="the model takes 6 actions"):
        gantree.dream_env(ShiftDynamics(), start=start, num_actions=9)
    with pytest.raises(UsageError, match="pong has 6 actions"):
        gantree.dream_env(Blind(), game="pong", num_actions=9)
    live = make_env("pong")
    live.reset(seed=0)
    with pytest.raises(UsageError, match="the start's game has 6 actions"):
        gantree.dream_env(Blind(), start=live, num_actions=9)


def test_compose_puts_real_dream_and_difference_side_by_side():
    real, dream = np.zeros((84, 84), np.uint8), np.full((84, 84), 100, np.uint8)
    frame = compose(real, dream, ("real", "dream", "diff"), "agent step 3", parted=False, scale=2)
    assert frame.shape == (22 + 168 + 22, 3 * 168 + 2 * 6, 3) and frame.dtype == np.uint8
    assert (frame[22 + 84, 84] == 0).all() and (frame[22 + 84, 174 + 84] == 100).all()  # real, dream
    assert (frame[22 + 84, 2 * 174 + 84] == 100).all()  # |difference|
    marked = compose(real, dream, ("real", "dream", "diff"), "parted", parted=True, scale=2)
    assert tuple(marked[22 + 1, 174 + 84]) == (230, 40, 40) and tuple(frame[22 + 1, 174 + 84]) == (100,) * 3
    assert psnr(real, real) == float("inf") and abs(psnr(real, dream) - 10 * np.log10(255 ** 2 / 100 ** 2)) < 1e-9


def test_dream_command_writes_the_video_and_where_they_part(tmp_path):
    out = tmp_path / "dream.mp4"
    result = run_gantree("dream", "--dynamics", PONG_GAN, "--agent", PONG_DQN, "--agent-steps", "24", "--out", out)
    assert result.returncode == 0, result.stderr[-1500:]
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["agent_steps"] == len(record["actions"]) == 24 and record["frames"] == 25
    assert record["action_meanings"] == list(action_meanings("pong"))  # what the GAN's dataset recorded
    assert record["psnr_db"][0] is None  # the same start: equal frames
    parted = record["parted_at_agent_step"]  # (the shipped GAN loses Pong's ball within 24 steps)
    assert parted is not None and record["psnr_db"][parted] < 40 and all(p >= 40 for p in record["psnr_db"][1:parted])
    assert f"parted        at agent step {parted} (PSNR < 40 dB)" in result.stdout
    import imageio.v2 as imageio

    with imageio.get_reader(out, format="FFMPEG") as video:
        frames = np.stack(list(video.iter_data())).astype(int)
    assert frames.shape == (25, 22 + 252 + 22, 3 * 252 + 12, 3)
    assert np.abs(frames[0, 22:274, :252] - frames[0, 22:274, 258:510]).mean() < 3  # the same start
    red = frames[:, 22 + 1, 258 + 126] - [230, 40, 40]  # the top edge of the dream's panel
    assert (np.abs(red[parted:]).max(axis=1) < 40).all() and (np.abs(red[:parted]).max(axis=1) > 80).all()
    one_line_error(run_gantree("dream", "--dynamics", PONG_GAN, "--out", out), 2, "--overwrite")
    result = run_gantree("dream", "--dynamics", "copy", "--game", "pong", "--agent-steps", "3", "--out", out,
                         "--overwrite")  # random actions; copy-last loses the moving ball at once
    assert result.returncode == 0, result.stderr[-1500:]
    assert json.loads(out.with_suffix(".json").read_text())["parted_at_agent_step"] == 1


@pytest.mark.parametrize("args,needle", [
    (["--dynamics", "copy"], "pass --game"),
    (["--dynamics", "nonsense.pt"], "unknown dynamics 'nonsense.pt'"),
    (["--dynamics", str(PONG_GAN), "--game", "breakout"], "the model dreams pong, not breakout"),
    (["--dynamics", "copy", "--game", "breakout", "--agent", str(PONG_DQN)], "the agent plays pong, not breakout"),
    (["--dynamics", "copy", "--game", "pong", "--agent-steps", "0"], "--agent-steps"),
    (["--dynamics", "copy", "--game", "pong", "--part-psnr", "0"], "--part-psnr"),
    (["--dynamics", "copy", "--game", "pong", "--scale", "0"], "scale"),
    (["--dynamics", "copy", "--game", "pongg"], "unknown game"),
])
def test_dream_command_bad_input_exit_2(tmp_path, args, needle):
    out = tmp_path / "d.mp4"
    one_line_error(run_gantree("dream", *args, "--out", out), 2, needle)
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_dream_command_refuses_other_video_formats(tmp_path):
    one_line_error(run_gantree("dream", "--dynamics", "copy", "--game", "pong", "--out", tmp_path / "d.avi"), 2,
                   ".mp4 or .gif")


CHROMIUM = Path("/usr/bin/chromium")


def post(url: str) -> tuple[int, dict]:
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(urllib.request.Request(url, method="POST"), timeout=30) as answer:
            return answer.status, json.loads(answer.read())
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read())


@pytest.fixture
def play_server():
    import threading

    from gantree.dream.serve import PlaySession, make_server

    session = PlaySession(gantree.load_dynamics(PONG_GAN), "pong", seed=0)
    server = make_server(session)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def dreamt_digests(actions):
    """The frame digests of gantree.dream_env over the shipped Pong GAN from reset(seed=0) under ``actions``."""
    from gantree.dream.serve import _digest

    env = gantree.dream_env(PONG_GAN)
    observation, _ = env.reset(seed=0)
    return [_digest(observation)] + [_digest(env.step(action)[0]) for action in actions]


@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium missing (Debian package chromium)")
def test_the_play_page_follows_the_keys_in_chromium(play_server, tmp_path):
    """Keys pressed on the page (one agent step each) drive the dream: the frames change, and they are the
    dream's frames under the actions of those keys, not of others."""
    import html
    import subprocess

    url = play_server + "/?keys=Right,Right,Space,Left,Left,none"
    loaded = subprocess.run([str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                             "--disable-background-networking", "--disable-component-update", "--disable-sync",
                             f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=30000", "--dump-dom",
                             url], capture_output=True, text=True, timeout=120)
    assert loaded.returncode == 0, loaded.stderr[-2000:]
    found = re.search(r'<pre id="log">(.+?)</pre>', loaded.stdout, re.S)
    assert found, loaded.stdout[-2000:]
    log = json.loads(html.unescape(found.group(1)))
    assert [step["action_name"] for step in log] == [None, "RIGHT", "RIGHT", "FIRE", "LEFT", "LEFT", "NOOP"]
    assert [step["agent_steps"] for step in log] == list(range(7)) and {step["world"] for step in log} == {"dream"}
    digests = [step["frame_sha"] for step in log]
    assert len(set(digests)) == 7  # every step a new frame
    assert digests == dreamt_digests([2, 2, 1, 3, 3, 0])
    assert digests[1:] != dreamt_digests([3, 3, 0, 2, 2, 1])[1:]  # other keys, other dreams


def test_the_play_server_switches_to_the_real_emulator(play_server):
    status, state = post(play_server + "/world?name=real")
    assert status == 200 and state["world"] == "real" and state["agent_steps"] == 0
    assert state["frame"].startswith("data:image/png;base64,")
    status, state = post(play_server + "/act?action=2")
    real = make_env("pong")
    real.reset(seed=0)
    start_from_env(real, 4)
    from gantree.dream.serve import _digest

    assert status == 200 and state["frame_sha"] == _digest(real.step(2)[0]) and state["action_name"] == "RIGHT"
    status, state = post(play_server + "/act?action=9")
    assert status == 400 and "out of range 0..5" in state["error"]
    status, state = post(play_server + "/world?name=moon")
    assert status == 400 and "dream or real" in state["error"]


def test_dream_serve_bad_options_exit_2(tmp_path):
    one_line_error(run_gantree("dream", "--dynamics", PONG_GAN, "--serve", "--agent", PONG_DQN), 2, "keyboard")
    one_line_error(run_gantree("dream", "--dynamics", PONG_GAN, "--serve", "--port", "70000"), 2, "--port")
