"""Whether bf16 arithmetic is native on a device, for the ``auto`` precision defaults.

On x86 CPUs oneDNN runs bf16 convolutions and matrix products natively only with AMX (``amx_bf16``)
or AVX512-BF16 (``avx512_bf16``), on arm64 only with FEAT_BF16; elsewhere it emulates them, and a bf16
tree search is then far slower than fp32 (measured on an AVX512 Xeon without either: a depth-1 decision over the cpu GAN
took ~1 s in bf16 against ~20 ms in fp32, one thread). CUDA devices from compute capability 8.0 do
bf16 natively.
"""

from __future__ import annotations

import functools
import platform

X86_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
"""x86 ``flags`` of /proc/cpuinfo under which oneDNN computes bf16 natively."""
ARM_BF16_FEATURE = "bf16"
"""The arm64 ``Features`` entry of /proc/cpuinfo (FEAT_BF16, Armv8.6) for bf16 instructions."""


def cpuinfo_has_native_bf16(cpuinfo: str, machine: str) -> bool:
    """Whether the text of /proc/cpuinfo of a ``machine`` (``platform.machine()``) advertises native bf16:
    on x86 a ``flags`` line with AMX-BF16 or AVX512-BF16, on arm64 a ``Features`` line with ``bf16``."""
    arm = machine.lower() in ("arm64", "aarch64")
    key, wanted = ("features", {ARM_BF16_FEATURE}) if arm else ("flags", X86_BF16_FLAGS)
    for line in cpuinfo.splitlines():
        name, _, values = line.partition(":")
        if name.strip().lower() == key:
            return bool(wanted & set(values.split()))
    return False


@functools.cache
def cpu_has_native_bf16() -> bool:
    """True where the CPU advertises native bf16 (:func:`cpuinfo_has_native_bf16` on Linux; on macOS the
    ``hw.optional.arm.FEAT_BF16`` sysctl; False where neither can be read)."""
    machine = platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:
            return cpuinfo_has_native_bf16(handle.read(), machine)
    except OSError:
        pass
    if platform.system() == "Darwin" and machine.lower() == "arm64":
        import subprocess

        try:
            answer = subprocess.run(["sysctl", "-n", "hw.optional.arm.FEAT_BF16"], capture_output=True, text=True,
                                    timeout=5, check=False).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return False
        return answer == "1"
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
