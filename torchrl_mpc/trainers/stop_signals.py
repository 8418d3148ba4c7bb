"""Stopping a run from outside: SIGTERM (``kill``, a service manager's or a container's stop) stops it as Ctrl-C does.

A rig's learner is often not in a terminal: systemd, docker and SLURM stop a process with SIGTERM, whose default
action ends the interpreter at once, with no checkpoint of what was collected since the last one. A shell also
starts its background jobs (``cmd &``, ``nohup cmd &``) with SIGINT *ignored*, and Python then never raises
``KeyboardInterrupt``: Ctrl-C sent to such a process (or to its group) does nothing at all.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator


class StopRequested(KeyboardInterrupt):
    """Raised in the main thread on SIGTERM: a ``KeyboardInterrupt`` so it takes Ctrl-C's path (nothing that catches
    ``Exception`` swallows it) and the runner stops its plants and commits a checkpoint."""


def sigint_ignored() -> bool:
    """Whether Ctrl-C reaches this process as ``KeyboardInterrupt`` (it does not when SIGINT was inherited ignored)."""
    return signal.getsignal(signal.SIGINT) is signal.SIG_IGN


@contextlib.contextmanager
def stop_on_sigterm(who: str) -> Iterator[None]:
    """Within the block, the first SIGTERM raises :class:`StopRequested` in the main thread; a second one ends the
    process at once, as SIGTERM does by default (a service manager's stop that must not wait for the commit).

    Leaves a SIGTERM handler someone else installed alone, and does nothing outside the main thread (Python runs
    signal handlers only there). Says so when SIGINT is ignored, since Ctrl-C then cannot stop the run.

    Examples:
        >>> with stop_on_sigterm("my runner"):
        ...     pass  # run the loop here: ``kill <pid>`` now stops it through ``except KeyboardInterrupt``
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if sigint_ignored():
        print(f"{who}: SIGINT is ignored in this process (a shell starts its background jobs so), so Ctrl-C will "
              f"not stop it; `kill {os.getpid()}` (SIGTERM) stops it the same way: plants stopped, checkpoint "
              "committed", file=sys.stderr)
    previous = signal.getsignal(signal.SIGTERM)
    if previous is not signal.SIG_DFL:
        yield
        return

    def request_stop(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # one request: the next SIGTERM is the default, immediate end
        raise StopRequested(f"{signal.Signals(signum).name} received")

    signal.signal(signal.SIGTERM, request_stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
