"""MCAP recordings of the telemetry: what ``hil record --format mcap`` and ``hil demo
--out`` write, and what ``hil report`` reads besides JSON lines.

One MCAP channel per Zenoh key (topic = the key, e.g. ``hil/demo/state``), message
encoding ``json``, schema encoding ``jsonschema`` with the schemas of
:mod:`hil.link.telemetry_schemas` (the same channels and schemas the Foxglove bridge
serves), so Foxglove Studio and PlotJuggler open the file and plot any field.
Each message is the sample's JSON object as received; ``log_time`` is the
receive time (ns since the UNIX epoch, as ``rx_s`` in the JSON lines), and
``publish_time`` the sample's own ``t_s`` (ns) when it has one. Files are
chunked and zstd-compressed (the ``mcap`` package: PyPI ``mcap``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from hil.core.values import is_number
from hil.link.telemetry_schemas import CHANNEL_KINDS, SCHEMA_NAMES, SCHEMAS

__all__ = ["McapSink", "is_mcap", "load_mcap"]

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
PROFILE = ""              # no ROS profile: plain JSON channels
LIBRARY = "heave-hil"


def _ns(t_s: float) -> int:
    return int(round(float(t_s) * 1e9))


class McapSink:
    """Append telemetry samples to an MCAP file: ``write(key, rx_s, data)``, then ``close()``.

    Channels are registered on their first sample (schema by the key's last chunk:
    state, mru, health, tracker; any other key gets a channel without a schema).
    Not thread-safe: one writer thread (hil.tools.recording.Recorder's) calls it.
    """

    def __init__(self, path: str | Path) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.count = 0
        self._closed = False

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        kind = key.rsplit("/", 1)[-1]
        sid = 0
        if kind in SCHEMAS:
            sid = self._schemas.get(kind, 0)
            if not sid:
                sid = self._writer.register_schema(SCHEMA_NAMES[kind], "jsonschema",
                                                   json.dumps(SCHEMAS[kind]).encode("utf-8"))
                self._schemas[kind] = sid
        cid = self._writer.register_channel(key, "json", sid)
        self._channels[key] = cid
        return cid

    def write(self, key: str, rx_s: float, data: dict[str, Any]) -> None:
        """One sample received at ``rx_s`` (UNIX s) on Zenoh key ``key``."""
        cid = self._channel(key)
        t = data.get("t_s") if isinstance(data, dict) else None
        pub = _ns(t) if is_number(t) else _ns(rx_s)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._writer.add_message(cid, log_time=_ns(rx_s), data=json.dumps(data).encode("utf-8"),
                                 publish_time=pub, sequence=seq & 0xFFFFFFFF)
        self.count += 1

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._fh.close()


def is_mcap(path: str | Path) -> bool:
    """True if the file starts with the MCAP magic (whatever its name)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def load_mcap(path: str | Path) -> dict[str, list[tuple[float, dict]]]:
    """The recording in an MCAP file as :func:`hil.tools.recording.load_recording` gives it:
    ``{key suffix: [(rx_s, data), ...]}`` in file order. Messages whose channel is not
    JSON, or whose data is not a JSON object, are skipped (counted in the log).
    Raises ValueError naming the file if it is not a readable MCAP file."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    out: dict[str, list[tuple[float, dict]]] = {k: [] for k in CHANNEL_KINDS}
    skipped = 0
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.message_encoding != "json":
                    skipped += 1
                    continue
                try:
                    data = json.loads(message.data)
                except ValueError:
                    skipped += 1
                    continue
                if not isinstance(data, dict):
                    skipped += 1
                    continue
                out.setdefault(channel.topic.rsplit("/", 1)[-1], []).append((message.log_time / 1e9, data))
    except (McapError, EOFError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
    if skipped:
        log.warning("%s: %d messages skipped (not JSON objects)", path, skipped)
    return out
