"""Convolution + ReLU in one oneDNN call on the CPU, with its backward: the multi-scale nets' convolutions.

A separate ReLU is a full extra pass over the largest activations: measured at 30% of a depth-2 tree's
time and 12% of a GAN training iteration on the AMX CPU. oneDNN applies it inside the convolution (the
same values: max(conv, 0) either way), through PyTorch's private op
``torch.ops.mkldnn._convolution_pointwise``. The first convolution of every scale takes its input as
the parts it is made of (history frames, the guess from the scale below, the action planes, D's
candidate frame): they are concatenated straight into the weight's memory format, and the backward
computes an input gradient only for the parts that need one (the guess, D's candidate frame: 1 of 17
channels), not for the whole input.

Where the private op is missing (a build without oneDNN, another device) or fails, :func:`fused_conv`
computes the plain ``relu(conv2d(cat(parts)))`` instead (:func:`plain_conv`): the same values. Importing
this module changes nothing; :func:`flop_counter` counts the fused op's FLOPs as a convolution's.
"""

from __future__ import annotations

import functools
import warnings

import torch
import torch.nn.functional as F
from torch import nn


def input_dtype(frames: torch.Tensor) -> torch.dtype:
    """The dtype a convolution on ``frames`` computes in (the autocast dtype where autocast is on)."""
    device = frames.device.type
    return torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else frames.dtype


def concat_inputs(parts: list[torch.Tensor]) -> torch.Tensor:
    """The channels of a scale's input, concatenated in the dtype its first convolution computes in:
    under autocast each part is cast first (the same values as casting the concatenation, as
    autocast would, but the small parts are cast instead of the wide input: measured at 4% of a
    bf16 training iteration)."""
    dtype = input_dtype(parts[0])
    return torch.cat([part.to(dtype) for part in parts], dim=1)


def _fusable(x: torch.Tensor, conv: nn.Conv2d) -> bool:
    return (x.device.type == "cpu" and x.dtype in (torch.float32, torch.bfloat16) and conv.groups == 1
            and conv.padding_mode == "zeros" and isinstance(conv.padding, tuple) and x.dim() == 4)


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    if torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16:
        return torch.bfloat16
    return x.dtype


def _concat(parts: tuple[torch.Tensor, ...], dtype: torch.dtype, weight: torch.Tensor) -> torch.Tensor:
    """The parts concatenated along channels, in ``dtype`` and in the weight's memory format (the
    layout oneDNN computes in, so it need not reorder the input)."""
    if len(parts) == 1 and parts[0].dtype == dtype:
        return parts[0]
    first = parts[0]
    shape = (first.shape[0], sum(part.shape[1] for part in parts), *first.shape[2:])
    layout = torch.channels_last if weight.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
    out = torch.empty(shape, dtype=dtype, device=first.device, memory_format=layout)
    return torch.cat([part.to(dtype) for part in parts], dim=1, out=out)


class _FusedConv(torch.autograd.Function):
    """``[relu](conv2d(cat(parts, dim=1), w, b))`` in one oneDNN call; backward: the ReLU's mask on
    the output, the weight and bias gradients, and the input gradient of each part that needs one
    (the slice of the weight over its channels: the same values as slicing the full input gradient)."""

    @staticmethod
    def forward(ctx, weight, bias, stride, padding, dilation, dtype, relu, *parts):
        wc, bc = weight.to(dtype), None if bias is None else bias.to(dtype)
        x = _concat(parts, dtype, weight)
        out = _fused_op()(x, wc, bc, list(padding), list(stride), list(dilation), 1, "relu" if relu else "none",
                          [None], "")
        ctx.save_for_backward(x, wc, out if relu else None)
        ctx.meta = (stride, padding, dilation, relu, weight.dtype, bias is not None,
                    [part.shape[1] for part in parts], [part.dtype for part in parts])
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, wc, out = ctx.saved_tensors
        stride, padding, dilation, relu, w_dtype, has_bias, widths, part_dtypes = ctx.meta
        grad = grad_out.to(wc.dtype)
        if relu:
            grad = torch.ops.aten.threshold_backward(grad, out, 0)
        conv_args = (list(stride), list(padding), list(dilation), False, [0, 0], 1)
        need_w, need_b = ctx.needs_input_grad[0], has_bias and ctx.needs_input_grad[1]
        need_parts = ctx.needs_input_grad[7:]
        grad_w = grad_b = None
        if all(need_parts):  # one call for the whole input (and the weight), as autograd would
            grad_x, grad_w, grad_b = torch.ops.aten.convolution_backward(
                grad, x, wc, [wc.shape[0]] if has_bias else None, *conv_args, [True, need_w, need_b])
            grad_parts = list(grad_x.split(widths, dim=1))
        else:
            if need_w or need_b:
                _, grad_w, grad_b = torch.ops.aten.convolution_backward(
                    grad, x, wc, [wc.shape[0]] if has_bias else None, *conv_args, [False, need_w, need_b])
            grad_parts, start = [], 0
            for width, need in zip(widths, need_parts):
                grad_parts.append(None if not need else torch.ops.aten.convolution_backward(
                    grad, x[:, start : start + width], wc[:, start : start + width], None, *conv_args,
                    [True, False, False])[0])
                start += width
        grad_parts = [None if g is None else g.to(dtype) for g, dtype in zip(grad_parts, part_dtypes)]
        return (None if grad_w is None else grad_w.to(w_dtype), None if grad_b is None else grad_b.to(w_dtype),
                None, None, None, None, None, *grad_parts)


def plain_conv(parts: list[torch.Tensor], conv: nn.Conv2d, relu: bool = True) -> torch.Tensor:
    """``relu(conv(cat(parts, dim=1)))`` (or without the ReLU) by the plain modules: what :func:`fused_conv`
    computes, and its fallback."""
    out = conv(concat_inputs(parts))
    return F.relu(out) if relu else out


@functools.cache
def _fused_op():
    """The private oneDNN op, or None where this build of PyTorch lacks it."""
    try:
        return torch.ops.mkldnn._convolution_pointwise if torch.backends.mkldnn.is_available() else None
    except (AttributeError, RuntimeError):
        return None


@functools.cache
def bf16_convolution_supported() -> bool:
    """oneDNN can run a bf16 convolution on this CPU (it needs AVX512BW/VL/DQ or AVX-NE-CONVERT; on an
    AVX2-only CPU the fused op refuses bf16, while fp32 works)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


_failed: list[str] = []
"""The first failure of the fused op in this process, if any: from then on every call is plain."""


def fused_conv(x: torch.Tensor | list[torch.Tensor], conv: nn.Conv2d, relu: bool = True) -> torch.Tensor:
    """``relu(conv(x))`` (or ``conv(x)``), fused on the CPU (bf16 under CPU autocast, else x's dtype);
    ``x`` may be a list of parts to concatenate along channels. Falls back to :func:`plain_conv` where
    the fused op is unavailable (in bf16: where the CPU has no oneDNN bf16 convolution), or for good once
    it has failed (with a warning)."""
    parts = list(x) if isinstance(x, (list, tuple)) else [x]
    if _failed or _fused_op() is None or not _fusable(parts[0], conv):
        return plain_conv(parts, conv, relu)
    dtype = _compute_dtype(parts[0])
    if dtype == torch.bfloat16 and not bf16_convolution_supported():
        return plain_conv(parts, conv, relu)  # autocast's own (emulated) bf16 path; fp32 stays fused
    try:
        return _FusedConv.apply(conv.weight, conv.bias, conv.stride, conv.padding, conv.dilation, dtype, relu, *parts)
    except (RuntimeError, NotImplementedError) as error:  # the private op's contract may change between releases
        out = plain_conv(parts, conv, relu)  # raises in turn where the inputs are at fault, not the op
        _failed.append(f"{type(error).__name__}: {(str(error).strip().splitlines() or [''])[0][:200]}")
        warnings.warn(f"the fused convolution failed ({_failed[0]}); using the plain one from now on",
                      RuntimeWarning, stacklevel=2)
        return out


def flop_counter(display: bool = False):
    """A ``torch.utils.flop_counter.FlopCounterMode`` that also counts the fused op, as the convolution it is."""
    from torch.utils.flop_counter import FlopCounterMode, conv_flop_count

    def flops(x_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
        return conv_flop_count(x_shape, w_shape, out_shape, transposed=False)

    op = _fused_op()
    return FlopCounterMode(display=display, custom_mapping={} if op is None else {op: flops})


_MAX_POOLS = (nn.MaxPool2d, nn.AdaptiveMaxPool2d)


class ConvSequential(nn.Sequential):
    """``nn.Sequential`` that runs each Conv2d followed by a ReLU as one :func:`fused_conv`
    (same modules and parameter names as the plain Sequential, so checkpoints are unchanged). A
    Conv2d, ReLU, max-pool triple runs as conv, max-pool, ReLU: max-pooling and ReLU commute
    (relu(max x) = max relu(x), and the gradient reaches the same input in every window), so the
    ReLU and its backward work on the 4x smaller pooled tensor. The input may be a list of parts
    (the channels of the first convolution, see :func:`fused_conv`)."""

    def forward(self, x: torch.Tensor | list[torch.Tensor]) -> torch.Tensor:
        layers = list(self)
        index = 0
        while index < len(layers):
            layer = layers[index]
            follows = layers[index + 1 : index + 3]
            if isinstance(layer, nn.Conv2d) and follows and isinstance(follows[0], nn.ReLU):
                if len(follows) == 2 and isinstance(follows[1], _MAX_POOLS):
                    x = F.relu(follows[1](fused_conv(x, layer, relu=False)))
                    index += 3
                else:
                    x = fused_conv(x, layer)
                    index += 2
            else:
                x = layer(concat_inputs(x) if isinstance(x, (list, tuple)) else x)
                index += 1
        return x
