"""Test-wide settings and shared fixtures.

- hypothesis runs derandomized (the same examples every run);
- ``--reverse`` (or ``HIL_TEST_ORDER=reverse``) runs the collected tests in reversed
  order, to show that no test relies on what an earlier one left; the longest files start
  first either way (LONGEST_FIRST), so that two workers end together;
- ``rig_and_gateway``: the simulated rig and a device set on a python-can `virtual` channel.

Helpers that are not fixtures: tests/helpers.py.
"""

from __future__ import annotations

import os

import can
import pytest
from hypothesis import settings

settings.register_profile("deterministic", derandomize=True, max_examples=200, deadline=None,
                          print_blob=True)
settings.load_profile("deterministic")

_ORDERS = ("forward", "reverse")


def pytest_addoption(parser):
    parser.addoption("--reverse", action="store_true", default=False,
                     help="run the collected tests in reversed order (also: HIL_TEST_ORDER=reverse)")


def _order(config) -> str:
    env = os.environ.get("HIL_TEST_ORDER", "").strip().lower() or "forward"
    if env not in _ORDERS:
        raise pytest.UsageError(f"HIL_TEST_ORDER: {env!r} is not one of {', '.join(_ORDERS)}")
    return "reverse" if config.getoption("--reverse") else env


def pytest_configure(config):
    _order(config)                       # a bad HIL_TEST_ORDER stops the run before collection


def pytest_report_header(config):
    return f"test order: {_order(config)}"


#: the longest files (virtual-time runs of the whole system) go first, one to each worker
#: (pytest-xdist, --dist loadfile): what is left over when they end is short
LONGEST_FIRST = ("test_sim_faults.py", "test_explore.py")


def pytest_collection_modifyitems(session, config, items):
    if _order(config) == "reverse":
        items.reverse()
    items.sort(key=lambda it: it.path.name not in LONGEST_FIRST)      # stable: the order within stays


@pytest.fixture
def rig_and_gateway():
    """(rig config, runner, device set, channel): the simulated rig started, the device set opened."""
    from devices.deviceset import DeviceSet
    from hil.core.params import default_config
    from simulated_bus.rig_runner import RigRunner
    from tests.helpers import new_channel, virtual_rig

    ch = new_channel("e2e")
    rig = virtual_rig(ch)
    runner = RigRunner(rig, default_config(), bus=can.Bus(interface="virtual", channel=ch))
    ds = DeviceSet(rig, bus=can.Bus(interface="virtual", channel=ch))
    buses = [runner._bus, ds._bus]
    try:
        runner.start()
        ds.open()
        yield rig, runner, ds, ch
    finally:
        ds.close()
        runner.stop()
        for b in buses:
            b.shutdown()


@pytest.fixture(scope="module")
def router():
    """A Zenoh router on a free loopback port (no multicast) for one test module; yields the port."""
    import zenoh

    from hil.link import zenoh_link as zl
    port = zl.free_tcp_port()
    s = zenoh.open(zl.make_config("router", port=port))
    try:
        yield port
    finally:
        s.close()
