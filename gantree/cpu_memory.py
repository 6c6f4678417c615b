"""Keep large freed tensors in the process heap instead of handing them back to the OS (glibc, Linux).

glibc serves allocations above its mmap threshold (dynamic, at most 32 MB) with fresh mmap pages and
unmaps them on free, so every training iteration or tree search that makes the same 15-60 MB
activations page-faults them in again: measured on the AMX CPU, a ReLU backward over a 29 MB tensor
took 29.5 ms against 4.2 ms for a 14.5 MB one, and raising the thresholds made a GAN training iteration
~14% faster and a depth-2 tree decision ~18% faster (same values: only where memory comes from
changes). Freed memory up to ``TRIM_BYTES`` then stays with the process (its resident size keeps its
peak). Called by the trainers, the learned dynamics and the CLI; a no-op elsewhere.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

MMAP_THRESHOLD_BYTES = 256 << 20
"""Allocations up to this size come from the heap (reused) rather than fresh mmap pages."""
TRIM_BYTES = 1 << 30
"""Free memory at the top of the heap kept rather than returned to the OS."""
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_done = False


def keep_large_allocations() -> bool:
    """Raise glibc's mmap and trim thresholds once per process; True if they are set."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other libcs without mallopt
        return False
    _done = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_BYTES))
    return _done


def flush_denormals() -> None:
    """Treat denormal floats as zero on CPU, for the rest of the process.

    Adam's moment estimates of parameters whose gradient stays zero (dead ReLU units) decay by
    0.9 / 0.999 per step into the denormal range, where x86 float arithmetic is ~100x slower: on a
    Pong DQN run the fused Adam step grew from 2 ms to ~17 ms after ~40k gradient steps (measured
    with perf). Values below 1e-38 change no result that matters."""
    import torch  # here: the CLI imports this module, and torch is slow to import

    torch.set_flush_denormal(True)
