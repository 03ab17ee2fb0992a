"""One-thread executors shared by a process: the engine convolves ahead of its recurrence in
one, the offline pipeline analyses the next piece of audio in another."""

from __future__ import annotations

import os

_POOLS: dict = {}  # name -> the one-thread executor of that name


def thread_pool(name: str):
    """A one-thread executor of this process by ``name`` (made on first use), for the
    overlapping stages of the engine and the pipeline."""
    pool = _POOLS.get(name)
    if pool is None:
        # imported here: concurrent.futures is ~20 ms of a cold start that may need no thread
        from concurrent.futures import ThreadPoolExecutor

        pool = _POOLS.setdefault(name, ThreadPoolExecutor(1, thread_name_prefix=name))
    return pool


def _forget_in_child() -> None:
    # a process forked from this one has none of the pools' threads: work sent to them would
    # never run
    _POOLS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_in_child)
