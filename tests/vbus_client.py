"""A python-can ``socketcand`` client in its own process, driven by tests/test_vbus.py.

    python tests/vbus_client.py PORT CHANNEL

Opens ``can.Bus(interface="socketcand", host="127.0.0.1", port=PORT, channel=CHANNEL)``
(the stock client, unchanged) and prints one JSON line ``{"ready": true, "sockname":
[host, port]}``, or ``{"error": ...}`` and exit code 3 if the handshake fails. A
thread receives all the time and keeps every frame. Commands arrive on stdin, one
JSON object a line; each is answered with one JSON line on stdout:

* ``{"op": "send", "frames": [[id, ext, hex], ...]}`` -> ``{"sent": n}`` (and
  ``"error"`` if a send failed)
* ``{"op": "stream_start", "id": I, "rate": R}``: a thread sends frames with id I
  and a 4-byte big-endian sequence number 0, 1, ... (R frames/s, 0 = flat out)
  -> ``{"started": true}``; ``{"op": "stream_stop"}`` -> ``{"sent": n}``
* ``{"op": "wait", "count": N, "timeout": T, "summary": bool}``: until N frames are
  in -> ``{"frames": [[id, ext, hex], ...], "closed": bool}``, or with summary
  ``{"count": n, "seq": {id: {"n", "first", "last", "gaps", "backwards"}}}``
* ``{"op": "exit"}`` (or EOF on stdin): shut the bus down and exit 0.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import can

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
from devices.bus import python_can_socketcand_socket
from simulated_bus.vbus import quiet_socketcand_logger

quiet_socketcand_logger()


def out(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def main() -> int:
    port, channel = int(sys.argv[1]), sys.argv[2]
    try:
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel=channel)
    except (can.CanError, OSError) as exc:
        out({"error": f"{type(exc).__name__}: {exc}"})
        return 3
    sock = python_can_socketcand_socket(bus)
    out({"ready": True, "sockname": list(sock.getsockname()) if sock else None})

    frames: list[tuple[int, bool, str]] = []
    cond = threading.Condition()
    state = {"closed": False, "error": None}
    stop = threading.Event()

    def receiver() -> None:
        while not stop.is_set():
            try:
                m = bus.recv(0.2)
            except (can.CanError, OSError, ValueError) as exc:
                state["error"] = str(exc)
                break
            if m is None:
                continue
            with cond:
                frames.append((m.arbitration_id, m.is_extended_id, bytes(m.data).hex()))
                cond.notify_all()
        with cond:
            state["closed"] = True
            cond.notify_all()

    rx = threading.Thread(target=receiver, daemon=True)
    rx.start()

    stream = {"thread": None, "stop": threading.Event(), "sent": 0}

    def streamer(can_id: int, rate: float) -> None:
        t0 = time.monotonic()
        i = 0
        ev = stream["stop"]
        while not ev.is_set():
            if rate > 0:
                due = int((time.monotonic() - t0) * rate) + 1
                if i >= due:
                    time.sleep(0.0005)
                    continue
                burst = due - i
            else:
                burst = 256
            for _ in range(burst):
                bus.send(can.Message(arbitration_id=can_id, is_extended_id=can_id > 0x7FF,
                                     data=i.to_bytes(4, "big")))
                i += 1
            stream["sent"] = i

    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        cmd = json.loads(line)
        op = cmd["op"]
        if op == "send":
            n = 0
            try:
                for can_id, ext, hexdata in cmd["frames"]:
                    bus.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=bytes.fromhex(hexdata)))
                    n += 1
            except (can.CanError, OSError) as exc:
                out({"sent": n, "error": f"{type(exc).__name__}: {exc}"})
                continue
            out({"sent": n})
        elif op == "stream_start":
            stream["stop"].clear()
            t = threading.Thread(target=streamer, args=(cmd["id"], float(cmd.get("rate", 0))), daemon=True)
            stream["thread"] = t
            t.start()
            out({"started": True})
        elif op == "stream_stop":
            stream["stop"].set()
            if stream["thread"] is not None:
                stream["thread"].join(10.0)
            out({"sent": stream["sent"]})
        elif op == "wait":
            deadline = time.monotonic() + float(cmd.get("timeout", 10.0))
            with cond:
                while len(frames) < cmd["count"] and not state["closed"]:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    cond.wait(left)
                got = list(frames)
            if cmd.get("summary"):
                seq: dict[str, dict] = {}
                for can_id, _ext, hexdata in got:
                    s = int(hexdata[:8], 16)
                    d = seq.setdefault(str(can_id), {"n": 0, "first": s, "last": s - 1, "gaps": 0, "backwards": 0})
                    if s > d["last"] + 1:
                        d["gaps"] += s - d["last"] - 1
                    elif s <= d["last"]:
                        d["backwards"] += 1
                    d["n"] += 1
                    d["last"] = s
                out({"count": len(got), "seq": seq, "closed": state["closed"], "error": state["error"]})
            else:
                out({"frames": got, "closed": state["closed"], "error": state["error"]})
        elif op == "exit":
            break
        else:
            out({"error": f"unknown op {op!r}"})
    stream["stop"].set()
    stop.set()
    rx.join(2.0)
    bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
