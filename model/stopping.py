"""A training run stopped by SIGINT or SIGTERM: after the current step, with its checkpoint; a second signal at once."""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator, Protocol

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # what a terminal and schedulers send


class Stopped(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the run between two steps, after it saved its checkpoint."""

    def __init__(self, signum: int, step: int, checkpoint: str):
        self.signum, self.step, self.checkpoint = signum, step, checkpoint
        super().__init__(f"stopped by {signal.Signals(signum).name} after step {step}; saved {checkpoint}")


class Stoppable(Protocol):
    stop_signal: int  # 0, or the signal that asked the run to stop after its current step


@contextmanager
def stop_on_signals(run: Stoppable) -> Iterator[None]:
    """While inside: SIGINT and SIGTERM set `run.stop_signal` (the run stops after the current step, with a
    checkpoint); a second one interrupts at once (KeyboardInterrupt; checkpointed only between steps)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # handlers can only be set from the main thread: signals keep their default meaning
        return

    def ask(signum, frame):
        if run.stop_signal:
            raise KeyboardInterrupt
        run.stop_signal = signum

    previous = {s: signal.signal(s, ask) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
