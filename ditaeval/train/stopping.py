"""Stopping a training cleanly, and saving its state often enough that a kill loses little.

A training saves its resume state at every validation (``reduced``: every 4000 episodes,
about an hour on one CPU core without bfloat16 units). Between validations it also saves
once ``save_every_seconds`` have passed since the last save (``SaveSchedule``), so a run
killed outright (SIGKILL, a machine taken away) loses at most that much work. SIGTERM, or
a first Ctrl-C, asks it to stop (``StopSignals``): it finishes the update under way, saves
and exits with 128 + the signal's number; a second one stops it at once. Where the state
was saved does not change the result: a resumed run ends with the weights of a run never
stopped (tests/test_train_stopping.py).
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Stopped(KeyboardInterrupt):
    """A training stopped on request with its state saved. ``signal_name``: the request
    ("SIGTERM"; None: another process's); ``exit_code`` is the shell's 128 + its number
    (143 for SIGTERM, 130 for Ctrl-C and for another process's request)."""

    def __init__(self, message: str, signal_name: str | None):
        super().__init__(message)
        self.signal_name = signal_name
        self.exit_code = 128 + int(signal.Signals[signal_name or "SIGINT"])


class StopSignals:
    """While entered, SIGTERM and SIGINT record a stop request instead of ending the process.

    Call the object for the request: the signal's name ("SIGTERM"), or None. A second signal
    raises ``KeyboardInterrupt`` at once (the state saved last stays). ``forward(number)``,
    when given, is called with the first signal (``ditaeval train --nproc`` hands it to its
    ranks). Outside the main thread, where Python takes no signals (a Ray task's thread), it
    installs nothing.
    """

    def __init__(self, forward: Callable[[int], None] | None = None):
        self.requested: signal.Signals | None = None
        self._forward = forward
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for number in SIGNALS:
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous = {}

    def __call__(self) -> str | None:
        return None if self.requested is None else self.requested.name

    def _handle(self, number: int, frame) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt
        self.requested = signal.Signals(number)
        if self._forward is not None:
            self._forward(number)
        print(f"{self.requested.name}: stopping after this update, with the training state saved "
              f"(send it again to stop at once)", file=sys.stderr, flush=True)


@dataclass
class SaveSchedule:
    """When the resume state is due between validations: ``every_seconds`` after the last
    save (None: at validations only; 0: after every update). Wall-clock time, so the
    updates it falls on vary from run to run; the training's result does not."""

    every_seconds: float | None
    last: float = field(default_factory=time.monotonic)

    def due(self) -> bool:
        return self.every_seconds is not None and time.monotonic() - self.last >= self.every_seconds

    def saved(self) -> None:
        self.last = time.monotonic()
