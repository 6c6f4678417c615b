"""N environments side by side (``evaluate --envs``, ``train-agent --envs``): the agents decide together,
the planner searches all roots in one call, and the games and runs are those of one environment."""

import json

import numpy as np
import pytest
import torch

from gantree.agent_evaluation import evaluate_to_folder
from gantree.agents import AgentBatch, load_agent
from gantree.configs import EvaluateConfig
from gantree.envs import AtariEnv, make_env
from gantree.errors import UsageError
from gantree.playing import evaluate_agent, evaluation_settings
from gantree.training.checkpoint import load_checkpoint
from gantree.training.dqn import TrainAgentConfig, train_agent
from gantree.training.replay import ReplayBuffers

FAST = dict(eval_episodes=0, progress=False, tensorboard=False, buffer_agent_steps=2_000, noop_max=0,
            learning_starts_agent_steps=60, target_update_every_agent_steps=50)


def run(out, **options):
    return train_agent(TrainAgentConfig(out=out, **{**FAST, "agent_steps": 201, **options}))


@pytest.fixture(scope="module")
def agent_path(tmp_path_factory):
    out = tmp_path_factory.mktemp("envs") / "pong"
    run(out, game="pong", seed=5)
    return out


def games(out):
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()[1:]]


@pytest.mark.parametrize("planner,dynamics", [("none", "copy"), ("tree", "copy"), ("tree", "oracle")])
def test_evaluate_with_envs_plays_the_games_of_one_env(agent_path, tmp_path, planner, dynamics):
    """Games 0-3 on real Pong frames, 3 at a time: the same frames, actions and scores game by game as one
    at a time (epsilon > 0: each game's random actions come from its own generator); the oracle gets one
    emulator per env."""
    options = dict(episodes=4, epsilon=0.1, seed=7, max_episode_steps=40, planner=planner, dynamics=dynamics,
                   quiet=True)
    one, _ = evaluate_to_folder(EvaluateConfig(agent_path, tmp_path / "one", **options))
    three, _ = evaluate_to_folder(EvaluateConfig(agent_path, tmp_path / "three", envs=3, **options))
    assert [g["game_sha1"] for g in games(tmp_path / "three")] == [g["game_sha1"] for g in games(tmp_path / "one")]
    for key in ("scores", "lengths", "decisions", "override_rate", "distinct_games"):
        assert three[key] == one[key], key
    assert [g["episode"] for g in games(tmp_path / "three")] == sorted(g["episode"] for g in games(tmp_path / "three"))


def test_agent_batch_plans_all_roots_in_one_model_call(agent_path):
    """A tree over a model that plans many roots: one batched call per depth for all N agents."""
    agent = load_agent(agent_path, planner="tree", depth=2, dynamics="copy")
    batch = AgentBatch(agent, 4)
    envs = [make_env("pong") for _ in range(4)]
    observations = [env.reset(seed=k)[0] for k, env in enumerate(envs)]
    for k, env in enumerate(envs):  # four different screens (the ball and paddles elsewhere), so that a root's
        for _ in range(60 + 15 * k):  # values mixed up with another's would show
            observations[k] = env.step(2 + k % 2)[0]
    actions = batch.act(observations)
    plans = batch.last_plans
    assert len(actions) == 4 and all(0 <= a < 6 for a in actions)
    assert all(plan.model_calls == 2 for plan in plans)  # depth 2: two expand calls shared by the 4 roots
    alone_values = []
    for index in range(len(envs)):  # the same decision and root values as the agent alone at each root
        alone = load_agent(agent_path, planner="tree", depth=2, dynamics="copy")
        alone.reset()
        assert alone.act(observations[index]) == actions[index]
        torch.testing.assert_close(plans[index].root_values, alone.last_plan.root_values, rtol=0, atol=1e-7)
        torch.testing.assert_close(plans[index].root_q, alone.last_plan.root_q, rtol=0, atol=1e-7)
        alone_values.append(alone.last_plan.root_values)
    gaps = [float((a - b).abs().max()) for n, a in enumerate(alone_values) for b in alone_values[n + 1:]]
    assert min(gaps) > 1e-6  # the roots are told apart, by far more than the tolerance above
    assert torch.equal(torch.from_numpy(batch.histories[2].frames[-1]), torch.from_numpy(observations[2]))
    following = [envs[i].step(actions[i])[0] for i in (1, 2)]
    before = [h.frames.copy() for h in batch.histories]
    assert len(batch.act(following, [1, 2])) == 2  # a subset decides on its own; the others wait
    assert np.array_equal(batch.histories[0].frames, before[0]) and np.array_equal(batch.histories[3].frames, before[3])
    for index, observation in zip((1, 2), following):
        assert np.array_equal(batch.histories[index].frames[-1], observation)
        assert np.array_equal(batch.histories[index].frames[-2], observations[index])
    with pytest.raises(UsageError, match="2 observations for 3 agents"):
        batch.act(observations[:2], [0, 1, 2])
    oracle = load_agent(agent_path, planner="tree", dynamics="oracle", env=envs[0])
    with pytest.raises(UsageError, match="one planner per environment"):
        AgentBatch(oracle, 2)
    with pytest.raises(UsageError, match="oracle plans on another env"):
        evaluate_agent(AgentBatch(oracle, 2, [oracle.planner, oracle.planner]), envs[:2], episodes=2)


def test_replay_rings_sample_as_one():
    """Two rings of real frames: one ring samples exactly as a plain buffer; two share a batch by the
    transitions they hold, and no sample mixes rings."""
    env = make_env("pong")
    rings = ReplayBuffers(2, 400, env.settings.frame_shape, 4, 6)
    rng = np.random.default_rng(0)
    for index, steps in ((0, 150), (1, 50)):
        observation, _ = env.reset(seed=index)
        rings[index].start_episode(observation)
        for step in range(steps):
            observation, reward, *_ = env.step(int(rng.integers(6)))
            rings[index].add(index, float(index), False, observation, episode_end=step == steps - 1)
    assert rings.transitions == 200 and len(rings) == 202
    obs, actions, rewards, steps, next_obs, dones = rings.sample_n_step(1000, 3, np.random.default_rng(1))
    assert obs.shape == (1000, 4, 84, 84) and rewards.shape == (1000, 3)
    share = float((actions == 1).float().mean())
    assert 0.2 < share < 0.3  # ~50 of 200 transitions
    assert torch.equal(rewards[actions == 0], torch.zeros_like(rewards[actions == 0]))  # ring 0's rewards only
    single = ReplayBuffers(1, 400, env.settings.frame_shape, 4, 6)
    single.rings[0] = rings[0]
    a = single.sample_n_step(8, 3, np.random.default_rng(2))
    b = rings[0].sample_n_step(8, 3, np.random.default_rng(2))
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_training_with_envs_counts_steps_and_resumes_exactly(tmp_path, capsys):
    """--envs 3 over the copy tree, 201 agent steps (not a multiple of 3): exactly 201, logged where the
    count passes each multiple of --log-every-agent-steps; a run stopped at its checkpoint and resumed
    ends with the same weights, counters and final evaluation (2 games side by side; random actions,
    so they are short to play)."""
    options = dict(game="pong", seed=2, envs=3, planner="tree", dynamics="copy", save_replay=True,
                   log_every_agent_steps=50, eval_every_agent_steps=0, eval_episodes=2, eval_epsilon=1.0,
                   epsilon_start=0.5, epsilon_end=0.5)
    straight = run(tmp_path / "straight", **options)
    assert straight["agent_steps"] == 201 and straight["final_eval"]["episodes"] == 2
    records = [json.loads(line) for line in (tmp_path / "straight" / "metrics.jsonl").open()]
    assert [r["agent_steps"] for r in records if r["event"] == "train"] == [51, 102, 150, 201]
    assert {r["env"] for r in records if r["event"] == "episode"} <= {0, 1, 2}
    run(tmp_path / "stopped", **{**options, "agent_steps": 99})
    resumed = run(tmp_path / "stopped", **options, resume=True)
    assert resumed["agent_steps"] == 201 and resumed["gradient_steps"] == straight["gradient_steps"]
    a = load_checkpoint(tmp_path / "straight" / "model.pt", kind="agent")
    b = load_checkpoint(tmp_path / "stopped" / "model.pt", kind="agent")
    for key in a["weights"]:
        assert torch.equal(a["weights"][key], b["weights"][key]), key
    assert resumed["final_eval"]["scores"] == straight["final_eval"]["scores"]
    with pytest.raises(UsageError, match="envs"):
        run(tmp_path / "stopped", **{**options, "envs": 2, "agent_steps": 300}, resume=True)
    capsys.readouterr()


def test_envs_one_trains_as_before(tmp_path):
    """--envs 1 is the single-env trainer: same run as the default."""
    a = run(tmp_path / "a", game="pong", seed=1, agent_steps=120)
    b = run(tmp_path / "b", game="pong", seed=1, envs=1, agent_steps=120)
    assert a["gradient_steps"] == b["gradient_steps"]
    wa = load_checkpoint(tmp_path / "a" / "model.pt", kind="agent")["weights"]
    wb = load_checkpoint(tmp_path / "b" / "model.pt", kind="agent")["weights"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.parametrize("options,message", [
    (dict(envs=0), "--envs must be an integer in 1..256"),
    (dict(envs=2, workers=2), "choose one"),
])
def test_evaluate_envs_errors(agent_path, tmp_path, options, message):
    with pytest.raises(UsageError, match=message):
        evaluate_to_folder(EvaluateConfig(agent_path, tmp_path / "bad", episodes=2, quiet=True, **options))


def test_train_agent_envs_errors(tmp_path):
    with pytest.raises(UsageError, match="--envs must be"):
        run(tmp_path / "bad", envs=0)
    with pytest.raises(UsageError, match="leaves under 16 per env"):
        run(tmp_path / "bad2", envs=200, buffer_agent_steps=2000)


def test_evaluating_an_agent_batch_leaves_its_generators_as_they_were(agent_path):
    """Each game draws its random actions from a generator of its own: the caller's batch keeps its generators
    (and what they would draw next), as a single agent keeps its own."""
    agent = load_agent(agent_path)
    batch = AgentBatch(agent, 2)
    before = list(batch.rngs)
    states = [rng.bit_generator.state for rng in before]
    settings = evaluation_settings(agent.settings, "paper", max_episode_steps=20)
    envs = [AtariEnv(settings) for _ in range(2)]
    evaluate_agent(batch, envs, episodes=2, epsilon=0.5)
    assert all(a is b for a, b in zip(batch.rngs, before, strict=True))
    assert [rng.bit_generator.state for rng in batch.rngs] == states
