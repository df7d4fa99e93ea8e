"""Stopping a training cleanly, and saving its state often enough that a kill loses little.

A training saves its resume state at every validation (``reduced``: every 4000 episodes,
about an hour on one CPU core without bfloat16 units). Between validations it also saves
once ``save_every_seconds`` have passed since the last save (``SaveSchedule``): killed
outright (SIGKILL, a machine taken away), a run loses the update under way and at most
that much work before it. SIGTERM, or a first Ctrl-C, asks it to stop (``StopSignals``): it
finishes the update under way (and a validation that falls on it), saves and exits with
128 + the signal's number; a second one stops it at once. Where the state was saved does
not change the result: a resumed run ends with the weights of a run never stopped
(tests/test_train_stopping.py).

Under torchrun, SIGTERM to torchrun reaches the ranks, but torchrun kills them after its own
shutdown timeout (30 s by default), which a long update may outlast: the state is then the
last one saved.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

SIGNALS = (signal.SIGTERM, signal.SIGINT)


RESUME = "the training state is saved: continue with --resume"


class Stopped(KeyboardInterrupt):
    """A training stopped on request with its state saved. ``where``: where it stopped
    ("stopped by SIGTERM at 96 episodes (update 9)"); ``remedy``: how to go on;
    ``signal_name``: the request ("SIGTERM"; None: another process's); ``exit_code`` is the
    shell's 128 + its number (143 for SIGTERM, 130 for Ctrl-C and for another process's)."""

    def __init__(self, where: str, signal_name: str | None, remedy: str = RESUME):
        super().__init__(f"{where}; {remedy}")
        self.where = where
        self.signal_name = signal_name
        self.exit_code = 128 + int(signal.Signals[signal_name or "SIGINT"])


class StopSignals:
    """While entered, SIGTERM and SIGINT record a stop request instead of ending the process.

    Call the object for the request: the signal's name ("SIGTERM"), or None. A second signal
    raises ``KeyboardInterrupt`` at once (the state saved last stays); one that comes within
    ``REPEAT_SECONDS`` of the first is the same request delivered twice (a terminal's Ctrl-C
    reaches torchrun's ranks both directly and through torchrun) and is ignored.
    ``forward(number)``, when given, is called with every signal taken (``ditaeval train
    --nproc`` hands them on to its ranks); ``quiet``: print no notice (the ranks but rank 0,
    and the parent of ``--nproc``'s ranks, whose rank 0 prints it). Outside the main thread,
    where Python takes no signals (a Ray task's thread), it installs nothing.
    """

    REPEAT_SECONDS = 2.0

    def __init__(self, forward: Callable[[int], None] | None = None, quiet: bool = False):
        self.requested: signal.Signals | None = None
        self._forward = forward
        self._quiet = quiet
        self._first_at = 0.0
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for number in SIGNALS:
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for number, handler in self._previous.items():
            # None: a handler installed from C, which Python cannot put back; the default then.
            signal.signal(number, signal.SIG_DFL if handler is None else handler)
        self._previous = {}

    def __call__(self) -> str | None:
        return None if self.requested is None else self.requested.name

    def _handle(self, number: int, frame) -> None:
        repeated = self.requested is not None
        if repeated and time.monotonic() - self._first_at < self.REPEAT_SECONDS:
            return
        if self._forward is not None:
            self._forward(number)
        if repeated:
            raise KeyboardInterrupt
        self.requested, self._first_at = signal.Signals(number), time.monotonic()
        if not self._quiet:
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
