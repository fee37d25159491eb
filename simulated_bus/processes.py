"""The system's five processes on loopback as the commands a user types, each with the line
that says it is ready: the one definition ``hil demo`` and the test harness
(:mod:`simulated_bus.system`) start them from.

    router    hil router   --zenoh-port ZP --rig-name R
    bus       hil bus      --port BP                                 (the virtual CAN bus)
    rig       hil rig      --rig F --platform --epoch E --tracker    (simulated CANopen devices)
    platform  hil platform --epoch E                                 (MRU samples on Zenoh)
    (bridge)  hil mru-bridge --format F --udp H:P    (with platform --format F --udp H:P: a real MRU's stream)
    gateway   hil run      --rig F --json --start-mode M             (the product)

Every process but the bus gets the router's port and the rig name; the rig, the platform and
the gateway read the same ``--config``. The simulated devices (router, bus, rig, platform) run
at ``--rt-priority`` :data:`hil.core.rt.SIM_PRIORITY`, as separate hardware would; the gateway
at its own (``loop.rt_priority``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from hil.core.rt import SIM_PRIORITY
from simulated_bus.proc import ChildProcess, python_cmd, run_process

__all__ = ["PROCESS_ORDER", "Launch", "Loopback"]

#: the order they start in (each needs the ones before it); stopped in reverse
PROCESS_ORDER = ("router", "bus", "rig", "platform", "gateway")


@dataclass(frozen=True)
class Launch:
    """One process to start: its command, the regular expression of the line it prints once it
    is up, and how long SIGTERM may take before SIGKILL (s)."""

    cmd: list[str]
    ready: str
    stop_timeout_s: float = 5.0

    @contextlib.contextmanager
    def run(self, start_timeout_s: float = 20.0) -> Iterator[ChildProcess]:
        """Start it and wait until it is ready (:func:`simulated_bus.proc.run_process`); stopped by
        its pid on exit."""
        with run_process(self.cmd, self.ready, start_timeout_s, self.stop_timeout_s) as child:
            yield child


@dataclass(frozen=True)
class Loopback:
    """What the processes share: the Zenoh router's port on 127.0.0.1, the rig name, the
    ``--config`` file of the rig, the platform and the gateway."""

    zenoh_port: int
    rig_name: str
    config: str | Path

    def _zenoh(self) -> list[str]:
        return ["--zenoh-port", str(self.zenoh_port), "--rig-name", self.rig_name]

    def _device(self, *args: str, ready: str) -> Launch:
        return Launch(python_cmd("-m", "hil", *args, "--rt-priority", str(SIM_PRIORITY)), ready)

    def router(self) -> Launch:
        return self._device("router", *self._zenoh(), ready=r"hil router:")

    def bus(self, port: int) -> Launch:
        return self._device("bus", "--port", str(port), ready=r"listening on")

    def rig(self, rig_file: str | Path, epoch_s: float) -> Launch:
        return self._device("rig", "--rig", str(rig_file), "--platform", "--epoch", repr(epoch_s), "--tracker",
                            "--config", str(self.config), *self._zenoh(), ready=r"hil rig: \d+ simulated")

    def platform(self, epoch_s: float, *extra: str) -> Launch:
        """``hil platform``, with ``extra`` arguments (``--format F --udp HOST:PORT``: a real MRU's stream)."""
        return self._device("platform", "--epoch", repr(epoch_s), "--config", str(self.config), *extra,
                            *self._zenoh(), ready=r"hil platform: publishing")

    def mru_bridge(self, fmt: str, udp: str) -> Launch:
        """``hil mru-bridge --format F --udp HOST:PORT --json``: the platform's stream in that format
        in, MRU samples on Zenoh out (between ``platform(epoch, "--format", F, "--udp", HOST:PORT)``
        and the gateway); at the devices' priority, as the MRU it stands for."""
        return self._device("mru-bridge", "--format", fmt, "--udp", udp, "--json", "--config", str(self.config),
                            *self._zenoh(), ready=r"hil mru-bridge: reading")

    def gateway(self, rig_file: str | Path, start_mode: str, *extra: str) -> Launch:
        """``hil run --json`` in ``start_mode``, with ``extra`` arguments (``--duration S``,
        ``--record F.blf``)."""
        return Launch(python_cmd("-m", "hil", "run", "--rig", str(rig_file), "--config", str(self.config), "--json",
                                 "--start-mode", start_mode, *extra, *self._zenoh()),
                      r"hil run: \d+ devices up", stop_timeout_s=10.0)
