"""SIGINT and SIGTERM as a request to stop between two iterations (a consistent, checkpointed state)."""

from __future__ import annotations

import signal
from typing import Any


class StopSignals:
    """While installed, SIGINT and SIGTERM set :attr:`signum` instead of stopping the process.

    The training loop reads :attr:`signum` after each iteration and stops there; a second
    SIGINT raises ``KeyboardInterrupt`` at once (for a loop that does not come back). Outside
    the main thread, where Python cannot install handlers, nothing is installed.
    """

    def __init__(self) -> None:
        #: the signal that asked to stop (None: keep going)
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum

    def install(self) -> None:
        """Route SIGINT and SIGTERM to :attr:`signum` (outside the main thread: nothing)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread
                pass

    def restore(self) -> None:
        """Put back the handlers that were there before :meth:`install`."""
        for sig, prev in self._previous.items():
            signal.signal(sig, prev)
        self._previous = {}
