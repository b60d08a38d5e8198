"""Starting and stopping fmguard processes as subprocesses (the demo and the end-to-end tests).

:class:`Proc` runs ``python -m fmguard.cli <command> ...`` in its own process group with its
output in a log file; :meth:`Proc.stop` sends SIGTERM and waits, and only if the process does not
exit in time sends SIGKILL (recorded in :attr:`Proc.killed`, so a hang is visible, never hidden).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """One fmguard subcommand as a subprocess."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict | None = None):
        self.name = name
        self.argv = [sys.executable, "-m", "fmguard.cli", *argv]
        self.log_path = Path(log_dir) / f"{name}.log"
        self.killed = False
        penv = dict(os.environ)
        penv["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(REPO), penv.get("PYTHONPATH", "")) if p
        )
        penv.setdefault("FMGUARD_LOG", "INFO")
        penv.update(env or {})
        self._log = open(self.log_path, "wb")
        self.popen = subprocess.Popen(
            self.argv, cwd=REPO, env=penv, stdout=self._log, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def send(self, sig: int) -> None:
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, sig)

    def wait(self, timeout: float) -> int | None:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout: float = 15.0, sig: int = signal.SIGTERM) -> int:
        """SIGTERM (or ``sig``), wait ``timeout``; SIGKILL only if it did not exit."""
        if self.popen.poll() is None:
            self.send(sig)
            if self.wait(timeout) is None:
                self.killed = True
                self.send(signal.SIGKILL)
                self.popen.wait(10)
        self._log.close()
        return self.popen.returncode

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")


def wait_http(url: str, proc: Proc, timeout: float = 60.0) -> None:
    """Wait until ``url/healthz`` answers 200 (raises with the log if the process died)."""
    import httpx

    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.name} exited with {proc.poll()}:\n{proc.log()[-3000:]}")
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"{proc.name} not ready after {timeout}s:\n{proc.log()[-3000:]}")
        time.sleep(0.1)


def wait_until(cond, timeout: float = 10.0, interval: float = 0.02, what: str = ""):
    """Poll ``cond`` until truthy; returns its value or raises ``TimeoutError``."""
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout}s waiting for {what or cond}")
        time.sleep(interval)


class JsonCollector:
    """A subscriber keeping every sample's decoded JSON and its key (``items``, ``keys``;
    the callback appends under a lock)."""

    def __init__(self, session, key_expr: str) -> None:
        import json
        import threading

        self._json = json
        self._lock = threading.Lock()
        self.items: list[dict] = []
        self.keys: list[str] = []
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        d = self._json.loads(sample.payload.to_bytes())
        with self._lock:
            self.items.append(d)
            self.keys.append(str(sample.key_expr))

    def __len__(self) -> int:
        return len(self.items)

    def snapshot(self) -> list[dict]:
        with self._lock:
            return list(self.items)

    def close(self) -> None:
        self.sub.undeclare()
