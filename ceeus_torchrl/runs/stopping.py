"""Stopping a long run safely: the first Ctrl-C (or SIGTERM) asks, the second forces.

The free-play recipe runs for hours to days. A stop signal must not lose
that work, nor leave a half-written state behind, so :class:`StopSignals`
turns the first SIGINT/SIGTERM into a request that the recipe honours at
the next safe point (after the current environment step, or at once where
the recipe can roll back: while training, or while waiting on workers), and
the second into an immediate exit.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType, TracebackType

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequested(Exception):  # noqa: N818 - a request, not an error
    """Raised at a safe point after a stop signal; the recipe saves and exits."""


class StopSignals:
    """Catch SIGINT and SIGTERM for the duration of a ``with`` block.

    The first signal sets :attr:`requested` (and prints one line saying what
    happens next). :meth:`check` raises :class:`StopRequested` when a stop
    was requested; inside :meth:`immediate` the signal raises it at once.
    The second signal exits the process at once (``os._exit``), without
    cleaning up: whatever was saved last stays as it was.

    Examples:
        >>> import os, signal
        >>> with StopSignals() as stop:
        ...     os.kill(os.getpid(), signal.SIGTERM)
        ...     stop.requested, stop.signal_name
        (True, 'SIGTERM')
    """

    def __init__(self, message: str = "stopping after the current step") -> None:
        self.message = message
        self.requested = False
        self.signal_name: str | None = None
        self._raise_at_once = False
        self._previous: dict[int, object] = {}

    @property
    def exit_status(self) -> int:
        """The shell's status for a process stopped by the signal (130 for SIGINT, 143 for SIGTERM)."""
        number = signal.SIGTERM if self.signal_name == "SIGTERM" else signal.SIGINT
        return 128 + int(number)

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():  # signals reach only it
            for sig in SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, kind: type | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self.requested:
            sys.stderr.write(f"\n{name} again: exiting at once (work since the last "
                             "checkpoint is lost)\n")
            sys.stderr.flush()
            os._exit(128 + signum)
        self.requested, self.signal_name = True, name
        sys.stderr.write(f"\n{name}: {self.message}; {name} again exits at once\n")
        sys.stderr.flush()
        if self._raise_at_once:
            raise StopRequested(name)

    def check(self) -> None:
        """Raise :class:`StopRequested` if a stop was requested."""
        if self.requested:
            raise StopRequested(self.signal_name)

    @contextlib.contextmanager
    def immediate(self) -> Iterator[None]:
        """A block that a stop signal interrupts at once (its work is rolled back by the caller)."""
        self.check()
        self._raise_at_once = True
        try:
            yield
        finally:
            self._raise_at_once = False
