"""The virtual bus server's wait on its sockets: a ``select.select`` poller and the loop thread's timer slack.

:class:`Poller` is what :mod:`simulated_bus.vbus_server`'s loop needs of a selector;
:func:`set_timer_slack_ns` makes that loop's waits wake close to their deadline (Linux).
"""

from __future__ import annotations

import select
import selectors
from typing import Any

__all__ = ["Poller", "set_timer_slack_ns"]


class Poller:
    """What the loop needs of a selector (register, unregister, modify, select), on
    ``select.select`` with the fd lists kept between calls: ``select(2)`` takes its timeout in
    microseconds (poll and epoll in whole milliseconds), and the lists are rebuilt only when a
    socket comes, goes or changes its interest. ``select`` returns ``(data, mask)`` pairs."""

    def __init__(self) -> None:
        self._keys: dict[int, tuple[Any, int, Any]] = {}    # fd -> (file object, events, data)
        self._r: list[int] = []
        self._w: list[int] = []
        self._dirty = False

    def register(self, fileobj: Any, events: int, data: Any) -> None:
        self._keys[fileobj.fileno()] = (fileobj, events, data)
        self._dirty = True

    def modify(self, fileobj: Any, events: int, data: Any) -> None:
        self.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> None:
        fd = fileobj.fileno()
        if fd < 0:                             # closed already: find it by its object
            fd = next((k for k, v in self._keys.items() if v[0] is fileobj), -1)
        self._keys.pop(fd, None)
        self._dirty = True

    def select(self, timeout: float) -> list[tuple[Any, int]]:
        if self._dirty:
            self._r = [fd for fd, (_f, ev, _d) in self._keys.items() if ev & selectors.EVENT_READ]
            self._w = [fd for fd, (_f, ev, _d) in self._keys.items() if ev & selectors.EVENT_WRITE]
            self._dirty = False
        r, w, _ = select.select(self._r, self._w, (), timeout)
        keys = self._keys
        if not w:
            return [(keys[fd][2], selectors.EVENT_READ) for fd in r if fd in keys]
        out: dict[int, int] = {}
        for fd in r:
            out[fd] = selectors.EVENT_READ
        for fd in w:
            out[fd] = out.get(fd, 0) | selectors.EVENT_WRITE
        return [(keys[fd][2], m) for fd, m in out.items() if fd in keys]

    def close(self) -> None:
        self._keys.clear()


def set_timer_slack_ns(ns: int) -> None:
    """prctl(PR_SET_TIMERSLACK) for the calling thread (Linux; elsewhere nothing)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, ctypes.c_ulong(ns), 0, 0, 0)   # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass
