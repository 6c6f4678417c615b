"""The reward and termination head: learns rewards and game overs, loads with its dynamics, feeds the planner."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gantree.errors import UsageError
from gantree.models.dynamics import to_unit
from gantree.models.learned import load_dynamics
from gantree.models.reward import RewardHead, RewardHeadConfig, reward_class
from gantree.training.dynamics import TrainModelConfig, train_model
from gantree.training.reward import EVENT_FRACTION, TrainRewardConfig, prior_shift, train_reward


@pytest.fixture(scope="module")
def pong_model(pong_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("pong-model") / "run"
    train_model(TrainModelConfig(data=pong_dataset, out=out, preset="tiny", iterations=5, eval_windows=16,
                                 progress=False))
    return out / "model.pt"


def test_head_overfits_real_reward_windows(pong_dataset):
    """On fixed real Pong windows (half of them with a point scored), a small head learns which."""
    from gantree.data.episodes import open_dataset

    windows = open_dataset(pong_dataset).windows("train")
    rewards = windows.rewards[windows.positions]
    scored, quiet = np.flatnonzero(rewards != 0)[:16], np.flatnonzero(rewards == 0)[::53][:16]
    assert len(scored) == 16 and len(quiet) == 16
    batch = windows.batch(np.concatenate([scored, quiet]))
    frames = to_unit(batch["frames"])
    torch.manual_seed(0)
    head = RewardHead(RewardHeadConfig(num_actions=6, feature_maps=(8, 16, 16), hidden=32))
    optimizer = torch.optim.Adam(head.parameters(), 3e-3)
    target = reward_class(batch["reward"])
    for _ in range(150):
        logits, done = head(frames, batch["actions"])
        loss = F.cross_entropy(logits, target) + F.binary_cross_entropy_with_logits(done, batch["done"].float())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    reward, _ = head.predict(frames, batch["actions"])
    assert (reward == torch.sign(batch["reward"])).float().mean() >= 0.9


def test_prior_shift_undoes_oversampling():
    """With a quarter of the batches drawn from events, shifted logits recover the true frequencies."""
    rewards = np.zeros(1000, np.float32)
    rewards[:10], rewards[10:40] = 1.0, -1.0
    dones = np.zeros(1000, bool)
    dones[:5] = True
    events = np.flatnonzero((rewards != 0) | dones)
    shift = prior_shift(rewards, dones, events).numpy()
    true = np.array([30.5, 960.5, 10.5]) / 1001.5
    sampled = (1 - EVENT_FRACTION) * true + EVENT_FRACTION * np.array([30, 0, 10]) / 40
    np.testing.assert_allclose(shift[:3], np.log(true) - np.log(sampled), rtol=1e-5)
    # A classifier that learned the sampled frequencies exactly then predicts the true ones.
    np.testing.assert_allclose(np.exp(np.log(sampled) + shift[:3]), true, rtol=1e-5)
    # A batch of 6 draws 2 of its windows from events (1/3, not a quarter): the shift undoes that share.
    third = (2 / 3) * true + (1 / 3) * np.array([30, 0, 10]) / 40
    np.testing.assert_allclose(np.exp(np.log(third) + prior_shift(rewards, dones, events, 1 / 3).numpy()[:3]), true,
                               rtol=1e-5)


def test_train_reward_adds_a_head_the_planner_uses(pong_dataset, pong_model, tmp_path):
    summary = train_reward(TrainRewardConfig(data=pong_dataset, dynamics=pong_model, out=tmp_path / "head",
                                             iterations=20, batch_size=16, eval_every=10, progress=False))
    assert summary["train_reward_steps"] > 0 and 0.0 <= summary["val/reward_accuracy"] <= 1.0
    dynamics = load_dynamics(tmp_path / "head" / "model.pt")
    assert dynamics.reward_head is not None and load_dynamics(pong_model).reward_head is None
    frames = torch.zeros(5, 4, 84, 84, dtype=torch.uint8)
    step = dynamics.step(frames, torch.zeros(5, 2, dtype=torch.int64))
    assert step.next_frame.shape == (5, 84, 84) and step.reward.dtype == torch.float32
    assert set(step.reward.tolist()) <= {-1.0, 0.0, 1.0} and step.done.dtype == torch.bool
    from gantree.models.qnet import QNetConfig, QNetwork
    from gantree.planning.tree import TreePlanner, TreeSearchConfig

    qnet = QNetwork(QNetConfig(num_actions=6))
    plan = TreePlanner(dynamics, qnet.q_values, 6, TreeSearchConfig(depth=1)).plan(np.zeros((4, 84, 84), np.uint8),
                                                                                   [0, 0])
    assert plan.value_mode == "return"
    with pytest.raises(UsageError, match="already holds"):
        train_reward(TrainRewardConfig(data=pong_dataset, dynamics=pong_model, out=tmp_path / "head", progress=False))


def test_train_reward_refuses_a_mismatched_dataset(breakout_dataset, pong_model, tmp_path):
    with pytest.raises(UsageError, match="actions"):
        train_reward(TrainRewardConfig(data=breakout_dataset, dynamics=pong_model, out=tmp_path / "x", progress=False))
    with pytest.raises(UsageError, match="--iterations"):
        train_reward(TrainRewardConfig(data=breakout_dataset, dynamics=pong_model, out=tmp_path / "y", iterations=0))


def test_train_reward_is_a_resumable_run(pong_dataset, pong_model, tmp_path, monkeypatch):
    """train-reward runs in the one run loop: config.json and checkpoints, and 10 + 10 iterations resumed
    give the head of 20 straight (the same batches, the same Adam state)."""
    from gantree.checkpoints import load_checkpoint

    options = dict(data=pong_dataset, dynamics=pong_model, batch_size=8, eval_every=10, progress=False,
                   tensorboard=False)
    train_reward(TrainRewardConfig(out=tmp_path / "straight", iterations=20, **options))
    train_reward(TrainRewardConfig(out=tmp_path / "stopped", iterations=10, **options))
    assert (tmp_path / "stopped" / "config.json").exists() and list((tmp_path / "stopped" / "checkpoints").glob("*.pt"))
    with pytest.raises(UsageError, match=r"options differ from the run's \(lr\)"):
        train_reward(TrainRewardConfig(out=tmp_path / "stopped", iterations=20, resume=True, **{**options, "lr": 0.1}))
    from gantree.training.reward import RewardTrainer

    steps, step = [], RewardTrainer.step
    monkeypatch.setattr(RewardTrainer, "step", lambda self, run: steps.append(1) or step(self, run))
    summary = train_reward(TrainRewardConfig(out=tmp_path / "stopped", iterations=20, resume=True, **options))
    assert summary["iterations"] == 20 and len(steps) == 10  # from its checkpoint at 10, not from the seed
    straight = load_checkpoint(tmp_path / "straight" / "model.pt")["reward_head"]["weights"]
    resumed = load_checkpoint(tmp_path / "stopped" / "model.pt")["reward_head"]["weights"]
    assert straight.keys() == resumed.keys() and all(torch.equal(straight[k], resumed[k]) for k in straight)


def test_train_reward_resume_refuses_a_dataset_grown_since(pong_dataset, pong_model, tmp_path):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(pong_dataset, data)
    options = dict(data=data, dynamics=pong_model, batch_size=8, eval_every=10, progress=False, tensorboard=False)
    train_reward(TrainRewardConfig(out=tmp_path / "run", iterations=2, **options))
    files = sorted((data / "episodes").glob("*.npz"))
    shutil.copy(files[0], files[0].with_name(f"{len(files):0{len(files[0].stem)}d}.npz"))  # as collect --resume adds
    with pytest.raises(UsageError, match=f"now holds {len(files) + 1} episodes, the run trained on {len(files)}"):
        train_reward(TrainRewardConfig(out=tmp_path / "run", iterations=4, resume=True, **options))


def test_a_head_drops_the_decision_rule_fitted_without_it(pong_dataset, pong_model, tmp_path):
    """eval-planner --export stores a rule fitted on Q-valued leaves; with a reward head the tree backs up rewards
    too (another scale), so train-reward's model.pt carries no rule: planners fall back to their defaults."""
    from gantree.checkpoints import load_checkpoint, save_checkpoint

    state = load_checkpoint(pong_model, kind="dynamics")
    save_checkpoint({**state, "planning": {"depth": 2, "blend": 0.5, "tie_tolerance": 0.001}}, tmp_path / "planned.pt")
    assert load_checkpoint(tmp_path / "planned.pt", kind="dynamics")["planning"]["blend"] == 0.5
    train_reward(TrainRewardConfig(data=pong_dataset, dynamics=tmp_path / "planned.pt", out=tmp_path / "run",
                                   iterations=2, batch_size=8, eval_every=2, progress=False, tensorboard=False))
    saved = load_checkpoint(tmp_path / "run" / "model.pt", kind="dynamics")
    assert saved.get("planning") is None and saved["reward_head"] is not None


def test_a_head_refuses_frames_too_small_for_its_convolutions():
    with pytest.raises(UsageError, match="32x32 are too small for the reward head"):
        RewardHead(RewardHeadConfig(num_actions=6, frame_height=32, frame_width=32))
    RewardHead(RewardHeadConfig(num_actions=6, frame_height=36, frame_width=36))  # the smallest that fits
