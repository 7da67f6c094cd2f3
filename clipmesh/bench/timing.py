"""Small timing helpers shared by the benchmarks.

On a GPU, kernels run after the Python call returns: a timer is read only after
``synchronize(device)``, or it measures the queueing, not the work.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch


def synchronize(device: torch.device | str | None) -> None:
    """Wait for the work queued on ``device`` (CUDA or MPS); nothing on the CPU."""
    kind = torch.device(device).type if device is not None else "cpu"
    if kind == "cuda":
        torch.cuda.synchronize(device)
    elif kind == "mps":
        torch.mps.synchronize()


def timed_seconds(
    fn: Callable[[], object], repeats: int, device: torch.device | str | None = None
) -> list[float]:
    """Wall times of ``repeats`` (at least one) calls of ``fn()`` in seconds, each timed to
    the end of its work on ``device``."""
    synchronize(device)
    samples = []
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        fn()
        synchronize(device)
        samples.append(time.perf_counter() - start)
    return samples


def median_seconds(
    fn: Callable[[], object],
    repeats: int,
    warmup: int = 1,
    device: torch.device | str | None = None,
) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls after ``warmup`` calls,
    each timed to the end of its work on ``device``."""
    for _ in range(warmup):
        fn()
    return statistics.median(timed_seconds(fn, repeats, device))


def peak_memory_mb(device: torch.device | str) -> float | None:
    """The most memory torch's allocator held on a CUDA ``device`` since the last reset, MiB;
    None elsewhere."""
    if torch.device(device).type != "cuda":
        return None
    return round(torch.cuda.max_memory_allocated(device) / 2**20, 1)


def reset_peak_memory(device: torch.device | str) -> None:
    """Start :func:`peak_memory_mb`'s count afresh (CUDA only)."""
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
