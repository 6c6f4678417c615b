"""Whether bf16 arithmetic is native on a device, for the ``auto`` precision defaults.

On x86 CPUs oneDNN runs bf16 convolutions and matrix products natively only with AMX (``amx_bf16``)
or AVX512-BF16 (``avx512_bf16``); elsewhere it emulates them, and a bf16 tree search is then far
slower than fp32 (measured on an AVX512 Xeon without either: a depth-1 decision over the cpu GAN
took ~1 s in bf16 against ~20 ms in fp32, one thread). CUDA devices from compute capability 8.0 do
bf16 natively.
"""

from __future__ import annotations

import functools
import platform


@functools.cache
def cpu_has_native_bf16() -> bool:
    """True where the CPU advertises AMX-BF16 or AVX512-BF16 (Linux x86 reads /proc/cpuinfo; elsewhere
    arm64 is assumed native, other CPUs not)."""
    machine = platform.machine().lower()
    if machine in ("arm64", "aarch64"):
        return True
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool({"amx_bf16", "avx512_bf16"} & flags)
    except OSError:
        pass
    return False


def native_bf16(device) -> bool:
    """bf16 is fast on ``device`` (a torch.device or its name): a CUDA device of compute capability
    >= 8.0, or a CPU with :func:`cpu_has_native_bf16`."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.get_device_capability(device)[0] >= 8
    return device.type == "cpu" and cpu_has_native_bf16()


def resolve_bf16(bf16: bool | None, device="auto") -> bool:
    """``bf16`` as given, or for ``None`` whether ``device`` (``auto``: a CUDA GPU when present, else the
    CPU) computes bf16 natively: the default of the trainers' ``--bf16``."""
    if bf16 is not None:
        return bool(bf16)
    import torch

    if str(device) == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return native_bf16(device)
