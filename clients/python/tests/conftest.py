"""Fixtures: real Rust teachers (target/release/teacher) and Python teachers on 127.0.0.1:0."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
BIN = Path(os.environ.get("ADVICE_BIN", ROOT / "target" / "release"))
SRC = Path(__file__).resolve().parents[1] / "src"


def binary(name: str) -> str:
    path = BIN / name
    if not path.exists():
        raise RuntimeError(f"{path} is missing: cargo build --release first (or set ADVICE_BIN)")
    return str(path)


class Proc:
    """A server process that prints `listening on ADDR` on stdout once it serves."""

    def __init__(self, argv, env=None, timeout=30.0):
        self.argv = argv
        self.p = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        self.stderr_lines = []
        threading.Thread(target=self._drain_stderr, daemon=True).start()
        self.addr = None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = self.p.stdout.readline()
            if not line:
                break
            if line.startswith("listening on "):
                self.addr = line.split()[2]
                break
        if self.addr is None:
            self.p.kill()
            raise RuntimeError(f"{argv[0]} did not start: {''.join(self.stderr_lines)[-2000:]}")
        # Keep reading stdout so that the process never blocks on a full pipe.
        threading.Thread(target=self._drain_stdout, daemon=True).start()

    def _drain_stdout(self):
        for _ in self.p.stdout:
            pass

    def _drain_stderr(self):
        for line in self.p.stderr:
            self.stderr_lines.append(line)

    @property
    def port(self) -> int:
        return int(self.addr.rsplit(":", 1)[1])

    def url(self) -> str:
        return f"http://{self.addr}"

    def terminate(self, timeout=20.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        try:
            return self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            return self.p.wait()

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()


@pytest.fixture
def procs():
    """Start servers with procs(argv); all of them are stopped at the end of the test."""
    started = []

    def start(argv, **kw):
        p = Proc(argv, **kw)
        started.append(p)
        return p

    yield start
    for p in started:
        p.kill()


@pytest.fixture
def rust_teacher(procs, tmp_path):
    """rust_teacher(domain, *flags) -> a running `teacher serve` on 127.0.0.1:0."""
    n = [0]

    def start(domain="combination-lock:n=10", *flags):
        n[0] += 1
        return procs(
            [
                binary("teacher"), "serve", "--domain", domain, "--listen", "127.0.0.1:0",
                "--ledger", str(tmp_path / f"rust-{n[0]}.redb"), *flags,
            ]
        )

    return start


@pytest.fixture
def python_teacher(procs, tmp_path):
    """python_teacher(mdp_json, fingerprint, budget) -> a running advice_client.teacher."""
    n = [0]

    def start(mdp, fingerprint, budget, ledger=None):
        n[0] += 1
        env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        return procs(
            [
                sys.executable, "-m", "advice_client.teacher", "--mdp", str(mdp),
                "--fingerprint", fingerprint, "--budget", str(budget),
                "--ledger", str(ledger or tmp_path / f"py-{n[0]}.json"), "--listen", "127.0.0.1:0",
            ],
            env=env,
        )

    return start
