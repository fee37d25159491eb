"""Helpers of the vcan tier (tests/vcan): the rig on kernel vcan0 at a rate the
QEMU guest carries, the system harness started with the guest's start-up times,
can-utils as processes, and a decoded candump log."""

from __future__ import annotations

import contextlib
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

RATE_HZ = 10.0            # 20 Hz carried on an idle host (issue 11), overran 52 % at a host load of 5-10
CHANNEL = "vcan0"
RMEM_BYTES = 8 * 1024 * 1024
START_TIMEOUT_S = 240.0   # one Python process with numpy/scipy/zenoh starts in 10-60 s in the guest
CAN_UTILS = ("candump", "cansend", "cangen")

#: control overrides for the guest, over hil/data/demo.toml's (System(tolerant=True)):
#: telemetry at most the loop rate, the MRU feed judged over a second (the guest stalls)
GUEST_CONTROL = {"loop": {"telemetry_hz": 10.0, "late_share_fault": 0.9},
                 "mru": {"stale_s": 1.0, "resync_s": 2.0}}


def vcan_skip_reason() -> str | None:
    """Why the vcan tier cannot run here, or None if it can."""
    flags = Path(f"/sys/class/net/{CHANNEL}/flags")
    if not flags.exists():
        return (f"no {CHANNEL}: this kernel has no SocketCAN vcan; .ci/vcan-tier runs this tier in a QEMU "
                "guest that has it")
    try:
        if not int(flags.read_text(), 16) & 0x1:
            return f"{CHANNEL} is down (ip link set {CHANNEL} up)"
    except (OSError, ValueError):
        return f"{CHANNEL}: cannot read its flags"
    missing = [t for t in CAN_UTILS if shutil.which(t) is None]
    if missing:
        return f"can-utils not installed ({', '.join(missing)} not on PATH)"
    return None


#: SDO answer timeout in the guest (s): its rig process answers from a thread that shares the
#: interpreter with the rig model, on an emulated CPU; 2 s (the demo's) was seen to pass
GUEST_SDO_TIMEOUT_S = 10.0
#: a Zenoh query to the guest's rig (fault status) or gateway (a command), s: both answer
#: from a busy interpreter on the emulated CPU
GUEST_QUERY_TIMEOUT_S = 30.0


#: the simulated devices' heartbeat period in the guest (ms; the gateway calls a device silent after
#: three): the rig's heartbeat threads share one interpreter with its model on an emulated CPU, which
#: cannot keep the model's real time, and were seen 600 ms late under a cangen flood
GUEST_DEVICE_HEARTBEAT_MS = 500


def _guest(text: str) -> str:
    import re

    text, n = re.subn(r"(?m)^heartbeat_ms = 100\b", f"heartbeat_ms = {GUEST_DEVICE_HEARTBEAT_MS}", text)
    assert n >= 7, f"rig.toml: {n} device heartbeat_ms = 100 lines, expected one per device"
    # the valves' watchdogs: a guest cycle or heartbeat was seen > 600 ms late (EMCY 0x8130)
    text = re.sub(r"(?m)^setpoint_timeout_ms = \d+", "setpoint_timeout_ms = 2000", text)
    text = re.sub(r"(?m)^consumer_heartbeat_ms = \d+", "consumer_heartbeat_ms = 3000", text)
    text, n = re.subn(r"(?m)^sdo_timeout_s = [0-9.]+", f"sdo_timeout_s = {GUEST_SDO_TIMEOUT_S!r}", text, count=1)
    assert n == 1, "rig.toml: no gateway.sdo_timeout_s"
    return text


def guest_rig_text(rate_hz: float = RATE_HZ) -> str:
    """hil demo's rig file on kernel ``vcan0`` at ``rate_hz``, with the guest's SDO timeout."""
    from simulated_bus.demo_config import demo_rig_text

    return _guest(demo_rig_text(29536, True, "socketcan", CHANNEL, rate_hz))


def rig_edit(rate_hz: float = RATE_HZ):
    """System(rig_edit=...): the (tolerant) rig file on kernel ``vcan0`` at ``rate_hz``."""
    import re

    def edit(text: str) -> str:
        text = text.replace('interface = "socketcand"', 'interface = "socketcan"', 1)
        text, n = re.subn(r"(?ms)^\[bus\.options\][^\[]*", "", text, count=1)
        assert n == 1, "rig.toml: no [bus.options] table to drop"
        text, n = re.subn(r"(?m)^rate_hz = [0-9.]+", f"rate_hz = {rate_hz!r}", text, count=1)
        assert n == 1, "rig.toml: no gateway.rate_hz"
        return _guest(text)

    return edit


def guest_system(*args, **kwargs):
    """A :class:`simulated_bus.system.System` whose simulated devices run at normal
    priority: in the emulated guest the rig cannot keep real time, and at SCHED_FIFO
    (``--rt-priority``, as ``hil demo`` runs it) its catching up would starve every
    other process of the guest's two vCPUs. The gateway keeps its own priority."""
    from simulated_bus.system import System

    class GuestSystem(System):
        query_timeout_s = GUEST_QUERY_TIMEOUT_S

        def _cmd(self, name):
            cmd, ready, stop_timeout = super()._cmd(name)
            if "--rt-priority" in cmd:
                i = cmd.index("--rt-priority")
                cmd = cmd[:i] + cmd[i + 2:]
            return cmd, ready, stop_timeout

    return GuestSystem(*args, **kwargs)


def start_system(s, names=("router", "rig", "platform", "gateway")):
    """Start a System's processes with the guest's start-up times (System.start allows 30 s)."""
    from simulated_bus.operator_client import Operator
    from simulated_bus.system import wait_for

    try:
        for name in names:
            if name == "rig" and s.operator is None:
                s.operator = Operator(s.zenoh_port, s.rig_name)
            s.start_process(name, start_timeout_s=START_TIMEOUT_S)
        if "gateway" in names and not wait_for(lambda: s.operator.last_state(), 60.0):
            raise RuntimeError("the gateway published no state within 60 s: "
                               + " | ".join(s.procs["gateway"].lines[-5:]))
    except BaseException:
        s.close()
        raise
    return s


def ip_link(state: str, channel: str = CHANNEL) -> None:
    subprocess.run(["ip", "link", "set", channel, state], check=True, timeout=30)


@contextlib.contextmanager
def tool(*argv: str, stdout=subprocess.DEVNULL) -> Iterator[subprocess.Popen]:
    """A can-utils process, stopped by its pid (SIGINT, then SIGKILL) on exit."""
    proc = subprocess.Popen(list(argv), stdout=stdout, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10.0)


@contextlib.contextmanager
def candump(path: Path, channel: str = CHANNEL) -> Iterator[subprocess.Popen]:
    """``candump -L`` (log format, kernel timestamps) of ``channel`` into ``path``; large
    receive buffer (-r) so that nothing is lost. Started and ready when entered."""
    with path.open("wb") as f, tool("candump", "-L", "-r", str(RMEM_BYTES), channel, stdout=f) as proc:
        time.sleep(0.5)
        if proc.poll() is not None:
            raise RuntimeError(f"candump exited {proc.returncode}: {proc.stderr.read().decode(errors='replace')}")
        yield proc


@dataclass
class Frame:
    t_s: float
    cob_id: int
    data: bytes


def read_candump_log(path: Path) -> list[Frame]:
    """Frames of a ``candump -L`` file (python-can's reader of that format)."""
    import can

    return [Frame(m.timestamp, m.arbitration_id, bytes(m.data))
            for m in can.LogReader(str(path)) if not m.is_error_frame]


def kernel_drops() -> int:
    """Frames this kernel's receive backlog dropped since boot (all CPUs: the second column
    of /proc/net/softnet_stat). A vcan frame dropped there is lost for every socket, candump
    included, whoever sent it: in the emulated guest a flood can overrun the backlog."""
    with open("/proc/net/softnet_stat", encoding="ascii") as f:
        return sum(int(line.split()[1], 16) for line in f if line.strip())


def per_sync_counts(frames: list[Frame], sync_cob: int, ids: set[int], t0: float, t1: float) -> list[dict[int, int]]:
    """For each interval between two SYNCs inside [t0, t1]: how many frames of each id in ``ids``."""
    syncs = [f.t_s for f in frames if f.cob_id == sync_cob and t0 <= f.t_s <= t1]
    out = []
    j = 0
    rest = [f for f in frames if f.cob_id in ids]
    for a, b in zip(syncs, syncs[1:]):
        counts = dict.fromkeys(ids, 0)
        while j < len(rest) and rest[j].t_s < a:
            j += 1
        k = j
        while k < len(rest) and rest[k].t_s < b:
            counts[rest[k].cob_id] += 1
            k += 1
        out.append(counts)
    return out
