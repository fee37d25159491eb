"""The virtual bus's transmit mailboxes: arming, disarming and firing the frames a client armed for a trigger.

A raw client's ``< arm ... >`` puts frames in its channel's mailbox for a trigger id and a
window of stamps; at the trigger's end on the wire (:mod:`simulated_bus.vbus_wire`) the frames
armed for that instant go on the wire with no round trip to the client, and a frame armed
after its trigger already ended is sent at once, late. Called by
:mod:`simulated_bus.vbus_server` with wire time on.
"""

from __future__ import annotations

from simulated_bus.vbus_fanout import ST_CLOSING, Channel, Client
from simulated_bus.vbus_faults import FaultRelease
from simulated_bus.vbus_wire import offer

__all__ = ["MAILBOX_MAX", "arm", "disarm", "fire", "send_late"]

MAILBOX_MAX = 256              # frames one trigger's mailbox holds on a channel (the oldest expire first)


def arm(ch: Channel, c: Client, r: tuple, t_arr: float, release: FaultRelease) -> None:
    """An armed frame (``r``: the parsed ``< arm ... >``, arrived at monotonic ``t_arr``) into its
    trigger's mailbox on ``ch``, or on the wire now if its trigger has already passed."""
    last = ch.last_trigger.setdefault(r[0], [None, set(), set()])
    if last[0] is not None and r[1] <= last[0] <= r[2] and c not in last[1]:
        send_late(ch, c, r, t_arr, last, release)   # its trigger has passed: sent now
        return
    box = ch.mailboxes.setdefault(r[0], [])
    box.append((c, *r[1:]))
    if len(box) > MAILBOX_MAX:
        ch.expired += 1
        del box[0]


def disarm(ch: Channel, c: Client, trigger: bytes) -> None:
    """``< disarm trigger >``: what ``c`` armed for ``trigger`` on ``ch`` is dropped."""
    try:
        box = ch.mailboxes.get(b"%03X" % int(trigger, 16))
    except ValueError:
        c.malformed += 1
        box = None
    if box:
        box[:] = [e for e in box if e[0] is not c]


def send_late(ch: Channel, c: Client, r: tuple, t_arr: float, last: list, release: FaultRelease) -> None:
    """A mailbox frame armed after the end of the trigger its window holds (the client was
    late): it goes on the wire now, as a device's late answer (:mod:`simulated_bus.vbus_wire`)."""
    _trig, _nb, _na, fid, key, _n, hexb = r
    if release.faults.active:
        hexb = release.filter(ch, c, fid, hexb, t_arr)
    if hexb is not None:
        offer(ch.wire, t_arr, key, c, fid, hexb, len(hexb) // 2, 0)
    ch.armed += 1
    ch.late += 1
    last[2].add(c)


def fire(ch: Channel, t_end: float, item: tuple, wall_off: float, release: FaultRelease) -> None:
    """A frame's last bit on ``ch``'s wire at monotonic ``t_end``: the mailboxes it
    triggers send what is armed for this instant (:mod:`simulated_bus.vbus_wire`)."""
    src, idb, _hexb, _n, ext = item
    last = ch.last_trigger.get(idb) if not ext else None
    if last is None:
        return
    t_stamp = t_end + wall_off
    last[0], last[1], last[2] = t_stamp, set(), set()
    box = ch.mailboxes.get(idb)
    if not box:
        return
    keep, who = [], []
    for e in box:
        c, nb, na, fid, key, _n, hexb = e
        if c.state == ST_CLOSING:
            continue
        if na < t_stamp:
            ch.expired += 1
            continue
        if nb > t_stamp:
            keep.append(e)
            continue
        if release.faults.active:
            hexb = release.filter(ch, c, fid, hexb, t_end)
        if hexb is not None:
            offer(ch.wire, t_end, key, c, fid, hexb, len(hexb) // 2, 0)
        ch.armed += 1
        if c is not src and c not in who:
            who.append(c)
    if keep:
        ch.mailboxes[idb] = keep
    else:
        del ch.mailboxes[idb]
    last[1].update(who)
    if who:
        ch.fired[id(item)] = who
