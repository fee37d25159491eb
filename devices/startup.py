"""The NMT and SDO steps of the device set's start-up: each device configured over SDO with
canopen's client (answers awaited on the device set's clock), the master heartbeat until the
control cycle takes it over, and the wait for every device to report OPERATIONAL.

:meth:`devices.deviceset.DeviceSet.start_up` runs these steps in order, with the NMT commands
between them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import can
import canopen

from devices.cia301 import HB_OPERATIONAL
from devices.config import Device, GatewayConfig
from devices.node import DeviceDriver, DeviceError
from devices.profiles import eds_path
from hil.core.clock import Clock

__all__ = ["ClockedSdoClient", "MasterHeartbeat", "configure_devices", "wait_operational"]


class ClockedSdoClient(canopen.sdo.SdoClient):
    """canopen's SDO client waiting for its answer on a simulated clock: the answer is an
    event of the same thread, so the wait runs virtual time until it is there (or the
    client's ``RESPONSE_TIMEOUT`` of virtual time has passed) instead of blocking."""

    def __init__(self, rx_cobid: int, tx_cobid: int, od, clock: Clock) -> None:
        super().__init__(rx_cobid, tx_cobid, od)
        self._clock = clock

    def read_response(self):
        self._clock.wait_until(lambda: not self.responses.empty(), self.RESPONSE_TIMEOUT)
        return super().read_response()      # an answer is there, or this raises at once


def configure_devices(network: canopen.Network, drivers: Sequence[DeviceDriver], gateway: GatewayConfig,
                      clock: Clock) -> None:
    """Add each device to ``network`` as a canopen ``RemoteNode`` over its profile's EDS and
    let its driver write its start-up SDOs (identity checked), one answer at a time within
    ``gateway.sdo_timeout_s``, no retry. Raises what the driver raises (DeviceError naming it)."""
    for drv in drivers:
        node = canopen.RemoteNode(drv.dev.node_id, eds_path(drv.dev.profile))
        if clock.simulated:                  # its answer comes as an event: wait in virtual time
            node.sdo = node.sdo_channels[0] = ClockedSdoClient(node.sdo.rx_cobid, node.sdo.tx_cobid,
                                                               node.object_dictionary, clock)
        node.sdo.RESPONSE_TIMEOUT = gateway.sdo_timeout_s
        node.sdo.MAX_RETRIES = 1
        network.add_node(node)
        drv.configure(node.sdo, gateway.node_id)


def wait_operational(devices: Sequence[Device], hb_state: Mapping[int, int], gateway: GatewayConfig,
                     clock: Clock) -> None:
    """Wait until every device's last heartbeat (``hb_state``, node id -> state, updated by
    the receive path) says OPERATIONAL: three heartbeat periods, and never less than the
    answer time the rig file allows a device (``gateway.sdo_timeout_s``: a rig file for a
    loaded machine raises both together). Raises DeviceError naming those still waiting."""
    hb_s = 3.0 * max(d.heartbeat_ms for d in devices) / 1000.0
    deadline = clock.monotonic() + max(hb_s, gateway.sdo_timeout_s, 0.5)
    while True:
        waiting = [d.name for d in devices if hb_state.get(d.node_id) != HB_OPERATIONAL]
        if not waiting:
            break
        if clock.monotonic() > deadline:
            raise DeviceError(f"devices.{waiting[0]}: no OPERATIONAL heartbeat after NMT start "
                              f"({', '.join(waiting)} still waiting)")
        clock.sleep(0.005)


class MasterHeartbeat:
    """The master heartbeat during start-up, on a timer of the device set's clock (through
    ``send``, the device set's, so recorded like every frame sent); the control cycle
    takes it over (:meth:`devices.deviceset.DeviceSet.receive_inline`). A failed send ends
    it: the devices then see the master go silent, which is the truth."""

    def __init__(self, send: Callable[[int, bytes], None], clock: Clock, cob_id: int, period_s: float) -> None:
        def beat() -> bool:
            try:
                send(cob_id, bytes((HB_OPERATIONAL,)))
            except (can.CanError, OSError):
                return False
            return True

        self._timer = clock.call_every(period_s, beat, "master-heartbeat")

    def stop(self) -> None:
        self._timer.cancel()
