import numpy as np
import pytest

from gantree.data.collect import CollectOptions, RandomPolicy, collect
from gantree.envs import env_settings


def make_dataset(path, game="breakout", steps=1200, seed=0, envs=1, counterfactual=False, pairs=0, **options):
    settings = env_settings(game, **options)
    collect(settings, path, steps, RandomPolicy(settings.num_actions),
            CollectOptions(seed=seed, envs=envs, progress=False, counterfactual=counterfactual, pairs=pairs))
    return path


@pytest.fixture(scope="session")
def pong_dataset(tmp_path_factory):
    """About 3 random Pong episodes, 84x84 gray, paper protocol."""
    return make_dataset(tmp_path_factory.mktemp("pong") / "data", game="pong", steps=2500)


@pytest.fixture(scope="session")
def pong_counterfactual(tmp_path_factory):
    """600 random Pong steps with every action's next frame at each (collect --counterfactual)."""
    return make_dataset(tmp_path_factory.mktemp("pong-cf") / "data", game="pong", steps=600, counterfactual=True)


@pytest.fixture(scope="session")
def pong_pairs(tmp_path_factory):
    """600 random Pong steps with siblings and one two-step action pair at each (--counterfactual-pairs 1)."""
    return make_dataset(tmp_path_factory.mktemp("pong-pairs") / "data", game="pong", steps=600, counterfactual=True,
                        pairs=1)


@pytest.fixture(scope="session")
def breakout_dataset(tmp_path_factory):
    """A dozen short random Breakout episodes (so every split has episodes)."""
    return make_dataset(tmp_path_factory.mktemp("breakout") / "data", game="breakout", steps=2500)


def episode_bytes(path):
    return {p.name: p.read_bytes() for p in sorted((path / "episodes").glob("*.npz"))}


@pytest.fixture
def rng():
    return np.random.default_rng(0)
