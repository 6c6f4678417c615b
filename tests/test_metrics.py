import math
import warnings

import numpy as np
import pytest
import torch

from gantree.metrics import (
    cap_db,
    changed_mask,
    frame_metrics,
    mse,
    offset_db,
    psnr,
    sharpness_difference,
    ssim,
    summarise,
)


@pytest.fixture
def skimage_metrics():
    """The reference implementations (scikit-image is a test-only dependency)."""
    return pytest.importorskip("skimage.metrics")


def to_paper(x):
    return x.astype(np.float64) / 127.5 - 1.0


def skimage_ssim(skimage_metrics, true, pred, data_range, channel_axis=None):
    return skimage_metrics.structural_similarity(true, pred, gaussian_weights=True, sigma=1.5,
                                                 use_sample_covariance=False, data_range=data_range,
                                                 channel_axis=channel_axis)


def atari_like(rng, n, shape=(84, 84)):
    """Flat background with a few bright rectangles: mostly static, like an Atari frame."""
    frames = np.full((n, *shape), 87, dtype=np.uint8)
    for frame in frames:
        for _ in range(4):
            i, j = rng.integers(0, shape[0] - 8), rng.integers(0, shape[1] - 8)
            frame[i : i + rng.integers(2, 8), j : j + rng.integers(2, 8)] = rng.integers(0, 256)
    return frames


def test_psnr_and_sharpness_difference_by_hand():
    # Y = [[0, 10], [20, 50]], Yhat = [[0, 0], [0, 5]].
    # PSNR: squared errors 0, 100, 400, 2025 -> MSE = 2525 / 4 = 631.25 -> 10 log10(255^2 / 631.25) = 20.13 dB.
    # SharpDiff: one interior term, at (1, 1). Y: |50 - 10| + |50 - 20| = 70; Yhat: |5 - 0| + |5 - 0| = 10;
    # |70 - 10| = 60, N = 1 -> 10 log10(255^2 / 60) = 30.35 dB.
    true = np.array([[[0, 10], [20, 50]]], dtype=np.uint8)
    pred = np.array([[[0, 0], [0, 5]]], dtype=np.uint8)
    assert mse(pred, true) == pytest.approx([631.25])
    assert psnr(pred, true) == pytest.approx([10 * math.log10(255**2 / 631.25)])
    assert psnr(pred, true)[0] == pytest.approx(20.1288, abs=1e-4)
    assert sharpness_difference(pred, true) == pytest.approx([10 * math.log10(255**2 / 60)])
    # Paper convention: values / 127.5, so MSE = 631.25 / 127.5^2 and the gradient term is 60 / 127.5; peak 1.
    assert psnr(pred, true, "paper") == pytest.approx([10 * math.log10(127.5**2 / 631.25)])
    assert sharpness_difference(pred, true, "paper") == pytest.approx([10 * math.log10(127.5 / 60)])


def test_sharpness_difference_interior_and_border():
    # Y = 9 at the centre of a 3x3 frame, Yhat = 0. Interior terms grad_i + grad_j of Y:
    # (1,1): 9 + 9 = 18; (1,2): |0 - 0| + |0 - 9| = 9; (2,1): |0 - 9| + |0 - 0| = 9; (2,2): 0.
    # Sum 36 over N = 4 terms -> 10 log10(255^2 / 9) = 38.59 dB.
    true = np.zeros((3, 3), dtype=np.uint8)
    true[1, 1] = 9
    pred = np.zeros((3, 3), dtype=np.uint8)
    assert sharpness_difference(pred, true) == pytest.approx(10 * math.log10(255**2 / 9))
    # The top-left pixel enters no interior term; a first-row pixel enters through its neighbour below:
    # pred[0, 1] = 9 changes Yhat's term at (1, 1) from 0 to |0 - 9| = 9, so |18 - 9| + 9 + 9 = 27.
    corner = pred.copy()
    corner[0, 0] = 200
    assert sharpness_difference(corner, true) == pytest.approx(10 * math.log10(255**2 / 9))
    top = pred.copy()
    top[0, 1] = 9
    assert sharpness_difference(top, true) == pytest.approx(10 * math.log10(255**2 / (27 / 4)))


def test_psnr_matches_skimage(rng, skimage_metrics):
    true = rng.integers(0, 256, (5, 32, 40), dtype=np.uint8)
    pred = np.clip(true + rng.normal(0, 12, true.shape), 0, 255).astype(np.uint8)
    expected = [skimage_metrics.peak_signal_noise_ratio(t, p, data_range=255) for t, p in zip(true, pred)]
    np.testing.assert_allclose(psnr(pred, true), expected, rtol=1e-12)
    rgb_true, rgb_pred = true[:3][None], pred[:3][None]  # one [3, H, W] frame: PSNR over all channels
    expected = skimage_metrics.peak_signal_noise_ratio(true[:3], pred[:3], data_range=255)
    np.testing.assert_allclose(psnr(rgb_pred, rgb_true, channels=True), [expected])


def test_ssim_matches_skimage(rng, skimage_metrics):
    noise_true = rng.integers(0, 256, (3, 84, 84), dtype=np.uint8)
    noise_pred = np.clip(noise_true + rng.normal(0, 30, noise_true.shape), 0, 255).astype(np.uint8)
    atari_true, atari_pred = atari_like(rng, 3), atari_like(rng, 3)
    for true, pred in [(noise_true, noise_pred), (atari_true, atari_pred), (atari_true, noise_pred)]:
        expected = [skimage_ssim(skimage_metrics, t, p, 255) for t, p in zip(true, pred)]
        np.testing.assert_allclose(ssim(pred, true), expected, atol=1e-8)
        paper = [skimage_ssim(skimage_metrics, to_paper(t), to_paper(p), 2.0) for t, p in zip(true, pred)]
        np.testing.assert_allclose(ssim(pred, true, "paper"), paper, atol=1e-8)
    # Not square.
    true, pred = noise_true[:, :50, :70], noise_pred[:, :50, :70]
    expected = [skimage_ssim(skimage_metrics, t, p, 255) for t, p in zip(true, pred)]
    np.testing.assert_allclose(ssim(pred, true), expected, atol=1e-8)


def test_ssim_conventions_differ_near_mid_grey(rng):
    # SSIM's luminance term is not shift-invariant: mid-grey is 128 in uint8 but about 0 in [-1, 1], where the
    # same differences of the local means weigh far more. Grey 128 with noise of s.d. 4: 0.85 against 0.77.
    true = np.clip(128 + rng.normal(0, 4, (2, 84, 84)), 0, 255).astype(np.uint8)
    pred = np.clip(true + rng.normal(0, 4, true.shape), 0, 255).astype(np.uint8)
    uint8, paper = ssim(pred, true), ssim(pred, true, "paper")
    np.testing.assert_allclose(uint8, 0.85, atol=0.02)
    np.testing.assert_allclose(paper, 0.77, atol=0.02)
    assert np.all(uint8 - paper > 0.05)


def test_rgb_frames(rng, skimage_metrics):
    true = rng.integers(0, 256, (2, 3, 20, 24), dtype=np.uint8)
    pred = np.clip(true + rng.normal(0, 20, true.shape), 0, 255).astype(np.uint8)
    # SSIM averages the channels, as skimage's channel_axis does.
    expected = [skimage_ssim(skimage_metrics, t, p, 255, channel_axis=0) for t, p in zip(true, pred)]
    np.testing.assert_allclose(ssim(pred, true, channels=True), expected, atol=1e-8)
    per_channel = ssim(pred.reshape(6, 20, 24), true.reshape(6, 20, 24)).reshape(2, 3)
    np.testing.assert_allclose(ssim(pred, true, channels=True), per_channel.mean(axis=1))
    # PSNR and SharpDiff pool all channels' values; gray frames with a channel axis of 1 agree with gray frames.
    np.testing.assert_allclose(mse(pred, true, channels=True), ((pred - true.astype(float)) ** 2).mean(axis=(1, 2, 3)))
    np.testing.assert_allclose(sharpness_difference(pred[:, :1], true[:, :1], channels=True),
                               sharpness_difference(pred[:, 0], true[:, 0]))
    # Without channels=True the same array is read as gray frames with leading dims [2, 3].
    assert psnr(pred, true).shape == (2, 3)


def test_paper_convention_offsets(rng):
    true = rng.integers(0, 256, (6, 16, 16), dtype=np.uint8)
    pred = rng.integers(0, 256, (6, 16, 16), dtype=np.uint8)
    np.testing.assert_allclose(psnr(pred, true, "paper"), psnr(pred, true) - 20 * math.log10(2), rtol=1e-12)
    assert 20 * math.log10(2) == pytest.approx(6.0206, abs=1e-4)
    np.testing.assert_allclose(sharpness_difference(pred, true, "paper"),
                               sharpness_difference(pred, true) - 10 * math.log10(510), rtol=1e-12)
    np.testing.assert_allclose(mse(pred, true, "paper"), mse(pred, true) / 127.5**2, rtol=1e-12)
    assert offset_db("psnr", "paper") == pytest.approx(-20 * math.log10(2), abs=1e-12)
    assert offset_db("sharp_diff", "paper") == pytest.approx(-10 * math.log10(510), abs=1e-12)
    assert 10 * math.log10(510) == pytest.approx(27.0757, abs=1e-4)
    assert offset_db("psnr", "uint8") == offset_db("sharp_diff", "uint8") == 0


@pytest.mark.parametrize("convention", ["uint8", "paper"])
def test_identical_frames(rng, convention):
    frames = rng.integers(0, 256, (3, 16, 16), dtype=np.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # +inf without "divide by zero" warnings
        assert np.all(psnr(frames, frames, convention) == np.inf)
        assert np.all(sharpness_difference(frames, frames, convention) == np.inf)
        np.testing.assert_allclose(ssim(frames, frames, convention), 1.0, atol=1e-12)
        np.testing.assert_allclose(ssim(frames[:1] * 0, frames[:1] * 0, convention), 1.0, atol=1e-12)


def test_masked_psnr(rng):
    true = rng.integers(0, 256, (2, 5, 6), dtype=np.uint8)
    pred = rng.integers(0, 256, (2, 5, 6), dtype=np.uint8)
    mask = np.zeros((2, 5, 6), dtype=bool)
    mask[0, 1:3, 2:5] = True  # frame 0: 6 pixels; frame 1: empty
    errors = (pred[0][mask[0]].astype(float) - true[0][mask[0]]) ** 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        values = psnr(pred, true, mask=mask)
    assert values[0] == pytest.approx(10 * math.log10(255**2 / errors.mean()))
    assert np.isnan(values[1])
    assert np.isnan(mse(pred, true, mask=mask)[1])
    np.testing.assert_allclose(psnr(pred, true, mask=np.ones_like(mask)), psnr(pred, true))
    exact = pred.copy()
    exact[0][mask[0]] = true[0][mask[0]]  # errors outside the mask do not count
    assert psnr(exact, true, mask=mask)[0] == np.inf
    # Colour: the mask selects pixels, and every channel of those pixels counts.
    rgb_true = rng.integers(0, 256, (1, 3, 5, 6), dtype=np.uint8)
    rgb_pred = rng.integers(0, 256, (1, 3, 5, 6), dtype=np.uint8)
    rgb_errors = (rgb_pred[0][:, mask[0]].astype(float) - rgb_true[0][:, mask[0]]) ** 2
    assert mse(rgb_pred, rgb_true, mask=mask[:1], channels=True)[0] == pytest.approx(rgb_errors.mean())


def test_changed_mask():
    last = np.zeros((2, 4, 4), dtype=np.uint8)
    nxt = last.copy()
    nxt[0, 1, 2] = 5
    expected = np.zeros((2, 4, 4), dtype=bool)
    expected[0, 1, 2] = True
    np.testing.assert_array_equal(changed_mask(last, nxt), expected)
    rgb_last = np.zeros((1, 3, 4, 4), dtype=np.uint8)
    rgb_next = rgb_last.copy()
    rgb_next[0, 2, 3, 0] = 1  # only the blue channel changed: the pixel changed
    mask = changed_mask(rgb_last, rgb_next, channels=True)
    assert mask.shape == (1, 4, 4) and mask.dtype == bool and mask.sum() == 1 and mask[0, 3, 0]


def test_frame_metrics_copy_last(rng):
    last = atari_like(rng, 4)
    true = last.copy()
    true[:3, 10:14, 20:23] = 255  # frames 0-2: a 4x3 object appears; frame 3: nothing changes
    metrics = frame_metrics(last, true, last)  # the copy-last prediction
    assert set(metrics) == {"psnr", "sharp_diff", "ssim", "mse", "psnr_changed", "mse_changed", "changed_fraction"}
    assert all(v.shape == (4,) and v.dtype == np.float64 for v in metrics.values())
    changed = changed_mask(last, true).mean(axis=(1, 2))
    np.testing.assert_allclose(metrics["changed_fraction"], changed)
    # Copy-last errs only on changed pixels: the mean over them is the full-frame MSE / changed fraction.
    np.testing.assert_allclose(metrics["mse_changed"][:3], metrics["mse"][:3] / changed[:3])
    assert np.all(metrics["psnr_changed"][:3] < metrics["psnr"][:3])
    np.testing.assert_allclose(metrics["psnr"], psnr(last, true))
    np.testing.assert_allclose(metrics["ssim"], ssim(last, true))
    assert metrics["psnr"][3] == np.inf and np.isnan(metrics["psnr_changed"][3]) and metrics["changed_fraction"][3] == 0
    paper = frame_metrics(last, true, last, convention="paper")
    np.testing.assert_allclose(paper["psnr_changed"][:3], metrics["psnr_changed"][:3] - 20 * math.log10(2))


def test_summarise():
    values = {"psnr": np.array([20.0, np.inf, 30.0, np.nan]), "ssim": torch.tensor([0.5, 1.0, 0.0, 0.5])}
    summary = summarise(values)
    assert summary["psnr"] == pytest.approx((20 + 100 + 30) / 3)
    assert (summary["psnr_frames"], summary["psnr_inf"], summary["psnr_nan"]) == (3, 1, 1)
    assert summary["ssim"] == pytest.approx(0.5) and summary["ssim_frames"] == 4
    assert summarise(values, max_db=60)["psnr"] == pytest.approx(110 / 3)
    assert summarise(values, max_db=None)["psnr"] == np.inf
    empty = summarise({"psnr_changed": np.array([np.nan, np.nan])})
    assert math.isnan(empty["psnr_changed"]) and empty["psnr_changed_nan"] == 2 and empty["psnr_changed_frames"] == 0


def test_summarise_keeps_the_paper_offset_with_exact_frames():
    # Per frame [+inf, 30] dB in uint8. +inf counts as 100 dB, so the uint8 mean is 65; the paper's frames are
    # [+inf, 30 - 6.0206] for PSNR and [+inf, 30 - 27.0757] for Sharp.Diff., their +inf counting as 100 - 6.0206 and
    # 100 - 27.0757: means 58.9794 and 37.9243, exactly 6.0206 and 27.0757 dB below (not (100 + 23.98) / 2 = 61.99).
    psnr_offset, sharp_offset = 20 * math.log10(2), 10 * math.log10(510)
    values = {"psnr": np.array([np.inf, 30.0]), "sharp_diff": np.array([np.inf, 30.0]),
              "psnr_paper": np.array([np.inf, 30.0 - psnr_offset]),
              "sharp_diff_paper": np.array([np.inf, 30.0 - sharp_offset])}
    summary = summarise(values)
    assert summary["psnr"] == summary["sharp_diff"] == 65.0
    assert summary["psnr_paper"] == pytest.approx(58.9794, abs=1e-4)
    assert summary["sharp_diff_paper"] == pytest.approx(37.9243, abs=1e-4)
    assert all(summary[f"{k}_inf"] == 1 and summary[f"{k}_frames"] == 2 for k in values)
    assert cap_db("psnr_paper", 100.0) == pytest.approx(93.9794, abs=1e-4)
    assert cap_db("sharp_diff_paper", 100.0) == pytest.approx(72.9243, abs=1e-4)
    assert cap_db("psnr_changed", 100.0, "paper") == cap_db("psnr_paper", 100.0)
    assert cap_db("ssim", 100.0, "paper") == cap_db("sharp_diff", 100.0) == 100.0


def test_summarise_paper_offset_on_frames_with_an_exact_one(rng):
    true = atari_like(rng, 4)
    pred = atari_like(rng, 4)
    pred[0] = true[0]  # one exact frame: +inf in both conventions
    frames = {"psnr": psnr(pred, true), "psnr_paper": psnr(pred, true, "paper"),
              "sharp_diff": sharpness_difference(pred, true),
              "sharp_diff_paper": sharpness_difference(pred, true, "paper")}
    summary = summarise(frames)
    assert summary["psnr_inf"] == summary["psnr_paper_inf"] == summary["sharp_diff_paper_inf"] == 1
    assert summary["psnr_paper"] == pytest.approx(summary["psnr"] - 20 * math.log10(2), abs=1e-9)
    assert summary["sharp_diff_paper"] == pytest.approx(summary["sharp_diff"] - 10 * math.log10(510), abs=1e-9)
    # frame_metrics in the paper convention, summarised in it, keeps the same offsets.
    uint8 = summarise(frame_metrics(pred, true, true))
    paper = summarise(frame_metrics(pred, true, true, convention="paper"), convention="paper")
    assert paper["psnr"] == pytest.approx(uint8["psnr"] - 20 * math.log10(2), abs=1e-9)
    assert paper["sharp_diff"] == pytest.approx(uint8["sharp_diff"] - 10 * math.log10(510), abs=1e-9)


def test_inputs_and_shapes(rng):
    true = rng.integers(0, 256, (2, 3, 16, 16), dtype=np.uint8)
    pred = rng.integers(0, 256, (2, 3, 16, 16), dtype=np.uint8)
    for fn in (psnr, sharpness_difference, ssim):
        from_numpy = fn(pred, true)
        assert from_numpy.shape == (2, 3)
        np.testing.assert_array_equal(fn(torch.from_numpy(pred), torch.from_numpy(true)), from_numpy)
        np.testing.assert_allclose(fn(pred.reshape(6, 16, 16), true.reshape(6, 16, 16)).reshape(2, 3), from_numpy)
        np.testing.assert_array_equal(fn(pred[0, 0], true[0, 0]), from_numpy[0, 0])  # one frame -> 0-d
    assert psnr(pred[:, :, ::-1], true[:, :, ::-1]).shape == (2, 3)  # non-contiguous numpy views
    assert psnr(pred[:0], true[:0]).shape == (0, 3)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda f: psnr(f.astype(np.float32), f), "pred must be uint8, got float32"),
        (lambda f: psnr(f, torch.from_numpy(f).float()), "true must be torch.uint8, got torch.float32"),
        (lambda f: ssim(f.tolist(), f), "pred must be a torch tensor or numpy array, got list"),
        (lambda f: psnr(f, f[:1]), r"pred and true must have the same shape, got \(2, 16, 16\) and \(1, 16, 16\)"),
        (lambda f: psnr(f[0, 0], f[0, 0], channels=True), r"\[\.\.\., C, H, W\] \(channels=True\), got shape \(16,\)"),
        (lambda f: psnr(f, f, convention="unit"), "convention must be one of"),
        (lambda f: ssim(f[:, :8, :8], f[:, :8, :8]), "ssim needs frames of at least 11x11 pixels"),
        (lambda f: sharpness_difference(f[:, :1], f[:, :1]), "at least 2x2 pixels"),
        (lambda f: psnr(f, f, mask=np.ones(f.shape, np.uint8)), "mask must be bool, got uint8"),
        (lambda f: psnr(f, f, mask=np.ones((2, 16, 15), bool)), r"mask must be bool \[2, 16, 16\]"),
        (lambda f: changed_mask(f, f[:, :8]), "last_frame and true_next must have the same shape"),
        (lambda f: frame_metrics(f, f, f[:1]), "last_frame and true must have the same shape"),
        (lambda f: summarise({"psnr": np.zeros(2)}, max_db=0), "max_db must be a positive number"),
        (lambda f: summarise({"psnr": np.zeros(2)}, convention="unit"), "convention must be one of"),
        (lambda f: offset_db("ssim", "paper"), "equation must be 'psnr' or 'sharp_diff', got 'ssim'"),
    ],
)
def test_errors_name_the_problem(call, message):
    frames = np.zeros((2, 16, 16), dtype=np.uint8)
    with pytest.raises(ValueError, match=message):
        call(frames)
