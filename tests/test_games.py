"""The seed's other two games, Ms. Pac-Man and BeamRider (9 actions each, where Pong and Breakout have 6
and 4): real frames through the whole pipeline, collect -> train-model -> eval-model -> train-agent ->
one planned decision over the trained model."""

from dataclasses import replace

import numpy as np
import pytest

from gantree.agents import load_agent
from gantree.configs import EvalModelConfig, TrainAgentConfig, TrainModelConfig
from gantree.data.collect import CollectOptions, RandomPolicy, collect
from gantree.data.episodes import open_dataset
from gantree.envs import AtariEnv, env_settings
from gantree.evaluation import run_eval_model
from gantree.training.dqn import train_agent
from gantree.training.dynamics import train_model


@pytest.mark.parametrize("game", ["ms_pacman", "beam_rider"])
def test_the_pipeline_with_nine_actions(game, tmp_path):
    settings = replace(env_settings(game), max_episode_steps=150)  # short games: every split gets some
    assert settings.num_actions == 9
    collect(settings, tmp_path / "data", 900, RandomPolicy(9), CollectOptions(seed=0, progress=False))
    dataset = open_dataset(tmp_path / "data")
    assert dataset.num_actions == 9 and dataset.game == game
    episode = dataset.episode(0)
    assert episode.frames.dtype == np.uint8 and episode.frames.shape[1:] == (84, 84)
    assert episode.frames.std() > 0 and set(np.unique(episode.actions)) <= set(range(9))

    train_model(TrainModelConfig(data=tmp_path / "data", out=tmp_path / "gan", preset="tiny", iterations=2,
                                 eval_every=2, eval_windows=8, progress=False))
    report = run_eval_model(EvalModelConfig(checkpoint=[tmp_path / "gan" / "model.pt"], data=tmp_path / "data",
                                            out=tmp_path / "prediction", horizon=2, windows=8, progress=False))
    assert set(report.metrics) == {"gan", "copy_last"} and set(report.metrics["gan"]) == {1, 2}
    assert report.game == game and all(np.isfinite(report.metrics["gan"][h]["psnr"]) for h in (1, 2))

    train_agent(TrainAgentConfig(out=tmp_path / "dqn", game=game, agent_steps=120, learning_starts_agent_steps=60,
                                 buffer_agent_steps=500, eval_episodes=0, noop_max=0, progress=False,
                                 tensorboard=False))
    env = AtariEnv(settings)
    agent = load_agent(tmp_path / "dqn", planner="tree", depth=1, dynamics=tmp_path / "gan" / "model.pt", env=env)
    observation, _ = env.reset(seed=0)
    plan = agent.plan(observation)
    assert plan.root_values.shape == (9,) and plan.root_q.shape == (9,) and 0 <= plan.action < 9
    assert plan.first_frames.shape == (9, 84, 84)
