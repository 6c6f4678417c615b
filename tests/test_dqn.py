"""The DQN agent: Q-network, replay buffer, trainer (determinism, exact resume), agents and planners."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from gantree.agent_evaluation import agent_table_row
from gantree.agents import Agent, load_agent
from gantree.envs import make_env
from gantree.errors import UsageError
from gantree.models.dynamics import Step
from gantree.models.qnet import QNetConfig, QNetwork
from gantree.playing import evaluate_agent
from gantree.training.checkpoint import load_checkpoint
from gantree.training.dqn import TrainAgentConfig, train_agent
from gantree.training.replay import ReplayBuffer, replay_bytes_per_step

FAST = dict(eval_episodes=0, progress=False, tensorboard=False, buffer_agent_steps=2_000, noop_max=0)


def short_run(out, **options):
    settings = {**FAST, "agent_steps": 300, "learning_starts_agent_steps": 100,
                "target_update_every_agent_steps": 50, **options}
    return train_agent(TrainAgentConfig(out=out, **settings))


def weights(path):
    return load_checkpoint(path, kind="agent")["weights"]


def assert_same_tensors(a, b):
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def pong_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dqn") / "pong"
    short_run(out, game="pong", seed=3, eval_episodes=1)
    return out


# ---------------------------------------------------------------------------------------------
# Q-network
# ---------------------------------------------------------------------------------------------


def test_qnet_is_the_nature_dqn_on_scaled_frames():
    torch.manual_seed(0)
    net = QNetwork(QNetConfig(num_actions=6))
    reference = nn.Sequential(
        nn.Conv2d(4, 32, 8, stride=4), nn.ReLU(), nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
        nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(), nn.Flatten(), nn.Linear(3136, 512), nn.ReLU(), nn.Linear(512, 6),
    )
    with torch.no_grad():
        for layer, conv in zip((0, 2, 4), (net.conv1, net.conv2, net.conv3)):
            reference[layer].weight.copy_(conv.weight)
            reference[layer].bias.copy_(conv.bias)
        for layer, dense in ((7, net.fc), (9, net.out)):
            reference[layer].weight.copy_(dense.weight.t())
            reference[layer].bias.copy_(dense.bias)
    frames = torch.randint(0, 256, (5, 4, 84, 84), dtype=torch.uint8)
    expected = reference(frames.float() / 255.0)
    torch.testing.assert_close(net(frames), expected, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(net.q_values(frames.numpy()), expected, rtol=1e-4, atol=1e-5)
    with net.autocast():  # bf16 is close to fp32
        torch.testing.assert_close(net(frames), expected, rtol=0.1, atol=0.05)
    assert sum(p.numel() for p in net.parameters()) == sum(p.numel() for p in reference.parameters())


def test_qnet_other_frame_sizes_and_errors():
    for height, width in ((105, 80), (210, 160), (36, 36)):
        net = QNetwork(QNetConfig(num_actions=4, frame_height=height, frame_width=width))
        assert net(torch.zeros(2, 4, height, width, dtype=torch.uint8)).shape == (2, 4)
    rgb = QNetwork(QNetConfig(num_actions=3, frame_height=64, frame_width=64, channels=3))
    assert rgb(torch.zeros(1, 4, 3, 64, 64, dtype=torch.uint8)).shape == (1, 3)
    with pytest.raises(UsageError, match="too small"):
        QNetConfig(num_actions=4, frame_height=32, frame_width=84)
    with pytest.raises(UsageError, match="uint8 stacks"):
        QNetwork(QNetConfig(num_actions=4)).q_values(torch.zeros(1, 4, 64, 64, dtype=torch.uint8))


def test_gradient_step_fits_a_fixed_batch(tmp_path):
    """TD regression with gamma 0 on 48 fixed real transitions, so the targets are known:
    sign(reward) = +1 or -1 by the game on screen (Pong or Breakout) times the action's parity."""
    from gantree.training.dqn import DQNTrainer

    cfg = TrainAgentConfig(out=tmp_path / "fit", game="pong", gamma=0.0, lr=1e-3, **FAST)
    trainer = DQNTrainer(cfg)
    pong, breakout = trainer.env, make_env("breakout")
    pong.reset(seed=0)
    breakout.reset(seed=0)
    rng = np.random.default_rng(0)
    buffer = trainer.buffer[0]
    for step in range(48):  # one-step episodes: each stack is one game's frame
        env = pong if step % 2 == 0 else breakout
        for _ in range(5):
            observation, *_ = env.step(int(rng.integers(4)))
        action = int(rng.integers(6))
        buffer.start_episode(observation)
        buffer.add(action, 3.0 * (1 if step % 2 == 0 else -1) * (1 if action % 2 else -1), False,
                   env.step(0)[0], episode_end=True)
    losses = [trainer.train_step() for _ in range(100)]
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) / 10
    obs, actions, rewards, *_ = buffer.batch(np.arange(0, 96, 2))
    with torch.no_grad():
        q = trainer.qnet(obs).gather(1, actions[:, None])[:, 0]
    assert (q - torch.sign(rewards)).abs().max() < 0.3


# ---------------------------------------------------------------------------------------------
# Replay buffer
# ---------------------------------------------------------------------------------------------


def test_replay_bytes_per_step():
    assert replay_bytes_per_step((84, 84)) == 84 * 84 + 8 == 7_064
    assert 1_000_000 * replay_bytes_per_step((84, 84)) == 7_064_000_000 < 8e9  # 1M steps fit in ~8 GB
    small = ReplayBuffer(1_000, (84, 84))
    held = sum(a.nbytes for a in (small.frames, small.actions, small.rewards, small.dones, small.starts, small.valid))
    assert held == small.nbytes == 1_000 * 7_064  # what is allocated is what the formula says
    assert ReplayBuffer(10, (3, 64, 64)).bytes_per_step == 3 * 64 * 64 + 8


def test_replay_stacks_never_mix_episodes_and_match_frames():
    """Real Pong frames, episodes of many lengths (some truncated), a ring that wraps several times."""
    env = make_env("pong", seed=0)
    observation, _ = env.reset(seed=0)
    rng = np.random.default_rng(1)
    buffer = ReplayBuffer(capacity=37, frame_shape=(84, 84), history=4, num_actions=6)
    episodes, records = [], {}  # records: global position -> (episode, t, action, reward, done)

    def stamped(frame, number):  # a unique mark, so that any mix-up shows
        frame = frame.copy()
        frame[0, :3] = (number % 251, number // 251 % 251, 7)
        return frame

    number = 0
    for length in [1, 2, 3, 5, 8, 13, 4, 1, 30, 2, 6, 40, 3, 9]:
        frames = [stamped(observation, number)]
        number += 1
        buffer.start_episode(frames[0])
        start = buffer.written - 1
        for t in range(length):
            observation, reward, *_ = env.step(int(rng.integers(6)))
            frames.append(stamped(observation, number))
            number += 1
            action, reward, done = int(rng.integers(6)), float(rng.integers(-1, 2)), bool(rng.random() < 0.2)
            buffer.add(action, reward, done, frames[-1], episode_end=t == length - 1)
            records[start + t] = (len(episodes), t, action, reward, done)
        episodes.append(np.stack(frames))
        low, high = buffer.valid_range()
        if buffer.transitions:
            positions = buffer.sample_positions(64, rng)
            obs, actions, rewards, next_obs, dones = buffer.batch(positions)
            for b, position in enumerate(positions):
                assert low <= position < high
                episode, t, action, reward, done = records[int(position)]
                frames_of = episodes[episode]
                expect = frames_of[[max(t + k, 0) for k in range(-3, 1)]]
                expect_next = frames_of[[max(t + 1 + k, 0) for k in range(-3, 1)]]
                np.testing.assert_array_equal(obs[b].numpy(), expect)
                np.testing.assert_array_equal(next_obs[b].numpy(), expect_next)
                assert (int(actions[b]), float(rewards[b]), bool(dones[b])) == (action, reward, done)
            # n-step paths: up to 3 steps, cut after a terminal step or at the episode's end.
            obs3, actions3, rewards3, steps3, next_obs3, dones3 = buffer.batch_n_step(positions, 3)
            np.testing.assert_array_equal(obs3.numpy(), obs.numpy())
            for b, position in enumerate(positions):
                episode, t, *_ = records[int(position)]
                expect_rewards, taken, terminal = [0.0, 0.0, 0.0], 0, False
                while taken < 3 and int(position) + taken in records and records[int(position) + taken][0] == episode:
                    _, _, _, reward, done = records[int(position) + taken]
                    expect_rewards[taken] = reward
                    taken += 1
                    if done:
                        terminal = True
                        break
                assert rewards3[b].tolist() == expect_rewards and int(steps3[b]) == taken
                assert bool(dones3[b]) == terminal
                expect_next = episodes[episode][[max(t + taken + k, 0) for k in range(-3, 1)]]
                np.testing.assert_array_equal(next_obs3[b].numpy(), expect_next)
            one = buffer.batch_n_step(positions, 1)  # n = 1 is the one-step batch
            for got, want in zip((one[0], one[1], one[2][:, 0], one[4], one[5]), (obs, actions, rewards, next_obs, dones)):
                np.testing.assert_array_equal(got.numpy(), want.numpy())
    assert buffer.written > 3 * buffer.capacity
    # The newest stack repeats the episode's first frame at a start.
    buffer.start_episode(stamped(observation, 9999))
    np.testing.assert_array_equal(buffer.recent(), np.stack([stamped(observation, 9999)] * 4))
    # A round trip through state_dict keeps everything.
    copy = ReplayBuffer(capacity=37, frame_shape=(84, 84), num_actions=6)
    copy.load_state_dict(buffer.state_dict())
    for name in ("frames", "actions", "rewards", "dones", "starts", "valid"):
        np.testing.assert_array_equal(getattr(copy, name), getattr(buffer, name))
    with pytest.raises(UsageError, match="holds 37"):
        ReplayBuffer(capacity=38, frame_shape=(84, 84)).load_state_dict(buffer.state_dict())


# ---------------------------------------------------------------------------------------------
# Training: determinism, exact resume, the run folder, model.pt
# ---------------------------------------------------------------------------------------------


def test_seeded_runs_are_identical(pong_run, tmp_path):
    short_run(tmp_path / "again", game="pong", seed=3)
    assert_same_tensors(weights(pong_run / "model.pt"), weights(tmp_path / "again" / "model.pt"))
    other = tmp_path / "other"
    short_run(other, game="pong", seed=4)
    assert not torch.equal(weights(pong_run / "model.pt")["fc.weight"], weights(other / "model.pt")["fc.weight"])


def test_init_agent_starts_from_its_weights(pong_run, tmp_path):
    """--init-agent: the run's first weights are the agent's (so before any gradient step its Q-values
    are the agent's); a different game's network is refused before anything is written."""
    from gantree.training.dqn import DQNTrainer

    trainer = DQNTrainer(TrainAgentConfig(out=tmp_path / "ft", game="pong", init_agent=str(pong_run / "model.pt"), **FAST))
    assert_same_tensors(trainer.qnet.state_dict(), weights(pong_run / "model.pt"))
    cast = (lambda v: v.bfloat16().float()) if trainer.cfg.bf16 else (lambda v: v)  # the target runs in bf16 where on
    assert_same_tensors({k: v.float() for k, v in trainer.target.state_dict().items()},
                        {k: cast(v) for k, v in weights(pong_run / "model.pt").items()})
    short_run(tmp_path / "ft2", game="pong", seed=3, init_agent=str(pong_run / "model.pt"), agent_steps=120)
    assert json.loads((tmp_path / "ft2" / "config.json").read_text())["init_agent"] == str(pong_run / "model.pt")
    with pytest.raises(UsageError, match="an agent of pong, this run trains on breakout"):  # before its net is read
        short_run(tmp_path / "bad", game="breakout", init_agent=str(pong_run / "model.pt"))
    with pytest.raises(UsageError, match="does not match this run's"):  # the same game at another frame size
        short_run(tmp_path / "bad", game="pong", frame_size="64", init_agent=str(pong_run / "model.pt"))
    with pytest.raises(UsageError, match="no such file"):
        short_run(tmp_path / "bad", game="pong", init_agent=str(tmp_path / "missing.pt"))
    assert not (tmp_path / "bad").exists()


def test_run_folder(pong_run):
    config = json.loads((pong_run / "config.json").read_text())
    assert config["seed"] == 3 and config["env_settings"]["protocol"] == "paper"
    summary = json.loads((pong_run / "summary.json").read_text())
    assert summary["agent_steps"] == 300 and summary["frames"] == 1200
    assert summary["seconds_this_run"] > 0 and summary["agent_steps_per_second_this_run"] > 0
    assert summary["gradient_steps"] == (300 - 100) // 4 + 1
    records = [json.loads(line) for line in (pong_run / "metrics.jsonl").read_text().splitlines()]
    assert all({"event", "agent_steps", "frames"} <= set(r) for r in records)
    evals = [r for r in records if r["event"] == "eval"]
    assert evals and all(1 <= r["distinct_games"] <= len(r["scores"]) for r in evals)  # games that differ
    assert (pong_run / "model.pt").stat().st_size < 20e6


def test_exact_resume_with_replay(tmp_path, capsys):
    """Breakout (lives are lost, episodes end): 300 agent steps straight == killed at its checkpoint
    at 150 and resumed == run to 150 and extended to 300, with the replay buffer saved."""
    import shutil

    options = dict(game="breakout", seed=1, save_replay=True, eval_every_agent_steps=150, log_every_agent_steps=100,
                   epsilon_start=0.3, epsilon_end=0.3)  # a schedule that does not depend on --agent-steps
    short_run(tmp_path / "straight", **options)
    # Killed after its checkpoint at agent step 150: only what was on disk then is left.
    shutil.copytree(tmp_path / "straight", tmp_path / "killed")
    for name in ("model.pt", "summary.json", "checkpoints/ckpt-0000000300.pt"):
        (tmp_path / "killed" / name).unlink()
    short_run(tmp_path / "killed", **options, resume=True)
    short_run(tmp_path / "extended", **{**options, "agent_steps": 150})
    short_run(tmp_path / "extended", **options, resume=True)
    straight = load_checkpoint(tmp_path / "straight" / "checkpoints" / "ckpt-0000000300.pt", kind="agent")
    assert straight["counters"]["episodes"] >= 1
    for run in ("killed", "extended"):
        other = load_checkpoint(tmp_path / run / "checkpoints" / "ckpt-0000000300.pt", kind="agent")
        decay = {"straight": 30, "killed": 30, "extended": 15}  # --epsilon-fraction of the first --agent-steps
        assert other["counters"] == {**straight["counters"], "epsilon_decay_agent_steps": decay[run]}
        for key in ("weights", "target"):
            assert_same_tensors(straight[key], other[key])
        assert torch.equal(straight["env_state"][0]["ale"], other["env_state"][0]["ale"])
        assert_same_tensors({k: v for k, v in straight["replay"].items() if isinstance(v, torch.Tensor)},
                            {k: v for k, v in other["replay"].items() if isinstance(v, torch.Tensor)})
    # metrics.jsonl of the resumed run holds each record once.
    def events(run):
        return [(r["event"], r["agent_steps"]) for r in map(json.loads, (tmp_path / run / "metrics.jsonl").open())]

    assert events("killed") == events("straight") == events("extended")

    def losses(run):  # the TD loss of each train record: a record that straddles the stop sums both parts
        return [(r["agent_steps"], r.get("loss")) for r in map(json.loads, (tmp_path / run / "metrics.jsonl").open())
                if r["event"] == "train"]

    assert losses("killed") == losses("straight") == losses("extended") and any(loss for _, loss in losses("straight"))

    # provenance.jsonl: one line per start of training, with what ran it.
    def starts(run):
        return [json.loads(line) for line in (tmp_path / run / "provenance.jsonl").open()]

    assert [start["agent_steps"] for start in starts("extended")] == [0, 150]
    from gantree.provenance import git_revision

    assert all(start["git_revision"] == git_revision() and start["command"] is None and start["started"]
               for start in starts("extended"))  # in-process (pytest): not a gantree command line
    capsys.readouterr()
    short_run(tmp_path / "extended", **options, resume=True)
    assert "already finished at agent step 300" in capsys.readouterr().out
    # Killed after the last checkpoint, before the export: resuming writes model.pt and summary.json.
    for name in ("model.pt", "summary.json"):
        (tmp_path / "extended" / name).unlink()
    assert short_run(tmp_path / "extended", **options, resume=True)["agent_steps"] == 300
    assert_same_tensors(weights(tmp_path / "extended" / "model.pt"), straight["weights"])
    assert [start["agent_steps"] for start in starts("extended")] == [0, 150, 300]  # not when already finished
    with pytest.raises(UsageError, match=r"options differ from the run's \(lr\)"):
        short_run(tmp_path / "extended", **{**options, "lr": 3e-4, "agent_steps": 400}, resume=True)
    with pytest.raises(UsageError, match=r"options differ from the run's \(eval_episodes, eval_epsilon\)"):
        # the learning curve's points would measure other games: refused, not mixed
        short_run(tmp_path / "extended", **{**options, "eval_episodes": 5, "eval_epsilon": 0.05,
                                            "agent_steps": 400}, resume=True)
    assert len(starts("extended")) == 3  # a refused resume records nothing
    with pytest.raises(UsageError, match="already holds a run"):
        short_run(tmp_path / "extended", **options)
    with pytest.raises(UsageError, match="holds no run to resume"):
        short_run(tmp_path / "nothing", **options, resume=True)


def test_a_run_killed_after_its_final_evaluation_logs_it_once(tmp_path):
    """Killed after the final evaluation's record, before model.pt and summary.json: the resumed run
    evaluates again and metrics.jsonl still holds one final evaluation."""
    import shutil

    options = dict(game="pong", agent_steps=150, eval_episodes=1, eval_every_agent_steps=1_000)
    short_run(tmp_path / "straight", **options)
    shutil.copytree(tmp_path / "straight", tmp_path / "finishing")
    for name in ("model.pt", "summary.json"):
        (tmp_path / "finishing" / name).unlink()
    short_run(tmp_path / "finishing", **options, resume=True)

    def events(run):
        return [(r["event"], r["agent_steps"]) for r in map(json.loads, (tmp_path / run / "metrics.jsonl").open())]

    assert events("finishing") == events("straight") and [e for e in events("straight") if e[0] == "eval"] == [
        ("eval", 150)]
    assert (tmp_path / "finishing" / "summary.json").exists()
    # A finished run extended to more agent steps keeps the final evaluation it made at 150.
    short_run(tmp_path / "straight", **{**options, "agent_steps": 200}, resume=True)
    assert [e for e in events("straight") if e[0] == "eval"] == [("eval", 150), ("eval", 200)]


def test_a_run_resumed_to_more_agent_steps_keeps_its_exploration_schedule(tmp_path):
    """Epsilon decays over --epsilon-fraction of the run's first --agent-steps: extending a finished run
    from 150 to 300 agent steps goes on at epsilon_end, it does not climb back up the longer schedule."""
    options = dict(game="pong", epsilon_start=1.0, epsilon_end=0.01, epsilon_fraction=1.0, log_every_agent_steps=50,
                   eval_every_agent_steps=0)
    short_run(tmp_path / "run", **{**options, "agent_steps": 150})
    short_run(tmp_path / "run", **options, resume=True)  # to 300
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
    epsilons = {r["agent_steps"]: r["epsilon"] for r in records if r.get("event") == "train"}
    assert all(epsilons[step] == pytest.approx(0.01) for step in (150, 200, 250, 300)), epsilons
    assert epsilons[50] == pytest.approx(1.0 - 0.99 * 50 / 150, abs=1e-4)


def test_a_resumed_run_keeps_its_precision_on_another_kind_of_cpu(tmp_path, monkeypatch):
    """Begun in fp32 (a CPU without native bf16), resumed without --bf16 where bf16 would be the default: it
    trains on in fp32, as it began, rather than refused or switched; an explicit --bf16 is still compared."""
    import gantree.training.dqn as dqn

    short_run(tmp_path / "run", game="pong", agent_steps=150, bf16=False)  # as on a CPU without native bf16
    monkeypatch.setattr(dqn, "resolve_bf16", lambda bf16, device="auto": True if bf16 is None else bool(bf16))
    assert short_run(tmp_path / "run", game="pong", agent_steps=300, resume=True)["agent_steps"] == 300
    assert json.loads((tmp_path / "run" / "config.json").read_text())["bf16"] is False
    with pytest.raises(UsageError, match=r"options differ from the run's \(bf16\)"):
        short_run(tmp_path / "run", game="pong", agent_steps=400, resume=True, bf16=True)


def test_resume_without_replay_refills_first(tmp_path, capsys):
    short_run(tmp_path / "run", game="pong", agent_steps=150)
    capsys.readouterr()
    summary = short_run(tmp_path / "run", game="pong", agent_steps=300, resume=True)
    assert "refilling it until agent step 250" in capsys.readouterr().out
    assert summary["gradient_steps"] == (150 - 100) // 4 + 1 + (300 - 250) // 4 + 1


def test_model_round_trip(pong_run):
    state = load_checkpoint(pong_run / "model.pt", kind="agent")
    assert set(state) >= {"qnet", "weights", "env", "train_config"} and "optimizer" not in state
    for source in (pong_run, pong_run / "model.pt", sorted((pong_run / "checkpoints").glob("ckpt-*.pt"))[-1]):
        agent = load_agent(source)
        assert_same_tensors(agent.qnet.state_dict(), state["weights"])
    assert agent.settings.game == "pong" and agent.num_actions == 6


# ---------------------------------------------------------------------------------------------
# Agents in a Gymnasium loop
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("planner,dynamics", [(None, None), ("tree", "copy"), ("tree", "oracle"), ("mcts", "oracle")])
def test_agent_in_a_gymnasium_loop(pong_run, planner, dynamics):
    env = make_env("pong", seed=5)
    options = {"simulations": 6, "depth": 2} if planner == "mcts" else {}
    agent = load_agent(pong_run / "model.pt", planner=planner, dynamics=dynamics, env=env, **options)
    for episode in range(2):
        observation, _ = env.reset(seed=episode)
        agent.reset()
        for _ in range(6):
            plan = agent.plan(observation)
            assert 0 <= plan.action < 6 and plan.root_values.shape == (6,)
            observation, *_ = env.step(plan.action)
            action = agent.act(observation)
            assert isinstance(action, int) and 0 <= action < 6
            observation, *_ = env.step(action)
        if planner is None:
            assert plan.nodes_expanded == 0 and torch.allclose(plan.root_values.float(), plan.root_q)
            assert plan.action == int(agent.qnet.q_values(agent.history.frames[None])[0].argmax())
        else:
            assert plan.nodes_expanded == 6 and plan.model == dynamics
            assert agent.planner.name == planner
        # The history repeats the episode's first observation after reset.
        agent.reset()
        agent.plan(observation)
        assert all((frame == observation).all() for frame in agent.history.frames)


def tiny_dynamics_checkpoint(path, game="pong", size=84, num_actions=6):
    from gantree.models.multiscale import GeneratorConfig, MultiScaleGenerator
    from gantree.training.checkpoint import save_checkpoint

    cfg = GeneratorConfig(frame_height=size, frame_width=size, num_actions=num_actions, scales=(2, 1),
                          feature_maps=((8, 8), (8, 8)), kernel_sizes=((3, 3, 3), (3, 3, 3)))
    state = {"kind": "dynamics", "model": {"kind": "gan", "generator": cfg.to_dict(), "discriminator": None},
             "dataset": {"game": game}, "generator": MultiScaleGenerator(cfg).state_dict()}
    return save_checkpoint(state, path)


def test_tree_over_a_learned_dynamics_checkpoint(pong_run, tmp_path):
    path = tiny_dynamics_checkpoint(tmp_path / "gan.pt")
    agent = load_agent(pong_run, planner="tree", dynamics=str(path), depth=1)
    env = make_env("pong")
    observation, _ = env.reset(seed=0)
    agent.reset()
    for _ in range(3):
        plan = agent.plan(observation)
        assert plan.model == "gan" and plan.nodes_expanded == 6
        observation, *_ = env.step(plan.action)
    assert agent.history.actions.shape == (1,) and agent.history.actions[-1] == plan.action  # j = 2: one past action kept
    for options, message in [(dict(size=64), r"works on frames \(64, 64\)"),
                             (dict(num_actions=4), "has 4 actions, the agent 6"),
                             (dict(game="breakout"), "trained on breakout, the agent on pong")]:
        bad = tiny_dynamics_checkpoint(tmp_path / "bad.pt", **options)
        with pytest.raises(UsageError, match=message):
            load_agent(pong_run, planner="tree", dynamics=bad)


def test_copy_planner_agrees_with_greedy(pong_run):
    env = make_env("pong", seed=0)
    greedy, tree = load_agent(pong_run), load_agent(pong_run, planner="tree", dynamics="copy", depth=2)
    observation, _ = env.reset(seed=0)
    for _ in range(10):
        a, b = greedy.act(observation), tree.act(observation)
        assert a == b  # copy-last leaves all equal the root: ties go to the greedy action
        observation, *_ = env.step(a)


def test_evaluate_agent(pong_run):
    env = make_env("pong")
    agent = load_agent(pong_run)
    result = evaluate_agent(agent, env, episodes=1, seed=0, epsilon=0.01)
    assert result["episodes"] == 1 and len(result["scores"]) == len(result["lengths"]) == 1
    assert -21 <= result["scores"][0] <= 21 and result["lengths"][0] > 100
    assert result["decisions"] == result["lengths"][0]
    assert 0 < result["latency_ms"]["p50"] <= result["latency_ms"]["p95"]
    assert result == {**evaluate_agent(agent, env, episodes=1, seed=0, epsilon=0.01), "latency_ms": result["latency_ms"]}


def evaluate_in(agent, out, **options):
    """``gantree evaluate --quiet`` with these options."""
    from gantree.agent_evaluation import evaluate_to_folder
    from gantree.configs import EvaluateConfig

    return evaluate_to_folder(EvaluateConfig(agent, out, **{"quiet": True, **options}))


def test_evaluation_counts_the_distinct_games(pong_run, tmp_path):
    """Under the deterministic paper protocol seeds 2, 3 and 4 draw 7, 19 and 7 no-op frames, so a
    greedy agent plays games 0 and 2 frame for frame alike, and the table says so; a row played under
    another protocol than the paper's says which."""
    options = dict(episodes=3, seed=2, max_episode_steps=300)
    paper, line = evaluate_in(pong_run, tmp_path / "paper", **options)
    games = [json.loads(g) for g in (tmp_path / "paper" / "episodes.jsonl").read_text().splitlines()[1:]]
    assert paper["distinct_games"] == 2 and games[0]["game_sha1"] == games[2]["game_sha1"] != games[1]["game_sha1"]
    assert "(3 cut at 300 steps; 2 distinct)" in line
    _, line = evaluate_in(pong_run, tmp_path / "machado", protocol="machado", **options)
    assert "| DQN, machado protocol |" in line


def test_evaluation_resumes_a_stopped_one_and_refuses_other_settings(pong_run, tmp_path):
    """Each finished game goes to episodes.jsonl; --resume after a kill plays only the missing games and
    gives the uninterrupted result (epsilon > 0: each game's random actions depend on its number only)."""
    options = dict(episodes=3, epsilon=0.05, seed=4)
    straight, line = evaluate_in(pong_run, tmp_path / "straight", **options)
    assert "| DQN, epsilon 0.05 |" in line
    stopped = tmp_path / "stopped"
    evaluate_in(pong_run, stopped, **options)
    lines = (stopped / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 4  # the settings, then one line per game
    (stopped / "evaluation.json").unlink()  # killed during game 3, half-way through writing game 2's line
    (stopped / "episodes.jsonl").write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])
    with pytest.raises(UsageError, match="partial evaluation.*--resume"):
        evaluate_in(pong_run, stopped, **options)
    with pytest.raises(UsageError, match=r"other settings \(epsilon\)"):
        evaluate_in(pong_run, stopped, **{**options, "epsilon": 0.1}, resume=True)
    with pytest.raises(UsageError, match="contradict"):
        evaluate_in(pong_run, stopped, **options, resume=True, overwrite=True)
    resumed, _ = evaluate_in(pong_run, stopped, **options, resume=True)
    for key in ("scores", "lengths", "decisions", "score_mean"):
        assert resumed[key] == straight[key], key
    games = [json.loads(line) for line in (stopped / "episodes.jsonl").read_text().splitlines()[1:]]
    assert [game["episode"] for game in games] == [0, 1, 2]
    with pytest.raises(UsageError, match="finished evaluation.* of 3 games"):
        evaluate_in(pong_run, stopped, **options, resume=True)


def test_a_resumed_evaluation_records_the_revision_of_each_game(pong_run, tmp_path):
    """Each game in the log keeps the revision it was played under, and evaluation.json counts the games per
    revision (a row resumed across commits says so; games logged before this was kept are unrecorded)."""
    from gantree.provenance import git_revision

    options = dict(episodes=3, max_episode_steps=60, quiet=True)
    out = tmp_path / "resumed"
    evaluate_in(pong_run, out, **{**options, "episodes": 2})
    lines = (out / "episodes.jsonl").read_text().splitlines()
    games = [json.loads(line) for line in lines[1:]]
    assert [game["git_revision"] for game in games] == [git_revision()] * 2
    del games[0]["git_revision"]  # a game logged by older code
    games[1]["git_revision"] = "abc1234"  # and one played at another commit
    (out / "episodes.jsonl").write_text("\n".join([lines[0], *map(json.dumps, games)]) + "\n")
    resumed, _ = evaluate_in(pong_run, out, **options, resume=True)
    assert resumed["game_revisions"] == {"unrecorded": 1, "abc1234": 1, git_revision(): 1}
    assert json.loads((out / "evaluation.json").read_text())["game_revisions"] == resumed["game_revisions"]


def test_an_mcts_evaluation_resumes_with_its_default_simulations_spelled_out(pong_run, tmp_path):
    """--simulations 64 is MCTS's default: a row played without it resumes with it (the same games)."""
    options = dict(planner="mcts", dynamics="copy", max_episode_steps=4, seed=0)
    straight, _ = evaluate_in(pong_run, tmp_path / "straight", episodes=2, **options)
    evaluate_in(pong_run, tmp_path / "grown", episodes=1, **options)
    log = tmp_path / "grown" / "episodes.jsonl"
    head, *games = log.read_text().splitlines()
    settings = json.loads(head)
    assert settings["settings"]["gamma"] == 0.99  # the planner's discount, the agent's own
    # A log from before the discount was recorded, played with --simulations 64 spelled out, resumes too.
    settings["settings"] = {**{k: v for k, v in settings["settings"].items() if k != "gamma"},
                            "planner_options": {"simulations": 64}}
    log.write_text("\n".join([json.dumps(settings), *games]) + "\n")
    grown, _ = evaluate_in(pong_run, tmp_path / "grown", episodes=2, simulations=64, resume=True, **options)
    assert grown["scores"] == straight["scores"] and grown["decisions"] == straight["decisions"]
    with pytest.raises(UsageError, match=r"other settings \(planner_options\)"):
        evaluate_in(pong_run, tmp_path / "grown", episodes=3, simulations=8, resume=True, **options)


def test_evaluation_extends_a_finished_one(pong_run, tmp_path):
    """--resume with more --episodes than a finished evaluation plays only the new games and gives the
    result of playing them all at once; fewer than its log holds is refused (the log is left whole)."""
    options = dict(epsilon=0.05, seed=1, max_episode_steps=150)
    straight, _ = evaluate_in(pong_run, tmp_path / "straight", episodes=4, **options)
    grown = tmp_path / "grown"
    evaluate_in(pong_run, grown, episodes=2, **options)
    first_games = (grown / "episodes.jsonl").read_text().splitlines()
    extended, line = evaluate_in(pong_run, grown, episodes=4, resume=True, **options)
    for key in ("scores", "lengths", "decisions", "score_mean", "episodes"):
        assert extended[key] == straight[key], key
    lines = (grown / "episodes.jsonl").read_text().splitlines()
    assert lines[:3] == first_games and len(lines) == 5  # the first two games kept as they were, not replayed
    def game_hashes(folder):
        return [json.loads(g)["game_sha1"] for g in (folder / "episodes.jsonl").read_text().splitlines()[1:]]

    assert game_hashes(grown) == game_hashes(tmp_path / "straight") and len(set(game_hashes(grown))) == 4
    assert "| 4 (4 cut at 150 steps) |" in (grown / "evaluation.md").read_text() and "| 4 (4 cut" in line
    (grown / "evaluation.json").unlink()  # a log of 4 games, resumed asking for 3
    with pytest.raises(UsageError, match="already holds game 3; pass --episodes 4"):
        evaluate_in(pong_run, grown, episodes=3, resume=True, **options)
    assert (grown / "episodes.jsonl").read_text().splitlines() == lines


def test_evaluation_refuses_to_resume_over_a_changed_model_file(pong_run, tmp_path):
    """The game log records the agent file's digest: retrained in place (same path, other weights), the
    agent is another one and --resume is refused rather than mixing its games with the old agent's."""
    import shutil

    agent = tmp_path / "agent.pt"
    shutil.copy(pong_run / "model.pt", agent)
    options = dict(episodes=1, seed=0, max_episode_steps=60)
    first, _ = evaluate_in(agent, tmp_path / "eval", **options)
    header = json.loads((tmp_path / "eval" / "episodes.jsonl").read_text().splitlines()[0])["settings"]
    assert header["agent_sha1"] == first["agent_sha1"] and first["dynamics_sha1"] is None
    state = torch.load(agent, weights_only=False)
    state["weights"] = {k: v + 1e-3 if v.is_floating_point() else v for k, v in state["weights"].items()}
    torch.save(state, agent)
    with pytest.raises(UsageError, match=r"other settings \(agent_sha1\)"):
        evaluate_in(agent, tmp_path / "eval", **{**options, "episodes": 2}, resume=True)


def test_evaluation_resumes_with_a_moved_model_file_and_not_with_an_unrecorded_one(pong_run, tmp_path):
    """Resume compares model files by digest: the same agent at another path finishes the games and the
    log then records the new path; a log without a digest (written before digests were recorded) still
    needs the path it names."""
    import shutil

    options = dict(episodes=1, seed=0, max_episode_steps=60)
    first_path, moved_path = tmp_path / "first.pt", tmp_path / "elsewhere" / "agent.pt"
    shutil.copy(pong_run / "model.pt", first_path)
    straight, _ = evaluate_in(first_path, tmp_path / "straight", **{**options, "episodes": 2})
    evaluate_in(first_path, tmp_path / "eval", **options)
    moved_path.parent.mkdir()
    first_path.rename(moved_path)
    resumed, _ = evaluate_in(moved_path, tmp_path / "eval", **{**options, "episodes": 2}, resume=True)
    assert resumed["scores"] == straight["scores"] and resumed["agent_path"] == str(moved_path)
    lines = (tmp_path / "eval" / "episodes.jsonl").read_text().splitlines()
    header = json.loads(lines[0])["settings"]
    assert header["agent_path"] == str(moved_path)
    del header["agent_sha1"]  # as a log from before the digest was recorded
    (tmp_path / "eval" / "episodes.jsonl").write_text("\n".join([json.dumps({"settings": header}), *lines[1:]]) + "\n")
    shutil.copy(moved_path, first_path)
    with pytest.raises(UsageError, match=r"other settings \(agent_path\)"):
        evaluate_in(first_path, tmp_path / "eval", **{**options, "episodes": 3}, resume=True)


def test_evaluation_records_the_learned_models_precision_and_resumes_only_in_it(tmp_path):
    """A learned model predicts in bf16 or fp32 (--bf16; default: the CPU's native one), which can change
    decisions: the game log records it, a resume in the other precision is refused, and a log written
    before it was recorded resumes in either."""
    options = dict(episodes=1, seed=0, max_episode_steps=12, planner="tree", depth=1,
                   dynamics="pretrained/pong/gan-fast.pt")
    out = tmp_path / "eval"
    first, _ = evaluate_in("pretrained/pong/dqn.pt", out, bf16=False, **options)
    header = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])["settings"]
    assert first["dynamics_precision"] == header["dynamics_precision"] == "fp32"
    assert "in bf16" not in (out / "evaluation.md").read_text()
    assert "(ties within 0.02), the model in bf16 |" in agent_table_row({**first, "dynamics_precision": "bf16"})
    with pytest.raises(UsageError, match=r"other settings \(dynamics_precision\)"):
        evaluate_in("pretrained/pong/dqn.pt", out, bf16=True, resume=True, **{**options, "episodes": 2})
    lines = (out / "episodes.jsonl").read_text().splitlines()
    del header["dynamics_precision"]  # as a log from before the precision was recorded
    (out / "episodes.jsonl").write_text("\n".join([json.dumps({"settings": header}), *lines[1:]]) + "\n")
    (out / "evaluation.json").unlink()
    resumed, _ = evaluate_in("pretrained/pong/dqn.pt", out, bf16=False, resume=True, **{**options, "episodes": 2})
    assert resumed["scores"][0] == first["scores"][0] and len(resumed["scores"]) == 2
    greedy, _ = evaluate_in("pretrained/pong/dqn.pt", tmp_path / "greedy", episodes=1, max_episode_steps=12)
    assert greedy["dynamics_precision"] is None  # no learned model
    for planner, dynamics in (("none", None), ("tree", "oracle")):  # --bf16 with no learned model: refused
        with pytest.raises(UsageError, match=r"--bf16 sets a learned model's precision; this planner has none"):
            evaluate_in("pretrained/pong/dqn.pt", tmp_path / f"refused-{planner}", episodes=1, planner=planner,
                        dynamics=dynamics, bf16=True)
    from gantree.agent_evaluation import _learned_precision
    from gantree.models.learned import load_dynamics

    members = [load_dynamics("pretrained/pong/gan.pt", bf16=False)]  # a consensus reads every member's
    mixed = load_agent("pretrained/pong/dqn.pt", planner="consensus",
                       dynamics=load_dynamics("pretrained/pong/gan-fast.pt", bf16=True), members=members)
    assert _learned_precision(mixed.planner) == "mixed"
    assert _learned_precision(load_agent("pretrained/pong/dqn.pt", planner="tree", dynamics="copy").planner) is None


def test_an_overwritten_evaluation_drops_the_old_row_first(pong_run, tmp_path, monkeypatch):
    """--overwrite stopped part way leaves no evaluation.json of the evaluation it replaced beside the new log."""
    import gantree.agent_evaluation as evaluation

    out = tmp_path / "eval"
    evaluate_in(pong_run, out, episodes=1, seed=0, max_episode_steps=60)

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluation, "evaluate_agent", stopped)
    with pytest.raises(KeyboardInterrupt):
        evaluate_in(pong_run, out, episodes=3, seed=5, max_episode_steps=60, overwrite=True)
    assert not (out / "evaluation.json").exists() and not (out / "evaluation.md").exists()
    assert json.loads((out / "episodes.jsonl").read_text().splitlines()[0])["settings"]["seed"] == 5


def test_evaluations_of_different_games_pool_into_one_row(pong_run, tmp_path):
    """Greedy games 1-2 and 3-4 played apart (sticky actions) pool into the row of games 1-4 played at once,
    frame for frame; the same game twice, or other settings, are refused; the script writes the pooled row."""
    from gantree.agent_evaluation import pool_evaluations

    options = dict(epsilon=0.0, max_episode_steps=150, protocol="machado")
    straight, _ = evaluate_in(pong_run, tmp_path / "straight", episodes=4, seed=1, **options)
    evaluate_in(pong_run, tmp_path / "first", episodes=2, seed=1, **options)
    evaluate_in(pong_run, tmp_path / "second", episodes=2, seed=3, **options)
    pooled = pool_evaluations([tmp_path / "first", tmp_path / "second"])
    for key in ("scores", "lengths", "decisions", "score_mean", "score_sem", "episodes", "truncated_episodes",
                "distinct_games", "seed", "planner", "model"):
        assert pooled[key] == straight[key], key
    assert pooled["games"] == [1, 2, 3, 4] and len(pooled["commands"]) == 2
    assert pooled["game_revisions"] == straight["game_revisions"] == {straight["git_revision"]: 4}

    def game_hashes(*folders):
        return [json.loads(g)["game_sha1"] for f in folders for g in (f / "episodes.jsonl").read_text().splitlines()[1:]]

    assert game_hashes(tmp_path / "first", tmp_path / "second") == game_hashes(tmp_path / "straight")
    assert len(set(game_hashes(tmp_path / "straight"))) > 1  # not one game four times: the check can fail
    with pytest.raises(UsageError, match="game 1 .* also in another folder"):
        pool_evaluations([tmp_path / "first", tmp_path / "straight"])
    evaluate_in(pong_run, tmp_path / "exploring", episodes=2, seed=5, **{**options, "epsilon": 0.05})
    with pytest.raises(UsageError, match=r"other settings \(epsilon\)"):
        pool_evaluations([tmp_path / "first", tmp_path / "exploring"])
    root = Path(__file__).parents[1]

    def pool_script(*folders):
        return subprocess.run([sys.executable, "scripts/agents_table.py", "--pool", str(tmp_path / "pooled"),
                               *map(str, folders)], capture_output=True, text=True, cwd=root,
                              env={**os.environ, "PYTHONPATH": str(root)})

    script = pool_script(tmp_path / "first", tmp_path / "second")
    assert script.returncode == 0, script.stderr
    assert json.loads((tmp_path / "pooled" / "evaluation.json").read_text())["scores"] == straight["scores"]
    again = pool_script(tmp_path / "first", tmp_path / "second")
    assert again.returncode == 2 and "already holds evaluation.json" in again.stderr
    typo = subprocess.run([sys.executable, "scripts/agents_table.py", "--pool", str(tmp_path / "other"), "--ignore",
                           "dynamic", str(tmp_path / "first"), str(tmp_path / "second")], capture_output=True,
                          text=True, cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    assert typo.returncode == 2 and "--ignore dynamic: not a setting that may differ in a pool" in typo.stderr
    other_protocol = subprocess.run([sys.executable, "scripts/agents_table.py", "--pool", str(tmp_path / "other"),
                                     "--ignore", "settings", str(tmp_path / "first"), str(tmp_path / "second")],
                                    capture_output=True, text=True, cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    assert other_protocol.returncode == 2 and "--ignore settings: not a setting that may differ in a pool" in other_protocol.stderr
    assert not (tmp_path / "other").exists()
    with pytest.raises(UsageError, match="pooled holds no game log"):  # a pooled row is not pooled again
        pool_evaluations([tmp_path / "pooled", tmp_path / "first"])
    log = tmp_path / "second" / "episodes.jsonl"
    played_log = log.read_text()
    head, *games = played_log.splitlines()
    header = json.loads(head)
    header["settings"]["agent_path"] = "elsewhere/dqn.pt"  # the same agent file (by digest), moved: it pools
    log.write_text("\n".join([json.dumps(header), *games]) + "\n")
    assert pool_evaluations([tmp_path / "first", tmp_path / "second"])["scores"] == straight["scores"]
    log.write_text(played_log)
    result = json.loads((tmp_path / "second" / "evaluation.json").read_text())
    (tmp_path / "second" / "evaluation.json").write_text(json.dumps({**result, "agent_sha1": "0" * 16}))
    with pytest.raises(UsageError, match="another model file"):
        pool_evaluations([tmp_path / "first", tmp_path / "second"])
    for folder, digest in (("first", "1"), ("second", "2")):  # a consensus's members, retrained in between
        path = tmp_path / folder / "evaluation.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "agent_sha1": None, "members_sha1": [digest * 16]}))
    with pytest.raises(UsageError, match=r"another model file \(members_sha1"):
        pool_evaluations([tmp_path / "first", tmp_path / "second"])
    for folder, member in (("first", "a.pt"), ("second", "b.pt")):  # one member file at two paths pools
        log = tmp_path / folder / "episodes.jsonl"
        head, *games = log.read_text().splitlines()
        header = json.loads(head)
        header["settings"]["planner_options"] = {"members": [member]}
        log.write_text("\n".join([json.dumps(header), *games]) + "\n")
        path = tmp_path / folder / "evaluation.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "members_sha1": ["1" * 16]}))
    assert pool_evaluations([tmp_path / "first", tmp_path / "second"])["scores"] == straight["scores"]


def test_evaluation_in_worker_processes(pong_run, tmp_path):
    """--workers 2: every game played once in episodes.jsonl (as each ends), the scores of one process
    (this tiny agent's Q-values are far from near-ties), the first game's video, and the oracle tree
    works in a worker."""
    one, _ = evaluate_in(pong_run, tmp_path / "one", episodes=3, epsilon=0.05, seed=2)
    two, _ = evaluate_in(pong_run, tmp_path / "two", episodes=3, epsilon=0.05, seed=2, workers=2, video=True)
    assert two["scores"] == one["scores"] and two["lengths"] == one["lengths"]
    import imageio.v2 as imageio

    with imageio.get_reader(tmp_path / "two" / "episode0.mp4", format="FFMPEG") as video:  # written by a worker
        assert sum(1 for _ in video.iter_data()) == two["lengths"][0]
    games = [json.loads(line) for line in (tmp_path / "two" / "episodes.jsonl").read_text().splitlines()[1:]]
    assert sorted(game["episode"] for game in games) == [0, 1, 2]
    oracle, _ = evaluate_in(pong_run, tmp_path / "oracle", episodes=2, planner="tree", dynamics="oracle",
                                   seed=2, workers=2, max_episode_steps=300)
    assert len(oracle["scores"]) == 2 and oracle["decisions"] == sum(oracle["lengths"])
    with pytest.raises(UsageError, match="--workers"):
        evaluate_in(pong_run, tmp_path / "bad", episodes=2, workers=0)


def test_evaluation_in_worker_processes_shows_the_games_in_progress(pong_run, tmp_path, monkeypatch, capsys):
    """--workers: the workers' games in progress reach the parent's status lines (a long game is never
    silent), beside one line per finished game."""
    from gantree import progress

    monkeypatch.setattr(progress, "LOG_EVERY_S", 0.0)  # status lines every second, not every minute
    evaluate_in(pong_run, tmp_path / "two", episodes=2, planner="tree", dynamics="oracle", seed=2, workers=2,
                max_episode_steps=1500, quiet=False)
    lines = capsys.readouterr().err.splitlines()
    assert any(re.match(r"evaluate: [01] of 2 games done; game [01]: step [\d,]+, score ", line) for line in lines), lines
    assert any(re.match(r"evaluate: 2 of 2 games done; game [01] scored ", line) for line in lines)  # as they end


def test_training_with_the_tree_planner(tmp_path):
    summary = short_run(tmp_path / "tree", game="pong", planner="tree", dynamics="oracle", agent_steps=120,
                        learning_starts_agent_steps=60, epsilon_start=0.2)
    assert summary["planner"] == "tree" and summary["gradient_steps"] == (120 - 60) // 4 + 1


def test_a_tree_run_is_not_resumed_over_a_model_changed_since(tmp_path):
    """The planner's model file trained on at the same path: resuming would plan over another model than
    the run began with, so it is refused (the file's digest is in every checkpoint)."""
    model = tmp_path / "gan.pt"
    model.write_bytes(Path("pretrained/pong/gan-fast.pt").read_bytes())
    options = dict(game="pong", planner="tree", dynamics=str(model), learning_starts_agent_steps=30, bf16=False)
    short_run(tmp_path / "run", **options, agent_steps=40)
    model.write_bytes(Path("pretrained/pong/gan.pt").read_bytes())
    with pytest.raises(UsageError, match=f"--dynamics {model} changed since the run began"):
        short_run(tmp_path / "run", **options, agent_steps=80, resume=True)


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


class FakeDynamics:
    history = 1
    action_history = 0
    name = "fake"

    def __init__(self, frame_shape=(84, 84), num_actions=6):
        self.frame_shape = frame_shape
        self.num_actions = num_actions

    def step(self, frames, actions):
        return Step(frames[:, -1].clone())


def test_load_agent_plans_at_the_discount_the_agent_was_trained_with(tmp_path, pong_run):
    """A rule fitted for an agent weighs gamma^d at that agent's gamma: load_agent reads it from the checkpoint."""
    assert load_agent(pong_run, planner="tree", dynamics="copy").planner.config.gamma == 0.99
    state = load_checkpoint(pong_run / "model.pt", kind="agent")
    train_config = json.loads(state["train_config"])
    state["train_config"] = json.dumps({**train_config, "gamma": 0.9})
    torch.save(state, tmp_path / "model.pt")
    assert load_agent(tmp_path / "model.pt", planner="tree", dynamics="copy").planner.config.gamma == 0.9
    assert load_agent(tmp_path / "model.pt", planner="tree", dynamics="copy", gamma=0.5).planner.config.gamma == 0.5
    del state["train_config"]
    torch.save(state, tmp_path / "model.pt")
    assert load_agent(tmp_path / "model.pt", planner="tree", dynamics="copy").planner.config.gamma == 0.99


@pytest.mark.parametrize(
    "options,message",
    [
        (dict(planner="tree", depth=0, dynamics="copy"), "depth must be an integer in 1..64"),
        (dict(planner="tree", dynamics="nonsense"), "unknown dynamics 'nonsense'"),
        (dict(planner="tree", dynamics="oracle"), "pass the env the agent plays in"),
        (dict(planner="tree"), "planner 'tree' needs dynamics"),
        (dict(planner="beam", dynamics="copy"), "unknown planner 'beam'; choose one of None, 'none', 'tree', 'mcts'"),
        (dict(planner="mcts"), "planner 'mcts' needs dynamics"),
        (dict(planner="tree", dynamics="copy", simulations=8), "the tree planner takes no option simulations"),
        (dict(simulations=8), r"the DQN alone \(planner none\) takes no option simulations"),
        (dict(depth=3), r"the DQN alone \(planner none\) takes no option depth"),
        (dict(tie_tolerance=0.5, blend=0.5), r"the DQN alone \(planner none\) takes no option tie_tolerance, blend"),
        (dict(gamma=0.9), "gamma is a planner's option"),
        (dict(planner="tree", dynamics="copy", tie_tolerance="0.1"), r"tie_tolerance must be a number, got '0.1' \(str\)"),
        (dict(planner="tree", dynamics="copy", blend="0.5"), r"blend must be a number, got '0.5'"),
        (dict(planner="mcts", dynamics="copy", c_puct="x"), "c_puct must be a number"),
        (dict(epsilon="0.1"), "epsilon must be a number"),
        (dict(seed=-1), "seed must be a non-negative integer, got -1"),
        (dict(game="pong"), "load_agent takes the game from the agent checkpoint"),
        (dict(planner="mcts", dynamics="copy", simulations=0), "simulations must be an integer >= 1"),
        (dict(dynamics="copy"), "without a planner"),
        (dict(planner="tree", dynamics=FakeDynamics(frame_shape=(64, 64))), r"frames \(64, 64\), the agent on frames \(84, 84\)"),
        (dict(planner="tree", dynamics=FakeDynamics(num_actions=4)), "has 4 actions, the agent 6"),
        (dict(env=("breakout", 84)), "the env gives frames"),
        (dict(env=("pong", 64)), "the env gives frames"),
    ],
)
def test_load_agent_errors(pong_run, options, message):
    if isinstance(options.get("env"), tuple):
        game, size = options["env"]
        options = {**options, "env": make_env(game, frame_size=size)}
    with pytest.raises(UsageError, match=message):
        load_agent(pong_run, **options)


def test_agent_and_evaluation_errors(pong_run):
    agent = load_agent(pong_run)
    with pytest.raises(UsageError, match="uint8 observations"):
        agent.act(np.zeros((64, 64), np.uint8))
    with pytest.raises(UsageError, match="epsilon"):
        Agent(agent.qnet, epsilon=2.0)
    oracle_env, other_env = make_env("pong"), make_env("pong")
    oracle_agent = load_agent(pong_run, planner="tree", dynamics="oracle", env=oracle_env)
    with pytest.raises(UsageError, match="oracle plans on another env"):
        evaluate_agent(oracle_agent, other_env, episodes=1)
    for options, message in ((dict(episodes=1.5), "episodes must be an integer >= 1, got 1.5"),
                             (dict(episodes="2"), "episodes must be an integer >= 1, got '2'"),
                             (dict(episodes=1, seed=-1), "seed must be a non-negative integer, got -1"),
                             (dict(episodes=1, epsilon="0.1"), "epsilon must be a number")):
        with pytest.raises(UsageError, match=message):
            evaluate_agent(agent, other_env, **options)


@pytest.mark.parametrize(
    "options,message",
    [
        (dict(agent_steps=0), "--agent-steps must be positive"),
        (dict(epsilon_end=1.5), "epsilons must be in"),
        (dict(planner="tree", dynamics="missing.pt"), "--dynamics 'missing.pt'"),
        (dict(depth=0), "--depth must be an integer in 1..64"),
        (dict(frame_size="big"), "--frame-size"),
        (dict(game="pongg"), "unknown game"),
        (dict(buffer_agent_steps=10**9, frame_size="full"), "lower --buffer-agent-steps"),
        (dict(planner="consensus"), "--planner consensus plans over several models"),
        (dict(simulations=8), "--simulations is MCTS's option, not --planner none's"),
    ],
)
def test_train_agent_errors(tmp_path, options, message):
    with pytest.raises(UsageError, match=message):
        train_agent(TrainAgentConfig(out=tmp_path / "bad", **{**FAST, **options}))
    assert not (tmp_path / "bad").exists()


def test_sigterm_stops_at_a_checkpoint_and_resumes(tmp_path):
    """SIGTERM (a session or job scheduler stopping the run): a checkpoint at the step it stopped,
    exit 130 with the resume command; --resume then finishes the run."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    command = [sys.executable, "-m", "gantree.cli", "train-agent", "--game", "pong", "--out", str(out),
               "--agent-steps", "100000", "--learning-starts-agent-steps", "100", "--buffer-agent-steps", "2000",
               "--eval-episodes", "0", "--noop-max", "0", "--no-progress", "--no-tensorboard", "--save-replay",
               "--log-every-agent-steps", "100", "--checkpoint-minutes", "60"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not ((out / "metrics.jsonl").exists()
                                          and '"train"' in (out / "metrics.jsonl").read_text()):
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "stopped by SIGTERM at agent step" in stdout and "--resume" in stdout
    checkpoints = sorted((out / "checkpoints").glob("ckpt-*.pt"))
    assert len(checkpoints) == 1  # only the stop wrote one (60-minute interval, no evaluations)
    state = load_checkpoint(checkpoints[0], kind="agent")
    stopped_at = state["counters"]["agent_steps"]
    assert stopped_at >= 100 and state["replay"] is not None
    assert f"agent step {stopped_at:,}" in stdout
    resumed = subprocess.run(command[:9] + [str(stopped_at + 50)] + command[10:] + ["--resume"], capture_output=True,
                             text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"from agent step {stopped_at}" in resumed.stdout and "with its replay buffer" in resumed.stdout
    assert json.loads((out / "summary.json").read_text())["agent_steps"] == stopped_at + 50


def test_a_game_counts_the_overrides_that_change_the_emulators_course():
    """Overriding Pong's NOOP with its twin FIRE is an override but not an effective one; RIGHT is both.
    Counting them leaves the game as it would have been."""
    from types import SimpleNamespace

    from gantree.agent_evaluation import agent_table_row
    from gantree.playing import _Game, game_statistics

    def play(env, plans):
        observation, _ = env.reset(seed=5)
        game = _Game(0, observation)
        frames = []
        for plan in plans:
            game.step(env, plan.action, plan, 1.0)
            frames.append(game.observation.copy())
        return game, np.stack(frames)

    plans = ([SimpleNamespace(action=0, greedy_action=0, overrode=False)] * 60
             + [SimpleNamespace(action=1, greedy_action=0, overrode=True)] * 20
             + [SimpleNamespace(action=2, greedy_action=0, overrode=True)] * 20)
    game, frames = play(make_env("pong"), plans)
    record = game.record(False)
    assert record["overrides"] == 40 and 0 < record["effective_overrides"] <= 20
    _, unplanned = play(make_env("pong"), [SimpleNamespace(action=p.action, greedy_action=p.action, overrode=False)
                                           for p in plans])
    np.testing.assert_array_equal(frames, unplanned)
    stats = game_statistics([record])
    assert stats["override_rate"] == 0.4 and stats["effective_override_rate"] == record["effective_overrides"] / 100
    row = agent_table_row({**stats, "game": "pong", "depth": 1, "tie_tolerance": 0.0, "dynamics": "m.pt"})
    assert f"40.0% ({record['effective_overrides']:.1f}% effective)" in row
    old = {k: v for k, v in record.items() if k != "effective_overrides"}  # a log from before the count
    assert game_statistics([old, record])["effective_override_rate"] is None
