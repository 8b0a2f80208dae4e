"""Throwaway math on torch's CPU worker threads before the real work.

On a loaded 2-core host, the first vectorised op that a process hands to torch's intra-op worker
thread has been seen now and then to return values up to about 4e-5 off (relative) in that
thread's share of the tensor; the main thread's share was right. With ``torch.log`` on 5,778
floats as the first op of a fresh process this showed in 6 of about 1,430 processes under load;
with the same call, or ``torch.exp`` on other data, made once before it, in none of about 1,050.
A result that depends on it (the initial Gaussians, a learning rate scaled by the scene size)
then differs between two runs of the same command. ``warm_up`` makes those first calls on data
that is thrown away, once per process and thread count.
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
