"""No process outlives the command that started it.

A worker process (an evaluation worker, a scene-building pool worker, a training rank)
calls ``exit_with_parent()`` first: it then ends as soon as the process that started it is
gone. A parent killed with SIGKILL (or SIGTERM, whose default action runs no cleanup)
cannot stop its children itself, and they would compute, write files, or wait on a queue
nobody reads, for ever.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import threading


def exit_with_parent() -> None:
    """In a process started by ``multiprocessing`` (any start method): exit, with status 1,
    when its parent dies. A watcher thread waits on the parent's sentinel; nothing else of
    the process changes. In a process not started so: nothing."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()
