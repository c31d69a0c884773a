"""Run a function on several threads at once, under heavy thread switching (for the thread-safety tests)."""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def run_concurrently(work: Callable[[int], T], n_threads: int, timeout_s: float = 120.0) -> dict[int, T]:
    """``work(i)`` on ``n_threads`` threads with a 1 µs switch interval; returns each thread's result by index."""
    results: dict[int, T] = {}

    def target(i: int) -> None:
        results[i] = work(i)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=target, args=(i,)) for i in range(n_threads)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=timeout_s)
    finally:
        sys.setswitchinterval(interval)
    return results
