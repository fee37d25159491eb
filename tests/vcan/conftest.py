"""The vcan tier: tests that need kernel SocketCAN (``vcan0``) and can-utils.

Every test under tests/vcan/ is marked ``vcan`` and skipped, with the reason, where
the kernel has no ``vcan0`` (this development machine: no CONFIG_CAN) or can-utils
is missing. CI runs them in a QEMU guest with real SocketCAN: ``.ci/vcan-tier``
(``../shared/vcan-vm/run --setup -- env TMPDIR=/dev/shm python -m pytest -m vcan tests/vcan``:
pytest's capture files must not be on the host's /tmp, which the guest shares over 9p and
where truncating an unlinked file fails).

The guest is emulated in software, 20-30x slower than the host: the gateway runs at
20 Hz there and the thresholds are generous (tests/vcan/vcan_support.py).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from vcan_support import RMEM_BYTES, vcan_skip_reason

_HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(session, config, items):
    reason = vcan_skip_reason()
    for item in items:
        if _HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.vcan)
            if reason is not None:
                item.add_marker(pytest.mark.skip(reason=reason))


def pytest_report_header(config):
    reason = vcan_skip_reason()
    return "vcan tier: " + ("runs (kernel vcan0, can-utils)" if reason is None else f"skipped ({reason})")


@pytest.fixture(scope="session", autouse=True)
def _guest_receive_buffers():
    """In the throw-away guest only: socket receive buffers large enough that a slow
    Python receiver loses nothing (the guest's README: 212992 bytes loses frames)."""
    path = Path("/proc/sys/net/core/rmem_default")
    if os.environ.get("VCANVM_GUEST") == "1" and vcan_skip_reason() is None:
        try:
            if int(path.read_text()) < RMEM_BYTES:
                path.write_text(str(RMEM_BYTES))
        except OSError:
            pass
    yield
