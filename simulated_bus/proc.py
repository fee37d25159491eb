"""Child processes for tests, benches and ``hil demo``: start, wait until ready, stop by pid.

``run_process(cmd, ready)`` starts ``cmd`` with this project on PYTHONPATH, drains
its output in a thread (so a full pipe never blocks it), waits until a line
matches the ``ready`` regular expression, and on exit stops it by its pid:
SIGTERM, then SIGKILL after ``stop_timeout``. Nothing is left running.
:func:`local_ports` reads from Linux /proc which local ports a child's TCP connections use
(which client of the virtual bus a process is).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator, Sequence

__all__ = ["ChildProcess", "local_ports", "python_cmd", "run_process"]

KILL_WAIT_S = 30.0
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def python_cmd(*args: str) -> list[str]:
    """``python -u -m ...`` with this interpreter."""
    return [sys.executable, "-u", *args]


class ChildProcess:
    def __init__(self, proc: subprocess.Popen, lines: list[str]) -> None:
        self.proc = proc
        self.lines = lines
        self.match: re.Match | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 5.0, sig: int = signal.SIGTERM) -> int | None:
        """Signal (SIGTERM by default), wait up to ``timeout``, then SIGKILL. Returns the exit code.

        After SIGKILL the wait is at least ``KILL_WAIT_S``: the kernel always ends the process, but
        on a saturated machine reaping it can take longer than a polite stop was given."""
        p = self.proc
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(sig)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                p.wait(max(timeout, KILL_WAIT_S))
        return p.returncode


@contextlib.contextmanager
def run_process(cmd: Sequence[str], ready: str, start_timeout: float = 20.0,
                stop_timeout: float = 5.0) -> Iterator[ChildProcess]:
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=env, text=True, bufsize=1)
    lines: list[str] = []
    child = ChildProcess(proc, lines)
    pattern = re.compile(ready)
    is_ready = threading.Event()

    def drain() -> None:
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if child.match is None:
                m = pattern.search(line)
                if m:
                    child.match = m
                    is_ready.set()
        is_ready.set()

    reader = threading.Thread(target=drain, name=f"child-{proc.pid}", daemon=True)
    reader.start()
    try:
        is_ready.wait(start_timeout)
        if child.match is None:
            raise RuntimeError(f"{' '.join(cmd[:4])}... not ready within {start_timeout} s "
                               f"(exit {proc.poll()}): {' | '.join(lines[-10:])}")
        yield child
    finally:
        child.stop(stop_timeout)
        reader.join(10.0)                  # the last lines (an exit summary): returns at EOF, bounded for a grandchild
        with contextlib.suppress(Exception):
            proc.stdout.close()


def local_ports(pid: int, remote_port: int) -> list[int]:
    """Local TCP ports of process ``pid``'s connections to 127.0.0.1:``remote_port`` (Linux /proc)."""
    inodes = set()
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
    out = []
    with contextlib.suppress(OSError), open("/proc/net/tcp", encoding="ascii") as f:
        next(f)
        for line in f:
            cols = line.split()
            local, remote, inode = cols[1], cols[2], cols[9]
            if inode in inodes and int(remote.split(":")[1], 16) == remote_port:
                out.append(int(local.split(":")[1], 16))
    return out
