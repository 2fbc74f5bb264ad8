"""Fixtures: the real tern-plant and tern-autopilot binaries on loopback, and a pymavlink
ground station. Daemons bind port 0 and report their ports on a ready line; nothing
waits on sleeps."""

import os
import queue
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("TERN_BIN_DIR", ROOT / "target" / "release"))
SCENARIO = ROOT / "sitl" / "scenarios" / "paper-1.toml"


class Daemon:
    """A child process whose first stdout line is `NAME ready KEY=ADDR ...`."""

    def __init__(self, args):
        # stderr is inherited (pytest shows it on failure); stdout is drained by a thread,
        # so a chatty daemon can never block on a full pipe.
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
        lines = queue.Queue()
        threading.Thread(target=self._pump, args=(lines,), daemon=True).start()
        try:
            self.ready = lines.get(timeout=20)
        except queue.Empty:
            self.stop()
            raise RuntimeError(f"{args[0]} did not report ready")
        if " ready " not in self.ready:
            self.stop()
            raise RuntimeError(f"{args[0]}: {self.ready!r}")
        self.fields = dict(
            w.split("=", 1) for w in self.ready.split() if "=" in w
        )

    def _pump(self, lines):
        for line in self.proc.stdout:
            lines.put(line.strip())

    def addr(self, key):
        host, port = self.fields[key].rsplit(":", 1)
        return host, int(port)

    def alive(self):
        return self.proc.poll() is None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


def quiet_scenario(tmp_dir):
    """paper-1 with a tenth of its internal and external noise variances: for tests of what
    the vehicle does, not of how well it estimates."""
    text = SCENARIO.read_text()
    text = text.replace("variance = 0.01\n", "variance = 0.001\n", 1)
    text = text.replace("variance = 0.02\n", "variance = 0.002\n", 1)
    assert "0.001" in text and "0.002" in text
    path = tmp_dir / "quiet.toml"
    path.write_text(text)
    return path


def free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def vehicle():
    """A real-time SITL: plant + autopilot, and a pymavlink GCS listening on port 0."""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    gcs_port = gcs.port.getsockname()[1]
    ap = Daemon([
        str(BIN / "tern-autopilot"), "--scenario", str(SCENARIO), "--mode", "realtime",
        "--plant", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0",
        "--gcs-peer", f"udpout:127.0.0.1:{gcs_port}",
    ])
    host, port = ap.addr("plant")
    plant = Daemon([
        str(BIN / "tern-plant"), "--scenario", str(SCENARIO), "--mode", "realtime", "--forever",
        "--autopilot", f"udpout:{host}:{port}", "--bind", "udpin:127.0.0.1:0",
    ])
    try:
        yield {"gcs": gcs, "autopilot": ap, "plant": plant}
    finally:
        plant.stop()
        ap.stop()
        gcs.close()
