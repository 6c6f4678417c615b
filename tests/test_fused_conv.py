"""The fused convolution + ReLU (gantree.models.fused_conv) against the plain convolution, and its fallback."""

import subprocess
import sys

import pytest
import torch
from torch import nn

import gantree.models.fused_conv as fused_conv
from gantree.models.fused_conv import flop_counter, plain_conv


def values_and_gradients(conv, parts, relu, fused, bf16):
    """The output and the gradients of the weight, the bias and each part that requires one."""
    conv.zero_grad()
    parts = [p.detach().requires_grad_(p.requires_grad) for p in parts]
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = (fused_conv.fused_conv if fused else plain_conv)(parts, conv, relu)
    (out.float() * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
    grads = [conv.weight.grad, conv.bias.grad] + [p.grad for p in parts if p.requires_grad]
    return out.detach().float(), [g.clone().float() for g in grads]


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("grad_parts", [(True, True), (False, True), (False, False)])
def test_fused_and_plain_convolution_agree_in_values_and_gradients(bf16, relu, grad_parts, monkeypatch):
    """Two input parts (one without a gradient, as the history frames), channels_last weights: the fused
    op gives the plain convolution's output and weight, bias and input gradients."""
    if fused_conv._fused_op() is None:
        pytest.skip("this PyTorch build has no oneDNN fused convolution")
    if bf16 and not fused_conv.bf16_convolution_supported():
        pytest.skip("this CPU has no oneDNN bf16 convolution (needs AVX512BW/VL/DQ or AVX-NE-CONVERT)")
    torch.manual_seed(0)
    conv = nn.Conv2d(5, 6, 3, padding=1).to(memory_format=torch.channels_last)
    parts = [torch.randn(2, 3, 9, 7, requires_grad=grad_parts[0]), torch.randn(2, 2, 9, 7, requires_grad=grad_parts[1])]
    calls = []
    apply = fused_conv._FusedConv.apply
    monkeypatch.setattr(fused_conv._FusedConv, "apply", lambda *args: calls.append(1) or apply(*args))
    fused_out, fused_grads = values_and_gradients(conv, parts, relu, fused=True, bf16=bf16)
    plain_out, plain_grads = values_and_gradients(conv, parts, relu, fused=False, bf16=bf16)
    assert calls == [1]  # the fused op ran, not the fallback
    assert len(fused_grads) == 2 + sum(grad_parts)
    assert (fused_out == 0).any() == relu  # the ReLU applied, or not
    tolerance = dict(rtol=2e-2, atol=2e-2) if bf16 else dict(rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fused_out, plain_out, **tolerance)
    for fused, plain in zip(fused_grads, plain_grads):
        torch.testing.assert_close(fused, plain, **tolerance)


def test_a_failing_fused_op_falls_back_to_the_plain_convolution_for_good(monkeypatch):
    def broken(*args):
        raise RuntimeError("mkldnn convolution: unsupported\nmore detail")

    monkeypatch.setattr(fused_conv, "_failed", [])
    monkeypatch.setattr(fused_conv, "_fused_op", lambda: object())  # present, as far as the check goes
    monkeypatch.setattr(fused_conv._FusedConv, "apply", broken)
    torch.manual_seed(0)
    conv, x = nn.Conv2d(3, 4, 3, padding=1), torch.randn(2, 3, 6, 6, requires_grad=True)
    with pytest.warns(RuntimeWarning, match="fused convolution failed .RuntimeError: mkldnn convolution: unsupported."):
        out = fused_conv.fused_conv(x, conv)
    torch.testing.assert_close(out, torch.relu(conv(x)), rtol=0, atol=0)
    out.sum().backward()
    assert x.grad is not None and fused_conv._failed == ["RuntimeError: mkldnn convolution: unsupported"]
    torch.testing.assert_close(fused_conv.fused_conv(x, conv, relu=False), conv(x), rtol=0, atol=0)  # no retry


def test_bf16_without_cpu_support_is_the_plain_convolution_and_fp32_stays_fused(monkeypatch):
    """On a CPU where oneDNN refuses bf16 convolutions the bf16 call takes the plain path with no failure
    recorded, so the fp32 calls after it still fuse."""
    if fused_conv._fused_op() is None:
        pytest.skip("this PyTorch build has no oneDNN fused convolution")
    monkeypatch.setattr(fused_conv, "_failed", [])
    monkeypatch.setattr(fused_conv, "bf16_convolution_supported", lambda: False)
    calls = []
    apply = fused_conv._FusedConv.apply
    monkeypatch.setattr(fused_conv._FusedConv, "apply", lambda *args: calls.append(1) or apply(*args))
    torch.manual_seed(0)
    conv, x = nn.Conv2d(3, 4, 3, padding=1).to(memory_format=torch.channels_last), torch.randn(2, 3, 6, 6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = fused_conv.fused_conv(x, conv)
    assert calls == [] and out.dtype == torch.bfloat16 and fused_conv._failed == []
    torch.testing.assert_close(fused_conv.fused_conv(x, conv), torch.relu(conv(x)), rtol=1e-5, atol=1e-5)
    assert calls == [1]


def test_inputs_at_fault_raise_and_leave_the_fused_op_on(monkeypatch):
    """A wrong input fails the plain convolution too: that error is raised, and fusing stays on."""
    if fused_conv._fused_op() is None:
        pytest.skip("this PyTorch build has no oneDNN fused convolution")
    monkeypatch.setattr(fused_conv, "_failed", [])
    with pytest.raises(RuntimeError):
        fused_conv.fused_conv(torch.randn(2, 4, 6, 6), nn.Conv2d(3, 4, 3, padding=1))
    assert fused_conv._failed == []


def test_without_the_private_op_it_is_the_plain_convolution(monkeypatch):
    monkeypatch.setattr(fused_conv, "_fused_op", lambda: None)
    monkeypatch.setattr(fused_conv._FusedConv, "apply", lambda *args: pytest.fail("the fused op was called"))
    conv, x = nn.Conv2d(3, 4, 3, padding=1), torch.randn(2, 3, 6, 6)
    torch.testing.assert_close(fused_conv.fused_conv([x[:, :1], x[:, 1:]], conv), torch.relu(conv(x)))


def test_importing_it_registers_nothing_and_its_counter_counts_the_fused_op():
    code = ("import torch.utils.flop_counter as f; before = dict(f.flop_registry); "
            "import gantree.models.multiscale; print(f.flop_registry == before)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "True\n"
    conv, x = nn.Conv2d(3, 4, 3, padding=1), torch.randn(2, 3, 6, 6)
    counts = []
    for fuse in (True, False):
        counter = flop_counter()
        with counter, torch.no_grad():
            (fused_conv.fused_conv if fuse else plain_conv)([x], conv)
        counts.append(counter.get_total_flops())
    assert counts[0] == counts[1] == 2 * 2 * 4 * 6 * 6 * 3 * 3 * 3  # 2 FLOPs per multiply-add
