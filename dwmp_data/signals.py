"""Ctrl-C and SIGTERM as a request to stop at the next safe point, not an exception anywhere.

A KeyboardInterrupt raised in the middle of lerobot's ``save_episode`` leaves a half-written
``meta/stats.json``, and one raised mid optimiser step leaves half-updated weights; so long runs
(collect, pretrain) install :class:`StopRequest` and check ``requested`` between units of work.
"""

from __future__ import annotations

import signal


class StopRequest:
    """While active, SIGINT / SIGTERM set ``requested``. With ``second_interrupts``, a second
    Ctrl-C raises KeyboardInterrupt at once (for loops whose every write is atomic anyway)."""

    def __init__(self, second_interrupts: bool = False, on_request=None):
        self.requested = False
        self.second_interrupts = second_interrupts
        self.on_request = on_request
        self._prev: dict = {}

    def __enter__(self) -> StopRequest:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._prev[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested and self.second_interrupts and signum == signal.SIGINT:
            raise KeyboardInterrupt
        if not self.requested and self.on_request is not None:
            self.on_request()
        self.requested = True

    def __exit__(self, *exc) -> None:
        for sig, handler in self._prev.items():
            signal.signal(sig, handler)
