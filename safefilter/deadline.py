"""A call with a deadline: run a function on a worker thread and stop waiting for it when the deadline passes.

Python cannot interrupt a thread, so a late call keeps running in the background and its result is dropped. The
runner has one worker: while a late call is still running, every new call is refused at once (``busy``) instead of
starting another thread, so a verifier that hangs costs one thread, never a pile of them.
"""

from __future__ import annotations

import enum
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


class Outcome(str, enum.Enum):
    """How a call with a deadline ended."""

    DONE = "done"  # returned within the deadline; ``value`` is its result
    RAISED = "raised"  # raised within the deadline; ``error`` is the exception
    LATE = "late"  # still running at the deadline; its result will be dropped
    BUSY = "busy"  # not started: an earlier late call still holds the worker

    def __str__(self) -> str:
        return self.value


@dataclass
class _Job:
    call: Callable[[], Any]
    done: threading.Event = field(default_factory=threading.Event)
    value: Any = None
    error: BaseException | None = None


class DeadlineRunner:
    """Runs calls on one daemon worker thread and waits for each at most ``timeout_s``.

    The worker is a daemon thread, so a call that never returns does not keep the interpreter from exiting.
    """

    def __init__(self, name: str = "safefilter-deadline") -> None:
        self._name = name
        self._jobs: queue.SimpleQueue[_Job] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._pending: _Job | None = None  # the late job still running, if any

    def run(self, call: Callable[[], Any], timeout_s: float) -> tuple[Outcome, Any]:
        """Run ``call()`` and wait at most ``timeout_s`` [s].

        Returns:
            ``(outcome, value)``: the result for DONE, the exception for RAISED, None otherwise.
        """
        with self._lock:
            if self._pending is not None and not self._pending.done.is_set():
                return Outcome.BUSY, None
            self._pending = None
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name=self._name, daemon=True)
                self._thread.start()
            job = _Job(call)
            self._jobs.put(job)
        if not job.done.wait(timeout_s):
            with self._lock:
                self._pending = job
            return Outcome.LATE, None
        if job.error is not None:
            return Outcome.RAISED, job.error
        return Outcome.DONE, job.value

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                job.value = job.call()
            except BaseException as error:  # handed to the caller, which fails closed on it
                job.error = error
            finally:
                job.done.set()
