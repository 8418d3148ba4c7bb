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
    """Whether SIGINT is ignored in this process, so that Ctrl-C never reaches it as ``KeyboardInterrupt`` (a shell
    starts its background jobs so, and they pass it on to what they run).

    Examples:
        >>> isinstance(sigint_ignored(), bool)  # True in a shell's background job (`cmd &`), False in a terminal's
        True
    """
    return signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def restore_default_sigint() -> None:
    """Put SIGINT back at its default, as a terminal's foreground job has it: pass it as ``preexec_fn`` to start a
    runner from a script that may itself be a background job, so that the SIGINT you send the runner reaches it.

    Examples:
        >>> import subprocess, sys
        >>> code = "import signal; print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN)"
        >>> before = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as in a shell's background job
        >>> try:
        ...     [subprocess.run([sys.executable, "-c", code], preexec_fn=start, capture_output=True, text=True)
        ...      .stdout.strip() for start in (None, restore_default_sigint)]
        ... finally:
        ...     _ = signal.signal(signal.SIGINT, before)
        ['True', 'False']
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _request_stop(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # one request: the next SIGTERM is the default, immediate end
    raise StopRequested(f"{signal.Signals(signum).name} received")


def disarm_sigterm() -> None:
    """From here on SIGTERM ends the process at once: call it when a stop has begun (by Ctrl-C, an error or a first
    SIGTERM), so a service manager's SIGTERM does not interrupt the stop itself with a second ``StopRequested``."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is _request_stop:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextlib.contextmanager
def stop_on_sigterm(who: str) -> Iterator[None]:
    """Within the block, the first SIGTERM raises :class:`StopRequested` in the main thread; a second one, or one
    after :func:`disarm_sigterm`, ends the process at once, as SIGTERM does by default (a service manager's stop
    that must not wait for the commit).

    Leaves a SIGTERM handler someone else installed alone, and does nothing outside the main thread (Python runs
    signal handlers only there). Says so on stderr when SIGINT is ignored, since Ctrl-C then cannot stop the run.

    Examples:
        >>> try:
        ...     with stop_on_sigterm("my runner"):
        ...         pass  # the loop: `kill <pid>` raises StopRequested in it (tests/test_stop_signals.py sends one)
        ... except KeyboardInterrupt:  # Ctrl-C's path, SIGTERM's too: stop the plants, commit, re-raise
        ...     raise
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
    signal.signal(signal.SIGTERM, _request_stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def interrupted(err: BaseException) -> bool:
    """Whether ``err`` is, or was raised while handling, a ``KeyboardInterrupt``: a Ctrl-C inside TorchRL's worker
    start-up surfaces as the error of its clean-up (a ``RuntimeError`` from a tensordict's ``__exit__``).

    Examples:
        >>> try:
        ...     try:
        ...         raise KeyboardInterrupt
        ...     except KeyboardInterrupt:
        ...         raise RuntimeError("clean-up failed")
        ... except RuntimeError as err:
        ...     interrupted(err), interrupted(ValueError())
        (True, False)
    """
    seen = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, KeyboardInterrupt):
            return True
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    return False
