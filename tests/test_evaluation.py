"""Open-loop evaluation of dynamics models against copy-last."""

import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gantree import open_dataset
from gantree.configs import EvalModelConfig
from gantree.errors import UsageError
from gantree.evaluation import SHUFFLED, ShuffledActions, evaluate_models, markdown_table, run_eval_model, shuffle_gains
from gantree.models.dynamics import CopyLastDynamics, Step, open_loop_rollout
from gantree.training.dynamics import TrainModelConfig, train_model


class ShiftDynamics:
    """A hand-made model: the next frame is the last frame plus the last action (mod 256)."""

    history = 2
    action_history = 1
    num_actions = 4

    def step(self, frames, actions):
        return Step(next_frame=(frames[:, -1].to(torch.int64) + actions[:, -1, None, None]).remainder(256).to(torch.uint8))


def test_open_loop_rollout_feeds_back_predictions():
    frames = torch.zeros(2, 4, 8, 8, dtype=torch.uint8)
    actions = torch.tensor([[9, 9, 1, 2, 3], [9, 9, 0, 0, 1]])  # 2 extra old actions, then a_t, a_{t+1}, a_{t+2}
    predicted = open_loop_rollout(ShiftDynamics(), frames, actions, 3)
    assert predicted.shape == (2, 3, 8, 8)
    assert predicted[0, :, 0, 0].tolist() == [1, 3, 6] and predicted[1, :, 0, 0].tolist() == [0, 0, 1]
    copied = open_loop_rollout(CopyLastDynamics(), frames + 7, actions, 3)
    assert (copied == 7).all()
    with pytest.raises(ValueError, match="past actions"):
        open_loop_rollout(ShiftDynamics(), frames, actions[:, :2], 3)
    # in batches of one history: the same rollouts
    assert torch.equal(open_loop_rollout(ShiftDynamics(), frames, actions, 3, batch_size=1), predicted)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1"):
        open_loop_rollout(ShiftDynamics(), frames, actions, 3, batch_size=0)
    with pytest.raises(ValueError, match=r"actions must be \[B=2"):  # one more action row than histories
        open_loop_rollout(ShiftDynamics(), frames, torch.cat([actions, actions[:1]]), 3, batch_size=1)


def test_copy_last_scores_and_real_model(breakout_dataset, tmp_path):
    train_model(TrainModelConfig(data=Path(breakout_dataset), out=tmp_path / "run", preset="tiny", iterations=3,
                                 eval_every=3, eval_windows=16, progress=False))
    from gantree.models.learned import load_dynamics

    report = evaluate_models({"gan": load_dynamics(tmp_path / "run" / "model.pt")}, breakout_dataset, "test",
                             horizon=3, windows=40, batch_size=16)
    assert report.models == ["gan", "copy_last"] and report.windows == 40
    copy1 = report.metrics["copy_last"][1]
    # Copy-last against the truth, by hand on the same windows.
    dataset = open_dataset(breakout_dataset)
    view = dataset.windows("test", history=4, action_history=2, horizon=3)
    indices = np.sort(np.random.default_rng(0).choice(len(view), 40, replace=False))
    batch = view.batch(indices)
    error = (batch["frames"][:, -1].double() - batch["next_frames"][:, 0].double()) ** 2
    by_hand = np.mean([10 * np.log10(255**2 / e.mean().item()) if e.mean() > 0 else 100.0 for e in error])
    assert copy1["psnr"] == pytest.approx(by_hand, rel=1e-9)
    assert copy1["psnr_paper_inf"] == copy1["psnr_inf"]  # identical frames: +inf in both conventions
    assert copy1["psnr_paper"] < copy1["psnr"]
    assert report.metrics["copy_last"][3]["psnr"] < copy1["psnr"]  # further ahead, more has changed
    table = markdown_table(report)
    assert "| copy_last | 1 |" in table and "| gan | 3 |" in table


def test_paper_convention_means_keep_their_offset_with_exact_frames(breakout_dataset):
    """Copy-last on Breakout repeats some frames exactly (+inf dB): the paper-convention means stay exactly
    20 log10(2) (PSNR) and 10 log10(510) (Sharp.Diff.) dB below the uint8 ones, and the table shows the count."""
    report = evaluate_models({}, breakout_dataset, "test", horizon=1, windows=0, batch_size=64)
    m = report.metrics["copy_last"][1]
    assert 0 < m["psnr_inf"] == m["psnr_paper_inf"] < m["psnr_frames"]
    assert m["psnr_paper"] == pytest.approx(m["psnr"] - 20 * np.log10(2), abs=1e-9)
    assert m["sharp_diff_paper"] == pytest.approx(m["sharp_diff"] - 10 * np.log10(510), abs=1e-9)
    assert f"| {m['sharp_diff_paper']:.2f} | {m['psnr_inf']} / {m['sharp_diff_inf']} |" in markdown_table(report)


def test_eval_model_cli(breakout_dataset, tmp_path):
    train_model(TrainModelConfig(data=Path(breakout_dataset), out=tmp_path / "run", preset="tiny", iterations=2,
                                 eval_every=2, eval_windows=16, progress=False))
    command = [sys.executable, "-m", "gantree.cli", "eval-model", "--checkpoint", str(tmp_path / "run" / "model.pt"),
               "--data", str(breakout_dataset), "--horizon", "2", "--windows", "20", "--out", str(tmp_path / "eval"),
               "--no-progress"]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert saved["windows"] == 20 and set(saved["metrics"]) == {"gan", "copy_last"}
    from gantree.precision import native_bf16

    # the learned models' precision as resolved (--bf16 left to the CPU), not the option echoed back
    assert saved["info"]["config"]["bf16"] is None
    assert saved["info"]["precision"] == {"gan": "bf16" if native_bf16("cpu") else "fp32"}
    assert saved["info"]["git_revision"]
    assert saved["info"]["command"] == "gantree " + shlex.join(command[3:])  # as the user would type it
    again = subprocess.run(command, capture_output=True, text=True)
    assert again.returncode == 2 and "--overwrite" in again.stderr


def test_iqm_interval_over_runs():
    from gantree.results import iqm_interval

    # IQM of 1..8 drops the lowest and highest quarter: mean of 3..6.
    estimate = iqm_interval(np.arange(1.0, 9.0))
    assert estimate["iqm"] == 4.5 and estimate["low"] < 4.5 < estimate["high"] and estimate["runs"] == 8
    assert iqm_interval(np.arange(1.0, 9.0)) == estimate  # seeded: the same interval every time
    assert iqm_interval([3.0]) == {"iqm": 3.0, "low": 3.0, "high": 3.0, "runs": 1}
    with pytest.raises(ValueError, match="finite"):
        iqm_interval([1.0, float("nan")])


class ActionBlind(CopyLastDynamics):
    """Copy-last that takes (and ignores) an action."""

    action_history = 1


def test_shuffled_actions_give_each_window_another_windows_actions_at_every_step():
    shuffled = ShuffledActions(ShiftDynamics(), seed=3)
    order = shuffled.order(7)
    assert sorted(order.tolist()) == list(range(7)) and (order != torch.arange(7)).all()
    assert torch.equal(shuffled.order(7), order)  # fixed for a batch size: the same at every rollout step
    with pytest.raises(ValueError, match="at least 2 windows"):
        shuffled.order(1)  # a window alone has no other window's actions
    frames = torch.zeros(7, 2, 4, 4, dtype=torch.uint8)
    actions = torch.randint(0, 4, (7, 3), generator=torch.Generator().manual_seed(0))
    expected = open_loop_rollout(ShiftDynamics(), frames, actions[order], 3)
    assert torch.equal(open_loop_rollout(shuffled, frames, actions, 3), expected)


def test_action_shuffle_gain_is_zero_for_a_model_blind_to_actions(breakout_dataset):
    models = {"blind": ActionBlind(), "blind" + SHUFFLED: ShuffledActions(ActionBlind())}
    report = evaluate_models(models, breakout_dataset, "test", horizon=2, windows=30, batch_size=16)
    gains = shuffle_gains(report)
    assert set(gains) == {"blind"} and all(g == {"psnr": 0.0, "psnr_changed": 0.0} for g in gains["blind"].values())


@pytest.mark.parametrize("batch_size, windows", [(1, 30), (16, 1)])
def test_action_shuffle_refuses_batches_of_one_window(pong_dataset, tmp_path, batch_size, windows):
    """A window alone in its batch has no other window's actions: refused, not reported as a 0 dB gain."""
    cfg = EvalModelConfig(checkpoint=[Path("pretrained/pong/gan.pt")], data=pong_dataset, out=tmp_path / "eval",
                          batch_size=batch_size, windows=windows, action_shuffle=True, progress=False)
    with pytest.raises(UsageError, match="--action-shuffle .* needs --batch-size >= 2"):
        run_eval_model(cfg)
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize("windows, batch_size", [(1, 16), (30, 1)])
def test_action_shuffle_refuses_fewer_than_two_windows_a_batch(breakout_dataset, windows, batch_size):
    """Whatever the options (a split of one window, --windows 0 on it), a shuffled model that would see a batch of
    one window is refused once the windows are known, not reported as a 0 dB gain."""
    models = {"blind": ActionBlind(), "blind" + SHUFFLED: ShuffledActions(ActionBlind())}
    with pytest.raises(UsageError, match=f"at least 2 windows, got {windows} test window.* --batch-size {batch_size}"):
        evaluate_models(models, breakout_dataset, "test", horizon=1, windows=windows, batch_size=batch_size)
    assert evaluate_models({"blind": ActionBlind()}, breakout_dataset, "test", horizon=1, windows=windows,
                           batch_size=batch_size).windows == windows  # without shuffling, one window is fine


def test_the_shipped_pong_gan_gains_from_its_true_actions(pong_dataset, tmp_path):
    report = run_eval_model(EvalModelConfig(checkpoint=[Path("pretrained/pong/gan.pt")], data=pong_dataset,
                                            out=tmp_path / "eval", split="train", horizon=3, windows=200,
                                            action_shuffle=True, progress=False))
    assert report.models == ["gan", "gan" + SHUFFLED, "copy_last"]
    gains = shuffle_gains(report)["gan"]
    # The paddle follows the action: the true actions predict the changed pixels better (~5 dB here).
    assert all(gains[h]["psnr_changed"] > 1 and gains[h]["psnr"] > 0 for h in (1, 2, 3))
    assert "| gan | 3 | +" in (tmp_path / "eval" / "metrics.md").read_text()


def test_eval_model_takes_the_writer_lock_of_its_out(pong_dataset, tmp_path):
    """Two eval-model runs on one --out: the second is refused while the first holds it (neither overwrites the
    other's metrics); the existing-output check runs under the lock."""
    from gantree.locks import LockedError, writer_lock

    cfg = EvalModelConfig(checkpoint=[Path("pretrained/pong/gan.pt")], data=pong_dataset, out=tmp_path / "eval",
                          horizon=1, windows=4, batch_size=4, progress=False)
    with writer_lock(tmp_path / "eval", "eval-model"):
        with pytest.raises(LockedError, match="being written by another gantree process"):
            run_eval_model(cfg)
    assert not (tmp_path / "eval" / "metrics.json").exists()
    run_eval_model(cfg)
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["windows"] == 4
    with pytest.raises(UsageError, match="already holds metrics.*pass --overwrite"):
        run_eval_model(cfg)
