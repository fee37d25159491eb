"""Recording every CAN frame the device set receives and sends to a python-can log file,
from a writer thread of its own so that recording never blocks the control cycle.
"""

from __future__ import annotations

import queue
from pathlib import Path

import can

from hil.core.clock import WALL

__all__ = ["FrameRecorder"]


class FrameRecorder(can.Listener):
    """Record every frame to a python-can log file (.blf, .asc, .log, ...) from a writer
    thread: ``on_message_received`` and ``record_sent`` only enqueue, so recording
    never blocks the cycle. ``stop()`` writes what is queued and closes the file.

    The writer is a real thread on the machine's clock (``WALL``) whatever clock the device
    set runs on: it writes a file, it takes no part in the timing of the rig.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._writer = can.Logger(str(self.path))
        self._q: queue.SimpleQueue[can.Message | None] = queue.SimpleQueue()
        self.count = 0
        self._stopped = False
        self._thread = WALL.start_thread(self._run, "can-recorder")   # a file writer: always a real thread

    def on_message_received(self, msg: can.Message) -> None:
        self._q.put(msg)

    def record_sent(self, msg: can.Message) -> None:
        self._q.put(msg)

    def _run(self) -> None:
        while True:
            msg = self._q.get()
            if msg is None:
                break
            self._writer.on_message_received(msg)
            self.count += 1

    def stop(self) -> None:
        """Write what is queued and close the file (idempotent: the notifier stops its listeners too)."""
        if self._stopped:
            return
        self._stopped = True
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join(timeout=10.0)
        self._writer.stop()
