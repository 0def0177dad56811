"""How many threads torch may use while capa trains.

One. The networks here are small (64 to 128 units, batched over at most a few dozen trials):
a second thread gains little on a quiet machine and costs a lot on a busy one, where torch's
spinning OpenMP workers wait for a core (`benchmarks/aba_threads.py`: DDQN for README
command 1, 30 trials, 2 threads took 0.63x the time of 1 on a quiet machine and 3.4x with the
other core busy; the task-set PPO: 3 s of sqrt in 600 steps on a busy machine).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

THREADS = 1


@contextmanager
def torch_threads(n: int = THREADS) -> Iterator[None]:
    """torch's intra-op threads set to `n` for the block, and restored after it."""
    import torch

    saved = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(saved)
