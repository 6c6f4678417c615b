"""Next-frame prediction metrics: PSNR, Sharpness Difference, SSIM, and PSNR on the pixels that changed.

These are the metrics of Table 1 of Xiao & Kesineni 2017 (GAN dynamics for Atari), computed per frame.

Inputs. Every function takes uint8 frames (torch tensors or numpy arrays; anything else raises ``ValueError``),
with any number of leading batch dimensions. Channels are explicit: ``channels=False`` (the default) means gray
frames ``[..., H, W]``; ``channels=True`` means ``[..., C, H, W]``. Results are numpy float64 arrays with the
leading shape ``[...]``: one value per frame. Arithmetic is done in float64.

Conventions (the ``convention`` argument):

- ``"uint8"`` (the default): pixel values as stored, in [0, 255], with peak ("max") 255.
- ``"paper"``: the paper's normalisation ``x -> x / 127.5 - 1`` onto [-1, 1], with peak 1. Paper-convention
  PSNR = uint8 PSNR - 20 log10(2) (about -6.02 dB), because the error shrinks by 127.5 but the peak by 255.
  Sharpness Difference shifts by -10 log10(510) (about -27.08 dB) instead: its denominator is a mean
  *absolute* difference, so it scales like the peak, not like the peak squared. :func:`offset_db` gives both
  offsets. SSIM is not shifted by a constant: the two conventions can give quite different values (see
  :func:`ssim`); eval-model reports the uint8 one.

Exact predictions. When the error is 0, PSNR (and Sharpness Difference) are +inf; nothing is clamped per frame.
PSNR on changed pixels is NaN for a frame whose mask is empty (no pixel changed). :func:`summarise` averages
per-frame values over frames, counting +inf as ``max_db`` (:data:`MAX_DB`, 100 dB, by default) in the uint8 convention and as
``max_db`` plus the offset in the paper's, so that the paper-convention means keep their exact offset from the
uint8 ones; it skips NaNs and reports how many frames were infinite or NaN. With 8-bit frames a finite PSNR is at
most 10 log10(255^2 N) dB for N values (86.6 dB for one 84x84 gray frame), below the default cap.

Changed pixels. On Atari few pixels change from one frame to the next (under 1% in Pong), so full-frame PSNR is
dominated by static background that copying the last frame gets right. :func:`changed_mask` marks the pixels
where the true next frame differs from the last input frame (from the truth alone; a pixel of a colour frame
changed if any channel changed), and ``psnr(..., mask=...)`` averages the squared error over those pixels only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numpy as np
import torch

CONVENTIONS = ("uint8", "paper")
"""Accepted values of ``convention``: see the module docstring."""

PAPER_SCALE = 127.5
"""uint8 levels per unit of the paper convention: ``x -> x / PAPER_SCALE - 1``."""

DB_METRICS = {"psnr": "psnr", "psnr_changed": "psnr", "sharp_diff": "sharp_diff"}
"""The per-frame metrics in dB (which can be +inf), by the equation that gives them: ``"psnr"`` (eq. 4) or
``"sharp_diff"`` (eq. 5). The suffix :data:`PAPER_SUFFIX` names the same metric in the paper convention."""

MAX_DB = 100.0
"""The dB a +inf (exact) uint8-convention frame counts as in :func:`summarise`'s means, by default."""

PAPER_SUFFIX = "_paper"
"""Suffix of a metric's name in the paper convention beside its uint8 value, e.g. ``psnr_paper``."""

SSIM_SIGMA = 1.5
"""Standard deviation of SSIM's Gaussian window, in pixels (Wang et al. 2004)."""
SSIM_RADIUS = 5
"""Half-width of SSIM's window: 11x11 taps, as scipy's Gaussian filter with truncate=3.5 and sigma=1.5."""
SSIM_K1, SSIM_K2 = 0.01, 0.03
"""SSIM's stabilising constants: C1 = (K1 L)^2, C2 = (K2 L)^2 with L the data range."""

_CHUNK = 256  # frames per vectorised step: bounds the float64 temporaries (SSIM makes ~10 maps per frame)


def _peak_and_range(convention: str) -> tuple[float, float]:
    """(peak "max" of eqs. (4)-(5), data range L of SSIM) for a convention."""
    if convention == "uint8":
        return 255.0, 255.0
    if convention == "paper":
        return 1.0, 2.0
    raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")


def _scale(convention: str) -> float:
    """Convention units per uint8 level: 1, or 1 / PAPER_SCALE for the paper's [-1, 1]."""
    _peak_and_range(convention)  # validates it
    return 1.0 / PAPER_SCALE if convention == "paper" else 1.0


def offset_db(equation: str, convention: str) -> float:
    """dB to add to a uint8-convention value of eq. (4) (``"psnr"``) or eq. (5) (``"sharp_diff"``) for its value
    in ``convention``: 0 for ``"uint8"``; -20 log10(2) (-6.02 dB) and -10 log10(510) (-27.08 dB) for ``"paper"``.

    Values scale by s = :func:`_scale` and the peak becomes ``max``: eq. (4)'s squared error scales by s^2,
    eq. (5)'s absolute gradient difference by s, so the offsets are 10 log10(max^2 / (s^2 255^2)) and
    10 log10(max^2 / (s 255^2)).
    """
    peak, _ = _peak_and_range(convention)
    scale = _scale(convention)
    if equation == "psnr":
        return 10.0 * math.log10(peak**2 / (scale**2 * 255.0**2))
    if equation == "sharp_diff":
        return 10.0 * math.log10(peak**2 / (scale * 255.0**2))
    raise ValueError(f"equation must be 'psnr' or 'sharp_diff', got {equation!r}")


def _as_tensor(x, name: str, dtype: torch.dtype, numpy_dtype: type) -> torch.Tensor:
    """A CPU tensor of ``dtype`` from a tensor or numpy array, or a ValueError naming ``name``."""
    if isinstance(x, np.ndarray):
        if x.dtype != numpy_dtype:
            raise ValueError(f"{name} must be {np.dtype(numpy_dtype)}, got {x.dtype}")
        return torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch tensor or numpy array, got {type(x).__name__}")
    if x.dtype != dtype:
        raise ValueError(f"{name} must be {dtype}, got {x.dtype}")
    return x.detach().cpu()


def _frames(x, name: str, channels: bool) -> tuple[torch.Tensor, tuple[int, ...]]:
    """uint8 frames [..., (C,) H, W] -> (uint8 [N, C, H, W], the original shape)."""
    x = _as_tensor(x, name, torch.uint8, np.uint8)
    spatial = 3 if channels else 2
    if x.ndim < spatial or 0 in x.shape[-spatial:]:
        layout = "[..., C, H, W] (channels=True)" if channels else "[..., H, W] (channels=False)"
        raise ValueError(f"{name} must be frames {layout}, got shape {tuple(x.shape)}")
    return x.reshape(-1, *x.shape[-3:]) if channels else x.reshape(-1, 1, *x.shape[-2:]), tuple(x.shape)


def _pair(a, b, names: tuple[str, str], channels: bool) -> tuple[torch.Tensor, torch.Tensor, tuple[int, ...]]:
    """Two same-shaped batches of frames -> (uint8 [N, C, H, W] twice, leading shape [...])."""
    a, a_shape = _frames(a, names[0], channels)
    b, b_shape = _frames(b, names[1], channels)
    if a_shape != b_shape:
        raise ValueError(f"{names[0]} and {names[1]} must have the same shape, got {a_shape} and {b_shape}")
    return a, b, a_shape[: -3 if channels else -2]


def _to_float(x: torch.Tensor, convention: str) -> torch.Tensor:
    """uint8 -> float64 in the convention's units: [0, 255], or [-1, 1] for the paper's."""
    x = x.to(torch.float64)
    return x / PAPER_SCALE - 1.0 if convention == "paper" else x


def _chunked(fn: Callable[..., torch.Tensor], *tensors: torch.Tensor) -> torch.Tensor:
    """Apply ``fn`` to aligned chunks of frames (dim 0) and concatenate its per-frame results."""
    n = tensors[0].shape[0]
    parts = [fn(*(t[i : i + _CHUNK] for t in tensors)) for i in range(0, n, _CHUNK)]
    return torch.cat(parts) if parts else torch.empty(0, dtype=torch.float64)


def _result(values: torch.Tensor, leading: tuple[int, ...]) -> np.ndarray:
    """Per-frame values [N] -> numpy float64 with the frames' leading shape."""
    return values.reshape(leading).numpy()


def _squared_error(p: torch.Tensor, t: torch.Tensor, convention: str) -> torch.Tensor:
    """(Y - Yhat)^2 per value, float64 in squared convention units."""
    return (_to_float(t, convention) - _to_float(p, convention)).square_()


def _mask(mask, leading: tuple[int, ...], spatial: torch.Size) -> torch.Tensor:
    """bool mask [..., H, W] matching the frames -> float64 [N, 1, H, W]."""
    mask = _as_tensor(mask, "mask", torch.bool, np.bool_)
    expected = (*leading, *spatial)
    if tuple(mask.shape) != expected:
        raise ValueError(f"mask must be bool {list(expected)} (the frames' shape without channels), "
                         f"got shape {tuple(mask.shape)}")
    return mask.reshape(-1, 1, *spatial).to(torch.float64)


def mse(pred, true, convention: str = "uint8", mask=None, channels: bool = False) -> np.ndarray:
    """Per-frame mean squared error (1/N) sum_i (Y_i - Yhat_i)^2, in squared convention units.

    N is the number of values averaged: C*H*W, or (with ``mask``, bool [..., H, W]) the number of masked pixels
    times C. A frame with an empty mask gives NaN. Returns float64 [...].
    """
    _peak_and_range(convention)  # validates it
    pred, true, leading = _pair(pred, true, ("pred", "true"), channels)
    if mask is None:
        full = _chunked(lambda p, t: _squared_error(p, t, convention).mean(dim=(1, 2, 3)), pred, true)
        return _result(full, leading)
    mask = _mask(mask, leading, pred.shape[-2:])

    def masked(p: torch.Tensor, t: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        total = (_squared_error(p, t, convention) * m).sum(dim=(1, 2, 3))
        return total / (m.sum(dim=(1, 2, 3)) * p.shape[1])  # 0 / 0 = NaN for an empty mask

    return _result(_chunked(masked, pred, true, mask), leading)


def _psnr_of_mse(error: np.ndarray, convention: str) -> np.ndarray:
    """Eq. (4) from the mean squared error, in dB."""
    peak, _ = _peak_and_range(convention)
    with np.errstate(divide="ignore"):  # an error of 0 gives +inf, as documented
        return np.asarray(10.0 * np.log10(peak**2 / error))


def psnr(pred, true, convention: str = "uint8", mask=None, channels: bool = False) -> np.ndarray:
    """Per-frame Peak Signal-to-Noise Ratio, eq. (4), in dB: PSNR = 10 log10(max^2 / ((1/N) sum_i (Y_i - Yhat_i)^2)).

    ``true`` is Y, ``pred`` is Yhat; max is 255 (``"uint8"``) or 1 (``"paper"``). The mean runs over all C*H*W
    values, or over the pixels (all channels) of ``mask`` (bool [..., H, W]) when given. An exact prediction
    gives +inf; an empty mask gives NaN. Returns float64 [...].
    """
    return _psnr_of_mse(mse(pred, true, convention, mask, channels), convention)


def sharpness_difference(pred, true, convention: str = "uint8", channels: bool = False) -> np.ndarray:
    """Per-frame Sharpness Difference, eq. (5), in dB.

    SharpDiff = 10 log10(max^2 / ((1/N) sum_i sum_j |(grad_i Y + grad_j Y) - (grad_i Yhat + grad_j Yhat)|)),
    with grad_i Y = |Y[i, j] - Y[i-1, j]| and grad_j Y = |Y[i, j] - Y[i, j-1]|, ``true`` = Y, ``pred`` = Yhat and
    max = 255 (``"uint8"``) or 1 (``"paper"``).

    Borders: the sum runs over the (H-1)x(W-1) interior where both differences exist (i >= 1 and j >= 1), and
    N = C*(H-1)*(W-1) is the number of terms summed (channels are summed like pixels). So the top-left pixel
    never enters, and pixels of the first row (column) only through the vertical (horizontal) difference of
    their neighbour below (to the right). (Public TensorFlow implementations of Mathieu et al.'s version of this
    metric pair the *forward* differences at each pixel, zero-pad the border ('SAME' convolutions) and divide by
    C*H*W, so their values differ slightly from eq. (5) as written, implemented here.)
    Identical gradients give +inf. Frames need H, W >= 2. Returns float64 [...].
    """
    pred, true, leading = _pair(pred, true, ("pred", "true"), channels)
    peak, _ = _peak_and_range(convention)
    if pred.shape[-2] < 2 or pred.shape[-1] < 2:
        raise ValueError(f"sharpness_difference needs frames of at least 2x2 pixels, got {tuple(pred.shape[-2:])}")

    def sharpness(y: torch.Tensor) -> torch.Tensor:
        inner = y[..., 1:, 1:]
        return (inner - y[..., :-1, 1:]).abs() + (inner - y[..., 1:, :-1]).abs()

    def per_frame(p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        difference = (sharpness(_to_float(t, convention)) - sharpness(_to_float(p, convention))).abs()
        return 10.0 * torch.log10(peak**2 / difference.mean(dim=(1, 2, 3)))

    return _result(_chunked(per_frame, pred, true), leading)


def _window_matrix(size: int) -> torch.Tensor:
    """[size - 10, size] float64: row k holds the normalised 11-tap Gaussian at columns k..k+10.

    ``G_h @ X @ G_w.T`` is the Gaussian-filtered image X at the positions where the window fits: the same sums as
    a 'valid' 2-D convolution with the separable window, done as two BLAS matrix products (much faster on CPU).
    """
    offsets = torch.arange(-SSIM_RADIUS, SSIM_RADIUS + 1, dtype=torch.float64)
    weights = torch.exp(-0.5 * (offsets / SSIM_SIGMA) ** 2)
    weights /= weights.sum()
    matrix = torch.zeros(size - 2 * SSIM_RADIUS, size, dtype=torch.float64)
    for k in range(matrix.shape[0]):
        matrix[k, k : k + weights.numel()] = weights
    return matrix


def ssim(pred, true, convention: str = "uint8", channels: bool = False) -> np.ndarray:
    """Per-frame SSIM (Wang et al. 2004), unitless in [-1, 1]; 1 for identical frames.

    Local statistics use an 11x11 Gaussian window (sigma 1.5, separable), population (co)variances, and
    C1 = (0.01 L)^2, C2 = (0.03 L)^2 with data range L = 255 (``"uint8"``, frames in [0, 255]) or 2 (``"paper"``,
    frames in [-1, 1]). The SSIM map is averaged over the (H-10)x(W-10) positions where the window fits, which is
    what ``skimage.metrics.structural_similarity(true, pred, gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=L)`` computes on the frames in the convention's units; colour frames
    average the per-channel values, as skimage does with ``channel_axis``.

    The two conventions can give quite different values. The contrast-structure term (2 s_xy + C2) /
    (s_x^2 + s_y^2 + C2) is the same in both (the variances and C2 scale alike), but the luminance term
    (2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1) is not invariant to the shift of [0, 255] onto [-1, 1]: it is
    sensitive where the local means are near 0. Mid-grey is about 128 in uint8, where mu^2 dwarfs C1 and small
    differences of the means leave the term near 1, but about 0 in [-1, 1], where the same differences are large
    beside mu^2 + C1. So on frames near mid-grey the paper convention's SSIM is much lower (0.08 lower for grey 128
    with noise of s.d. 4 on truth and prediction: about 0.85 against 0.77), and on frames near black slightly higher.
    eval-model reports the uint8 convention only: the paper's Table 1 has no SSIM to compare with, and it is
    skimage's value on the frames as stored. Frames need H, W >= 11. Returns float64 [...].
    """
    _, data_range = _peak_and_range(convention)
    pred, true, leading = _pair(pred, true, ("pred", "true"), channels)
    size = 2 * SSIM_RADIUS + 1
    height, width = pred.shape[-2:]
    if height < size or width < size:
        raise ValueError(f"ssim needs frames of at least {size}x{size} pixels (its Gaussian window), "
                         f"got {height}x{width}")
    rows, columns = _window_matrix(height), _window_matrix(width).T
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2

    def per_frame(p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        x, y = _to_float(p, convention), _to_float(t, convention)
        mx, my, mxx, myy, mxy = (rows @ torch.stack([x, y, x * x, y * y, x * y]) @ columns).unbind()
        vx, vy, vxy = mxx - mx * mx, myy - my * my, mxy - mx * my
        s = ((2 * mx * my + c1) * (2 * vxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
        return s.mean(dim=(1, 2, 3))

    return _result(_chunked(per_frame, pred, true), leading)


def changed_mask(last_frame, true_next, channels: bool = False) -> np.ndarray:
    """Pixels where the true next frame differs from the last input frame: bool [..., H, W].

    Comes from the truth alone (never from the prediction). With ``channels=True`` a pixel changed if any of
    its channels changed.
    """
    last, nxt, leading = _pair(last_frame, true_next, ("last_frame", "true_next"), channels)
    return (last != nxt).any(dim=1).reshape(*leading, *last.shape[-2:]).numpy()


def frame_metrics(pred, true, last_frame, convention: str = "uint8", channels: bool = False) -> dict[str, np.ndarray]:
    """All per-frame metrics of one batch of predictions, each float64 [...]:

    - ``psnr``, ``sharp_diff`` (dB), ``ssim``, ``mse`` (squared convention units): full frame.
    - ``psnr_changed`` (dB), ``mse_changed``: on the pixels of :func:`changed_mask` ``(last_frame, true)``;
      NaN where no pixel changed.
    - ``changed_fraction``: the fraction of pixels in that mask, in [0, 1].

    ``last_frame`` is the last input frame the prediction was made from, shaped like ``true``.
    """
    _pair(last_frame, true, ("last_frame", "true"), channels)  # names the argument that is wrong
    mask = changed_mask(last_frame, true, channels)
    full = mse(pred, true, convention, channels=channels)
    changed = mse(pred, true, convention, mask, channels)
    return {
        "psnr": _psnr_of_mse(full, convention),
        "sharp_diff": sharpness_difference(pred, true, convention, channels),
        "ssim": ssim(pred, true, convention, channels),
        "mse": full,
        "psnr_changed": _psnr_of_mse(changed, convention),
        "mse_changed": changed,
        "changed_fraction": np.asarray(mask.mean(axis=(-2, -1), dtype=np.float64)),
    }


def summarise(metrics: Mapping[str, np.ndarray | torch.Tensor], max_db: float | None = MAX_DB,
              convention: str = "uint8") -> dict[str, float | int]:
    """Mean over frames of each per-frame metric, robust to +inf (exact predictions) and NaN (empty masks).

    ``metrics`` maps names to per-frame values of any shape (e.g. :func:`frame_metrics` of the whole test set;
    concatenate batches first). For each name ``k`` the result holds

    - ``k``: the mean over the non-NaN frames, with +inf counted as the cap :func:`cap_db` ``(k, max_db,
      convention)``; NaN if every frame is NaN. ``max_db=None`` keeps +inf, so any exact frame makes the mean +inf.
    - ``k_frames``: how many frames the mean is over (the non-NaN ones);
    - ``k_inf``: how many of those were +inf; ``k_nan``: how many frames were skipped as NaN.

    ``convention`` is that of the metrics named in :data:`DB_METRICS`; those with :data:`PAPER_SUFFIX` are in the
    paper's. Only +inf is replaced; finite values are left as they are.
    """
    if max_db is not None and not max_db > 0:
        raise ValueError(f"max_db must be a positive number of dB or None, got {max_db}")
    _peak_and_range(convention)  # validates it
    summary: dict[str, float | int] = {}
    for name, values in metrics.items():
        if isinstance(values, torch.Tensor):
            values = values.detach().cpu().numpy()
        values = np.asarray(values, dtype=np.float64).ravel()
        nan, inf = np.isnan(values), np.isposinf(values)
        kept = values[~nan]
        if max_db is not None:
            kept = np.where(np.isposinf(kept), cap_db(name, max_db, convention), kept)
        summary[name] = float(kept.mean()) if kept.size else math.nan
        summary[f"{name}_frames"] = int(kept.size)
        summary[f"{name}_inf"] = int(inf.sum())
        summary[f"{name}_nan"] = int(nan.sum())
    return summary


def cap_db(name: str, max_db: float, convention: str = "uint8") -> float:
    """The value :func:`summarise` counts a +inf frame of metric ``name`` as: ``max_db`` (dB, uint8 convention)
    plus :func:`offset_db` of the metric's equation and convention, so that means with exact frames keep the
    conventions' exact offset. A dB metric of :data:`DB_METRICS` is in ``convention``, or in the paper's with
    :data:`PAPER_SUFFIX`; any other name gets ``max_db``.
    """
    _peak_and_range(convention)  # validates it
    base = name.removesuffix(PAPER_SUFFIX)
    if base not in DB_METRICS:
        return max_db
    return max_db + offset_db(DB_METRICS[base], "paper" if base != name else convention)
