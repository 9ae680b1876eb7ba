"""Process helpers for the multi-process tests: a unique prefix and loopback endpoint per
test, spawned ``lumenpose`` processes with bounded lifetimes, reaped in ``close()``."""

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid

import pytest

from lumenpose.transport.session import open_session, wait_for_nodes

#: how long a test waits for a condition: generous, since a busy machine starts a process
#: (imports, compiled kernels loaded) in seconds, not the usual fraction of one
DEADLINE_S = 120.0


def wait_until(cond, what: str, timeout_s: float = DEADLINE_S, poll_s: float = 0.05):
    """Poll ``cond()`` until it returns something true (returned), or fail saying ``what``."""
    t_end = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > t_end:
            pytest.fail(f"{what}: not after {timeout_s:g} s")
        time.sleep(poll_s)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout_s: float = DEADLINE_S) -> None:
    """Wait until a spawned process listens (its imports take a second or more)."""

    def listens() -> bool:
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", port)) == 0

    wait_until(listens, f"something listening on port {port}", timeout_s, 0.1)


class Net:
    def __init__(self):
        self.port = free_port()
        self.prefix = "t" + uuid.uuid4().hex[:8]
        self.procs = []

    @property
    def hub(self):
        return f"tcp/127.0.0.1:{self.port}"

    def listening(self):
        wait_port(self.port)

    def flags(self, listen=False):
        f = ["--prefix", self.prefix]
        return f + (["--listen", self.hub] if listen else ["--connect", self.hub])

    def spawn(self, *args):
        # output to files, never to an unread pipe (a full pipe blocks the child)
        err = tempfile.TemporaryFile()
        p = subprocess.Popen(
            [sys.executable, "-m", "lumenpose.transport.cli", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=err,
            start_new_session=True,
        )
        p.err_file = err
        self.procs.append(p)
        return p

    def session(self):
        return open_session(connect=[self.hub])

    def wait_ready(self, session, roles: dict[str, int], timeout_s: float = DEADLINE_S):
        """Until the spawned nodes of ``roles`` (e.g. ``{"fuse": 1}``) have announced that
        they take records (their liveliness tokens)."""
        if not wait_for_nodes(session, self.prefix, roles, timeout_s):
            pytest.fail(f"nodes {roles} not ready after {timeout_s:g} s")

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.fixture
def net():  # noqa: PT004 - re-exported by conftest
    n = Net()
    try:
        yield n
    finally:
        n.close()


def wait_done(p, timeout):
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"process {p.args} did not finish in {timeout} s")
