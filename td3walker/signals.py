"""Ctrl-C and SIGTERM while training: a flag the loop reads at safe points, never an exception mid-chunk."""

from __future__ import annotations

import signal
import threading


class StopFlag:
    """Set by SIGINT/SIGTERM while training, so the loop can stop at a safe point (the end of
    the chunk in hand). A second signal, or one once the loop is ``winding_down``, sets
    ``hurry``: skip the evaluation being waited for. While ``saving``, signals never raise:
    the run's files are being written."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self.hurry = False
        self.winding_down = False
        self.saving = False
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.saving:
            print("td3walker: saving the run, a few seconds more", flush=True)
        if self.signal is not None or self.winding_down or self.saving:
            self.hurry = True  # never raised mid-chunk: the checkpoint must match the buffer
        self.signal = self.signal or signum

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
