"""Stop requests: SIGINT (Ctrl-C) and SIGTERM end a run at the next safe point (host).

Schedulers, ``docker stop`` and ``kill`` send SIGTERM; a terminal's Ctrl-C sends SIGINT.
Inside :class:`StopRequests` both only record the request: the training loop finishes the
chunk it is in, writes that chunk's records, saves a checkpoint labelled with the step of
the state it holds, and exits (status 128 + the signal number: 130 for SIGINT, 143 for
SIGTERM). A second signal raises ``KeyboardInterrupt`` at once (no new checkpoint; the
last one is kept).
"""

from __future__ import annotations

import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequests:
    """Context manager turning SIGINT/SIGTERM into a flag (main thread only; elsewhere it
    changes nothing and :attr:`signal` stays None).

    Attributes:
        signal: the first signal received, or None.
    """

    def __init__(self, stream=None):
        self.signal: int | None = None
        self._stream = stream
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        return self.signal is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signal).name if self.signal is not None else ""

    @property
    def exit_status(self) -> int:
        """128 + the signal number (the shell's convention): 130 SIGINT, 143 SIGTERM."""
        return 128 + int(self.signal) if self.signal is not None else 0

    def _handle(self, signum, frame) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signum
        stream = self._stream if self._stream is not None else sys.stderr
        stream.write(
            f"\n{signal.Signals(signum).name}: stopping after the current chunk with a "
            "checkpoint (send it again to stop at once, keeping the last checkpoint)\n"
        )
        stream.flush()

    def __enter__(self) -> StopRequests:
        if threading.current_thread() is threading.main_thread():
            for signum in SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
