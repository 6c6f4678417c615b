"""The value reader (gantree train-value-reader): a Q-network distilled to read a model's predicted frames,
stored with the model and used by planners at the model's nodes only. Real Pong frames, shipped models."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from gantree.agents import load_agent
from gantree.checkpoints import load_checkpoint, save_checkpoint
from gantree.configs import TrainValueReaderConfig
from gantree.errors import UsageError
from gantree.models.dynamics import open_loop_rollout
from gantree.models.learned import load_dynamics
from gantree.training.value_reader import (
    ReaderTrainer,
    rollout_actions,
    sibling_predictions,
    sibling_stacks,
    stacks,
    train_value_reader,
)

PONG_DQN = "pretrained/pong/dqn.pt"
PONG_GAN = "pretrained/pong/gan.pt"


def config(data, out, **overrides):
    options = dict(agent=PONG_DQN, dynamics=PONG_GAN, data=data, out=out, iterations=4, batch_size=4, horizon=2,
                   eval_every=2, eval_windows=8, progress=False, tensorboard=False)
    return TrainValueReaderConfig(**{**options, **overrides})


def test_stacks_end_in_the_predicted_frames():
    frames = torch.arange(4)[None, :, None, None].expand(1, 4, 2, 2).to(torch.uint8)  # x_{t-3..t} = 0..3
    batch = {"frames": frames, "next_frames": (10 + torch.arange(3))[None, :, None, None].expand(1, 3, 2, 2).to(torch.uint8),
             "actions": torch.tensor([[1, 2]]), "future_actions": torch.tensor([[3, 4]])}
    predicted = torch.full((1, 2, 2, 2), 99, dtype=torch.uint8)
    real, model = stacks(batch, predicted, 4)
    assert real[0, :, 0, 0].tolist() == [2, 3, 10, 11] and model[0, :, 0, 0].tolist() == [2, 3, 99, 99]
    assert rollout_actions(batch, 3).tolist() == [[1, 2, 3, 4]] and rollout_actions(batch, 1).tolist() == [[1, 2]]


def test_train_export_load_and_plan(pong_dataset, tmp_path):
    summary = train_value_reader(config(pong_dataset, tmp_path / "run"))
    assert summary["iterations"] == 4 and "val/reader_error_h1" in summary and "val/agent_error_h2" in summary
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records if "val/reader_error_h1" in r] == [2, 4]
    model = load_dynamics(tmp_path / "run" / "model.pt")
    assert model.value_reader is not None and model.value_reader_info["horizon"] == 2
    plain = load_dynamics(PONG_GAN)
    # The reader scores the model's nodes; the real root keeps the agent's Q.
    from gantree.data.episodes import open_dataset

    windows = open_dataset(pong_dataset).windows("test", history=4, action_history=2)
    batch = windows.batch(np.arange(3))
    with_reader = load_agent(PONG_DQN, planner="tree", depth=1, dynamics=tmp_path / "run" / "model.pt", blend=1.0)
    without = load_agent(PONG_DQN, planner="tree", depth=1, dynamics=plain, blend=1.0)
    assert with_reader.planner.settings()["value_reader"] is True and "value_reader" not in without.planner.settings()
    differ = 0
    for b in range(3):
        a = with_reader.planner.plan(batch["frames"][b].numpy(), batch["actions"][b, :1].numpy())
        c = without.planner.plan(batch["frames"][b].numpy(), batch["actions"][b, :1].numpy())
        assert torch.equal(a.root_q, c.root_q)
        differ += not torch.allclose(a.root_values, c.root_values)
    assert differ == 3
    # MCTS too: the reader at the children it expands, the agent at the root.
    mcts = load_agent(PONG_DQN, planner="mcts", depth=1, dynamics=tmp_path / "run" / "model.pt", simulations=6)
    mcts_plain = load_agent(PONG_DQN, planner="mcts", depth=1, dynamics=plain, simulations=6)
    a = mcts.planner.plan(batch["frames"][0].numpy(), batch["actions"][0, :1].numpy())
    c = mcts_plain.planner.plan(batch["frames"][0].numpy(), batch["actions"][0, :1].numpy())
    assert mcts.planner.settings()["value_reader"] is True and torch.equal(a.root_q, c.root_q)
    assert not torch.allclose(a.leaf_values, c.leaf_values)
    # A reader equal to the agent plans exactly as the model without one.
    plain.value_reader = load_agent(PONG_DQN).qnet
    same = load_agent(PONG_DQN, planner="tree", depth=1, dynamics=plain, blend=1.0)
    plan = same.planner.plan(batch["frames"][0].numpy(), batch["actions"][0, :1].numpy())
    reference = without.planner.plan(batch["frames"][0].numpy(), batch["actions"][0, :1].numpy())
    assert torch.allclose(plan.root_values, reference.root_values)


def test_a_reader_is_refused_for_another_agent_and_as_a_source(pong_dataset, tmp_path):
    train_value_reader(config(pong_dataset, tmp_path / "run", iterations=1, eval_every=1))
    other = load_checkpoint(PONG_DQN, kind="agent")
    other["weights"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in other["weights"].items()}
    save_checkpoint(other, tmp_path / "other.pt")
    with pytest.raises(UsageError, match="value reader was distilled from"):
        load_agent(tmp_path / "other.pt", planner="tree", dynamics=tmp_path / "run" / "model.pt")
    with pytest.raises(UsageError, match="already carries a value reader"):
        ReaderTrainer(config(pong_dataset, tmp_path / "again", dynamics=tmp_path / "run" / "model.pt"))
    with pytest.raises(UsageError, match="--horizon must be >= 1"):
        ReaderTrainer(config(pong_dataset, tmp_path / "bad", horizon=0))
    with pytest.raises(UsageError, match="must be of one game, got agent breakout, model breakout, data pong"):
        ReaderTrainer(config(pong_dataset, tmp_path / "bad", agent="pretrained/breakout/dqn.pt",
                             dynamics="pretrained/breakout/gan.pt"))
    # Shipped names are models like paths are.
    assert ReaderTrainer(config(pong_dataset, tmp_path / "named", agent="pong/dqn", dynamics="pong/gan")).source.is_file()
    # train-agent plans with the network it trains, which a fixed agent's reader does not read.
    from gantree.configs import TrainAgentConfig
    from gantree.training.dqn import DQNTrainer

    with pytest.raises(UsageError, match="carries a value reader"):
        DQNTrainer(TrainAgentConfig(out=tmp_path / "agent", game="pong", planner="tree",
                                    dynamics=str(tmp_path / "run" / "model.pt"), eval_episodes=0, progress=False,
                                    tensorboard=False, buffer_agent_steps=2_000, noop_max=0))


def test_a_reader_learns_to_read_predicted_frames(pong_dataset, tmp_path):
    """On 8 fixed windows the reader's Q error on predicted stacks falls below the agent's own."""
    trainer = ReaderTrainer(config(pong_dataset, tmp_path / "run", lr=1e-4, horizon=1, real_weight=0.1))
    fixed = np.arange(8)
    trainer.val_index = fixed
    trainer.val = trainer.train
    before = trainer.validate()
    assert before["reader_error_h1"] == pytest.approx(before["agent_error_h1"])  # starts as the agent
    trainer.train.batch = (lambda original: lambda indices: original(fixed))(trainer.train.batch)
    for _ in range(40):
        trainer.step(type("Run", (), {"log": lambda self, record: None})())
    after = trainer.validate()
    assert after["reader_error_h1"] < 0.5 * before["agent_error_h1"]
    assert after["agent_error_h1"] == pytest.approx(before["agent_error_h1"])  # the agent is frozen


def test_sibling_stacks_hold_every_actions_next_frame(pong_counterfactual):
    """The model's sibling of the taken action is its plain one-step prediction; real sibling stacks end in
    the stored sibling frames after the real history."""
    from gantree.data.episodes import open_dataset

    windows = open_dataset(pong_counterfactual).windows(None, history=4, action_history=2, siblings=True)
    batch = windows.batch(np.arange(0, 60, 10))
    model = load_dynamics(PONG_GAN)
    predicted = sibling_predictions(model, batch, 6)
    assert predicted.shape == (6, 6, 84, 84) and predicted.dtype == torch.uint8
    taken = batch["actions"][:, -1]
    plain = open_loop_rollout(model, batch["frames"], batch["actions"], 1)[:, 0]
    assert torch.equal(predicted[torch.arange(6), taken], plain)
    assert not torch.equal(predicted[:, 2], predicted[:, 3])  # the model moves the paddle both ways
    real, predicted_stacks = sibling_stacks(batch, predicted, 4)
    assert real.shape == predicted_stacks.shape == (6, 6, 4, 84, 84)
    assert torch.equal(real[:, :, :3], batch["frames"][:, None, 1:].expand(-1, 6, -1, -1, -1))
    assert torch.equal(real[torch.arange(6), taken, 3], batch["next_frame"])
    assert torch.equal(predicted_stacks[:, :, 3], predicted)


def test_the_sibling_loss_fits_the_differences_between_actions(pong_counterfactual, pong_dataset, tmp_path):
    """On 8 fixed windows, 40 steps of the sibling loss cut the reader's error in the centred sibling values
    below half the agent's own; it needs a counterfactual dataset."""
    with pytest.raises(UsageError, match="--counterfactual"):
        ReaderTrainer(config(pong_dataset, tmp_path / "plain", sibling_weight=10.0))
    trainer = ReaderTrainer(config(pong_counterfactual, tmp_path / "run", lr=3e-4, horizon=1, real_weight=0.0,
                                   sibling_weight=1000.0))
    fixed = np.arange(8)
    trainer.val_index, trainer.val = fixed, trainer.train
    before = trainer.validate()
    assert before["reader_sibling_error"] == pytest.approx(before["agent_sibling_error"])
    trainer.train.batch = (lambda original: lambda indices: original(fixed))(trainer.train.batch)
    for _ in range(40):
        trainer.step(type("Run", (), {"log": lambda self, record: None})())
    after = trainer.validate()
    assert after["reader_sibling_error"] < 0.5 * before["agent_sibling_error"]
    assert after["agent_sibling_error"] == pytest.approx(before["agent_sibling_error"])


def test_a_stopped_reader_run_resumes_to_the_same_reader(pong_counterfactual, tmp_path, monkeypatch):
    """2 + 2 iterations resumed give the reader of 4 straight (sibling loss on); another --sibling-weight is
    refused on resume."""
    options = dict(horizon=1, sibling_weight=10.0, eval_every=2, eval_windows=4)
    train_value_reader(config(pong_counterfactual, tmp_path / "straight", **options))
    train_value_reader(config(pong_counterfactual, tmp_path / "stopped", **{**options, "iterations": 2}))
    with pytest.raises(UsageError, match="sibling_weight"):
        train_value_reader(config(pong_counterfactual, tmp_path / "stopped", resume=True,
                                  **{**options, "sibling_weight": 1.0}))
    from gantree.training.value_reader import ReaderTrainer

    steps, step = [], ReaderTrainer.step
    monkeypatch.setattr(ReaderTrainer, "step", lambda self, run: steps.append(1) or step(self, run))
    summary = train_value_reader(config(pong_counterfactual, tmp_path / "stopped", resume=True, **options))
    assert summary["iterations"] == 4 and summary["data_sibling_steps"] == 600 * 6
    assert len(steps) == 2  # from its checkpoint at 2, not trained again from the seed
    straight = load_checkpoint(tmp_path / "straight" / "model.pt")["value_reader"]["weights"]
    resumed = load_checkpoint(tmp_path / "stopped" / "model.pt")["value_reader"]["weights"]
    assert straight.keys() == resumed.keys() and all(torch.equal(straight[k], resumed[k]) for k in straight)


def test_resume_refuses_a_dataset_grown_since(pong_dataset, tmp_path):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(pong_dataset, data)
    train_value_reader(config(data, tmp_path / "run", iterations=2))
    files = sorted((data / "episodes").glob("*.npz"))
    shutil.copy(files[0], files[0].with_name(f"{len(files):0{len(files[0].stem)}d}.npz"))  # as collect --resume adds
    with pytest.raises(UsageError, match=f"now holds {len(files) + 1} episodes, the run trained on {len(files)}"):
        train_value_reader(config(data, tmp_path / "run", iterations=4, resume=True))


def test_resume_refuses_an_agent_file_changed_since(pong_dataset, tmp_path):
    """The agent's file trained on at the same path (train-agent --resume rewrites RUN/model.pt): the reader's
    resume is refused, naming the option and the file, rather than distilling another agent."""
    agent = tmp_path / "agent.pt"
    agent.write_bytes(Path(PONG_DQN).read_bytes())
    train_value_reader(config(pong_dataset, tmp_path / "run", agent=agent, iterations=2))
    state = load_checkpoint(agent)
    name = next(iter(state["weights"]))
    state["weights"][name] = state["weights"][name] + 1e-3
    save_checkpoint(state, agent)
    with pytest.raises(UsageError, match=f"--agent {agent} changed since the run began"):
        train_value_reader(config(pong_dataset, tmp_path / "run", agent=agent, iterations=4, resume=True))
    agent.write_bytes(Path(PONG_DQN).read_bytes())  # the file it began with: resumed
    assert train_value_reader(config(pong_dataset, tmp_path / "run", agent=agent, iterations=4,
                                     resume=True))["iterations"] == 4
