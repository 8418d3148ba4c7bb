"""Process-level CPU settings that make the learner fast on a small CPU (call once, at the start of a script).

Why each setting (``benchmarks/learner.py`` times the update with them, ``--no-tune`` without):

- glibc ``malloc`` returns large freed blocks (the critics' ``[10, 256, 256]`` activations are 2.6 MB each)
  to the OS, so every update page-faults them back in. Raising the mmap and trim thresholds keeps them in
  the heap.
- Denormal floats are slow on x86 and can appear in saturated tanh gradients; flushing them to zero is
  numerically irrelevant for training.

Nothing here changes results beyond denormal flushing; it is opt-in because it is process-global.

Examples:
    >>> settings = configure_cpu_learner()
    >>> sorted(settings)  # doctest: +ELLIPSIS
    [...]
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

import torch

__all__ = ["configure_cpu_learner", "cpu_has_bf16_matmuls", "release_free_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def configure_cpu_learner(
    *,
    num_threads: int | None = None,
    flush_denormal: bool = True,
    tune_malloc: bool = True,
    mmap_threshold: int = 32 * 1024 * 1024,
    trim_threshold: int = 1 << 30,
) -> dict:
    """Apply the settings above; returns what was applied.

    Keyword Args:
        num_threads (int, optional): ``torch.set_num_threads``. Defaults to ``None`` (unchanged).
        flush_denormal (bool): ``torch.set_flush_denormal(True)``. Defaults to ``True``.
        tune_malloc (bool): glibc ``mallopt`` of the mmap and trim thresholds (Linux/glibc only; a
            no-op elsewhere). Defaults to ``True``.
        mmap_threshold (int): blocks above this size are mmapped. Defaults to 32 MiB (glibc's maximum).
        trim_threshold (int): free heap kept before trimming. Defaults to 1 GiB.
    """
    applied: dict = {}
    if num_threads is not None:
        torch.set_num_threads(num_threads)
        applied["num_threads"] = num_threads
    if flush_denormal:
        applied["flush_denormal"] = bool(torch.set_flush_denormal(True))
    if tune_malloc and sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(
                libc.mallopt(_M_TRIM_THRESHOLD, trim_threshold)
            )
        except (OSError, AttributeError):  # not glibc (e.g. musl): leave malloc alone
            ok = False
        applied["tune_malloc"] = ok
    return applied


def release_free_memory() -> bool:
    """Give the heap's free pages back to the OS now (glibc ``malloc_trim(0)``; a no-op elsewhere).

    :func:`configure_cpu_learner` keeps freed memory in the heap, so that the learner's buffers are not
    page-faulted back at every update; a checkpoint's one-off copies (a replay chunk and its serialised
    bytes) would then stay resident for the rest of the run. Called after each checkpoint, this hands them
    back, once per checkpoint. Returns whether memory was released.

    Examples:
        >>> isinstance(release_free_memory(), bool)
        True
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.malloc_trim(0))
    except (OSError, AttributeError):  # not glibc
        return False


def cpu_has_bf16_matmuls() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX512-BF16 or AMX tiles), as torch reports it: where it
    does not, bfloat16 matmuls are emulated and far slower than float32's.

    Examples:
        >>> isinstance(cpu_has_bf16_matmuls(), bool)
        True
    """
    probes = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(bool(probe()) for probe in probes if probe is not None)
