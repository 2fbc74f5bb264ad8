"""Real-time SITL through an impairing UDP proxy of our own between plant and autopilot:
loss, 0-50 ms delay (hence reordering) and duplication, both directions. Attitude tracking
stays bounded, and the vehicle keeps its mode (no flapping). And the same proxy on the
ground link: no stale setpoint is ever applied.

The operator's side of it: a link with 50 ms of jitter cannot carry the default 100 rad/s
rate loop (its phase margin is gone at ~10 ms), so the flight first lowers the LQR weights
to a ~10 rad/s loop through the parameter protocol, as one would tune any autopilot for
the link it has, and gives the sensor timeout room for three lost samples in a row."""

import heapq
import json
import math
import os
import random
import socket
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from conftest import BIN, SCENARIO, Daemon  # noqa: E402
from mavhelpers import COMP, SYS, arm, quat, recv, wait_heartbeat  # noqa: E402


class Proxy:
    """Forwards datagrams between one plant and one autopilot, impaired."""

    def __init__(self, upstream, loss, max_delay_s, dup, seed):
        self.rng = random.Random(seed)
        self.loss, self.max_delay, self.dup = loss, max_delay_s, dup
        self.upstream = upstream
        self.plant_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.plant_side.bind(("127.0.0.1", 0))
        self.ap_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ap_side.bind(("127.0.0.1", 0))
        self.plant_addr = None
        self.queue, self.lock, self.stop = [], threading.Lock(), threading.Event()
        self.seq = 0
        for target in (self._pump_plant, self._pump_ap, self._sender):
            threading.Thread(target=target, daemon=True).start()

    def addr(self):
        return self.plant_side.getsockname()

    def _schedule(self, sock, data, to):
        if self.rng.random() < self.loss:
            return
        copies = 2 if self.rng.random() < self.dup else 1
        with self.lock:
            for _ in range(copies):
                self.seq += 1
                due = time.monotonic() + self.rng.uniform(0, self.max_delay)
                heapq.heappush(self.queue, (due, self.seq, sock, data, to))

    def _pump_plant(self):
        self.plant_side.settimeout(0.2)
        while not self.stop.is_set():
            try:
                data, src = self.plant_side.recvfrom(4096)
            except socket.timeout:
                continue
            self.plant_addr = src
            self._schedule(self.ap_side, data, self.upstream)

    def _pump_ap(self):
        self.ap_side.settimeout(0.2)
        while not self.stop.is_set():
            try:
                data, _ = self.ap_side.recvfrom(4096)
            except socket.timeout:
                continue
            if self.plant_addr is not None:
                self._schedule(self.plant_side, data, self.plant_addr)

    def _sender(self):
        while not self.stop.is_set():
            now = time.monotonic()
            with self.lock:
                ready = []
                while self.queue and self.queue[0][0] <= now:
                    ready.append(heapq.heappop(self.queue))
            for _, _, sock, data, to in ready:
                sock.sendto(data, to)
            time.sleep(0.0005)  # the proxy's own scheduling tick, not synchronisation

    def close(self):
        self.stop.set()


# Closed-loop poles near -3 and -10 rad/s (K = [30, 13]) instead of -1 and -100.
LINK_TUNING = {"SENS_TIMEOUT_S": 1.0, "LQR_Q_ANG": 9.0, "LQR_Q_RATE": 1.1}


def fly_impaired(loss, dup=0.05, seed=1):
    truth = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    truth.bind(("127.0.0.1", 0))
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    ap = Daemon([
        str(BIN / "tern-autopilot"), "--scenario", str(SCENARIO), "--mode", "realtime",
        "--plant", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0",
        "--gcs-peer", f"udpout:127.0.0.1:{gcs.port.getsockname()[1]}",
    ])
    proxy = Proxy(ap.addr("plant"), loss, 0.05, dup, seed)
    host, port = proxy.addr()
    plant = Daemon([
        str(BIN / "tern-plant"), "--scenario", str(SCENARIO), "--mode", "realtime", "--forever",
        "--autopilot", f"udpout:{host}:{port}", "--bind", "udpin:127.0.0.1:0",
        "--truth", f"udpout:127.0.0.1:{truth.getsockname()[1]}",
    ])
    rows, modes = [], set()
    try:
        hb = wait_heartbeat(gcs, 10)
        assert hb is not None
        for name, value in LINK_TUNING.items():
            gcs.mav.param_set_send(SYS, COMP, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
            assert recv(gcs, "PARAM_VALUE", 3, lambda m, n=name: m.param_id == n)
        assert arm(gcs)
        q = quat(math.radians(20), 0, 0)
        truth.settimeout(0.01)
        t0 = time.monotonic()
        next_sp = 0.0
        while time.monotonic() - t0 < 10.0:
            now = time.monotonic() - t0
            if now >= next_sp:
                gcs.mav.set_attitude_target_send(0, SYS, COMP, 7, q, 0, 0, 0, 0.5)
                next_sp = now + 0.05
            m = gcs.recv_match(type="HEARTBEAT", blocking=False)
            if m is not None and m.get_srcSystem() == SYS:
                modes.add(m.custom_mode)
            while True:  # drain what the plant has sent
                try:
                    data, _ = truth.recvfrom(8192)
                except (socket.timeout, BlockingIOError):
                    break
                msg = json.loads(data)
                if msg.get("kind") == "row":
                    rows.append((msg["t_us"] * 1e-6, msg["truth"][0]))
                truth.setblocking(False)
            truth.settimeout(0.01)
    finally:
        proxy.close()
        plant.stop()
        ap.stop()
        gcs.close()
    # The last 4 s of a 10 s flight (plant time), the step having started at its beginning.
    end = max(t for t, _ in rows)
    tail = [math.degrees(r) - 20.0 for t, r in rows if t > end - 4.0]
    return tail, modes


@pytest.mark.parametrize("loss", [0.05, 0.20])
def test_tracking_stays_bounded_under_loss_delay_reordering_and_duplication(loss):
    tail, modes = fly_impaired(loss)
    assert len(tail) > 100, "no truth recorded"
    worst = max(abs(e) for e in tail)
    rms = math.sqrt(sum(e * e for e in tail) / len(tail))
    print(f"\n{loss:.0%} loss, 0-50 ms delay, 5 % duplication: true roll error over the last 4 s "
          f"of 10 s after a 20° step: rms {rms:.2f}°, max {worst:.2f}°")
    # Bounded, not tight: the observer takes the commanded forces as known, and commands
    # that land 0-50 ms late leave it with an attitude error of a few degrees to ~12°
    # after each manoeuvre, which the 10° sensor noise then averages out only slowly.
    assert worst < 20.0, f"tracking not bounded: {worst:.2f}°"
    assert len(modes) == 1, f"mode flapped: {modes}"


def test_no_stale_setpoint_is_applied_through_a_reordering_ground_link():
    """The GCS link through the impairing proxy (20 % loss, 0-50 ms delay, so reordering,
    and duplication): a ramp of roll setpoints, each newer (time_boot_ms) and larger than
    the last, is streamed; the vehicle's reported target must never step back to an older,
    smaller one, although older setpoints keep arriving after newer ones."""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    ap = Daemon([
        str(BIN / "tern-autopilot"), "--scenario", str(SCENARIO), "--mode", "realtime",
        "--plant", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0",
        "--gcs-peer", "udpout:127.0.0.1:9",
    ])
    proxy = Proxy(ap.addr("gcs"), 0.20, 0.05, 0.05, seed=3)
    host, port = proxy.addr()
    link = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=255, source_component=190)
    host_p, port_p = ap.addr("plant")
    plant = Daemon([
        str(BIN / "tern-plant"), "--scenario", str(SCENARIO), "--mode", "realtime", "--forever",
        "--autopilot", f"udpout:{host_p}:{port_p}", "--bind", "udpin:127.0.0.1:0",
    ])
    targets = []
    try:
        assert wait_heartbeat(link, 10) is not None
        assert arm(link)
        for _ in range(10):  # the link loses 20 %: ask until the vehicle confirms
            link.mav.param_set_send(SYS, COMP, b"SR_ATTTGT_HZ", 250.0, mav.MAV_PARAM_TYPE_REAL32)
            if recv(link, "PARAM_VALUE", 0.5, lambda m: m.param_id == "SR_ATTTGT_HZ" and m.param_value == 250.0):
                break
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 6.0:
            # Roll 0.1° more every 10 ms setpoint, time stamps strictly increasing; the
            # target is reported at 250 Hz, so a stale one applied even briefly shows.
            k += 1
            q = quat(math.radians(min(0.1 * k, 45.0)), 0, 0)
            link.mav.set_attitude_target_send(10 * k, SYS, COMP, 7, q, 0, 0, 0, 0.5)
            if k % 20 == 0:
                link.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            end = time.monotonic() + 0.01
            while time.monotonic() < end:
                m = link.recv_match(type="ATTITUDE_TARGET", blocking=True, timeout=max(0.001, end - time.monotonic()))
                if m is not None and m.get_srcSystem() == SYS:
                    w, x, y, z = m.q
                    roll = math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
                    targets.append((m.time_boot_ms, roll))
    finally:
        proxy.close()
        plant.stop()
        ap.stop()
        link.close()
        gcs.close()
    assert len(targets) > 200, "too few ATTITUDE_TARGET through the impaired link"
    # The reports come back through the proxy too, reordered: put them in the vehicle's
    # order (its time stamps); then the applied target may only rise (float32 rounding of
    # the quaternion aside). A stale setpoint applied would show as a step back.
    ordered = [r for _, r in sorted(targets)]
    assert max(ordered) > 20.0, "the ramp did not get through"
    steps_back = [(a, b) for a, b in zip(ordered, ordered[1:]) if b < a - 0.005]
    assert not steps_back, f"stale setpoints applied: {steps_back[:5]}"
