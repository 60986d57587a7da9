"""The explorer's moves and their answers, newest first: request() records a move; the serving
thread (or, without a background thread, the caller) computes the newest one, and a move that
comes in meanwhile supersedes it (the running one stops at its next stage and is dropped), so work
never queues behind the user. Once no move is waiting, the once-tasks run (they may find new moves,
which are served first)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any


class Worker:
    """serve(n, payload, superseded): answer move n (``superseded()`` says whether a newer one came
    in); idle(): the once-tasks, run when every move so far is served."""

    def __init__(
        self,
        serve: Callable[[int, Any, Callable[[], bool]], None],
        idle: Callable[[], None],
        background: bool,
    ):
        self._serve_one, self._idle_tasks = serve, idle
        self.background = bool(background)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._requested = 0
        self._served = 0
        self._payload: Any = None
        self._closed = False
        if self.background:
            self._thread = threading.Thread(target=self._loop, name="rsjax-explore", daemon=True)
            self._thread.start()

    def request(self, payload) -> None:
        """A new move: ``payload`` is what serve() gets (the newest replaces any not yet served)."""
        with self._lock:
            self._payload = payload
            self._requested += 1
            self._idle.clear()
        if self.background:
            self._wake.set()
        else:
            self.run()

    def pending(self) -> bool:
        return self._requested != self._served

    def _loop(self) -> None:
        while not self._closed:
            self._wake.wait()
            self._wake.clear()
            if not self._closed:
                self.run()

    def run(self) -> None:
        """Serve every move so far, newest first, then the once-tasks; then idle."""
        while True:
            while True:
                with self._lock:
                    n, payload = self._requested, self._payload
                    if self._served == n:
                        break
                self._serve_one(n, payload, lambda n=n: self._requested != n)
                with self._lock:
                    self._served = n
            self._idle_tasks()
            with self._lock:
                if self._requested == self._served:
                    self._idle.set()
                    return

    def wait(self, timeout: float | None) -> bool:
        """Whether every move so far was served within ``timeout`` seconds."""
        return self._idle.wait(timeout)

    def close(self) -> None:
        self._closed = True
        self._wake.set()
