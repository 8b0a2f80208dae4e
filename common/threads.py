"""Throwaway math on torch's CPU worker threads before the real work.

The first vectorised op that a process hands to torch's intra-op worker thread can return values
up to about 4e-5 off (relative) in that thread's share of the tensor on a loaded host (rarely; the
main thread's share is right; docs/performance.md). A result that depends on it (the initial
Gaussians, a learning rate scaled by the scene size) would then differ between two runs of the
same command. ``warm_up`` makes those first calls on data that is thrown away, once per process
and thread count.
"""

from __future__ import annotations

import torch

_WARM: set[int] = set()


def warm_up() -> None:
    """Run the common elementwise and matrix ops twice on tensors large enough to be split over
    every intra-op thread (10-60 ms the first time in a process, then nothing until the thread
    count changes)."""
    threads = torch.get_num_threads()
    if threads in _WARM:
        return
    x = torch.linspace(0.5, 2.0, 1 << 17)
    m = x[: 256 * 256].reshape(256, 256)
    for _ in range(2):
        for op in (torch.exp, torch.log, torch.sqrt, torch.sigmoid, torch.tanh, torch.sin):
            op(x)
        x.double().log()
        m @ m
    _WARM.add(threads)
