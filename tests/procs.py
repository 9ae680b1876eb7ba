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
import zenoh

from lumenpose.transport.session import make_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout_s: float = 20.0) -> None:
    """Wait until a spawned process listens (its imports take a second or two)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    pytest.fail(f"nothing listens on port {port} after {timeout_s} s")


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
        f = ["--no-multicast", "--prefix", self.prefix]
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
        return zenoh.open(make_config("peer", connect=[self.hub], multicast=False))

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
