"""Faults the vehicle must fly through, on the real real-time pair: a plant killed and
started again, a stranger speaking on the plant link, a PARAM_SET flood with a parameter
file, an autopilot killed and started again beside a plant that was itself restarted.
After each: the estimate near the truth within 2 s, the vehicle following the ground
station's setpoint, nothing accepted that was refused before.

The scenario is the paper's first with a tenth of its sensor noise (σ about 3° instead of
10°): the estimate then sits within a degree of the truth when all is well, so that 3°
tells a fault's damage apart from the noise.

The truth comes from the plant's truth channel (JSON rows per control step); the estimate
is what the vehicle streams to the ground station (ATTITUDE, system 1)."""

import json
import math
import os
import signal
import socket
import statistics
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from conftest import BIN, Daemon, quiet_scenario  # noqa: E402
from mavhelpers import COMP, SYS, arm, drain, quat, recv, send_setpoint, wait_heartbeat  # noqa: E402

ROLL_DEG = 20.0


class Truth:
    """The plants' truth rows, as they arrive: the latest [roll, pitch, yaw] in rad."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.latest = None
        self.stop = threading.Event()
        threading.Thread(target=self._pump, daemon=True).start()

    def port(self):
        return self.sock.getsockname()[1]

    def _pump(self):
        while not self.stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            msg = json.loads(data)
            if msg.get("kind") == "row":
                self.latest = msg["truth"][:3]

    def close(self):
        self.stop.set()


class Pair:
    """A real-time autopilot (optionally with a parameter file) and plant, a ground station
    and the truth channel; plant and autopilot can be killed and started again."""

    def __init__(self, scenario, params=None):
        self.scenario = scenario
        self.gcs = mavutil.mavlink_connection(
            "udpin:127.0.0.1:0", source_system=255, source_component=190)
        self.truth = Truth()
        self.params = params
        self.ap = None
        self.base_misses = 0
        self.plant = None
        self.plant_port = None
        self.start_autopilot()
        self.start_plant()

    def start_autopilot(self):
        args = [str(BIN / "tern-autopilot"), "--scenario", str(self.scenario), "--mode", "realtime",
                "--plant", f"udpin:127.0.0.1:{self.plant_port or 0}",
                "--gcs", "udpin:127.0.0.1:0",
                "--gcs-peer", f"udpout:127.0.0.1:{self.gcs.port.getsockname()[1]}"]
        if self.params is not None:
            args += ["--params", str(self.params)]
        self.ap = Daemon(args)
        self.plant_port = self.ap.addr("plant")[1]
        host, port = self.ap.addr("gcs")
        self.gcs_target = (host, port)

    def start_plant(self):
        self.plant = Daemon([
            str(BIN / "tern-plant"), "--scenario", str(self.scenario), "--mode", "realtime",
            "--forever", "--autopilot", f"udpout:127.0.0.1:{self.plant_port}",
            "--bind", "udpin:127.0.0.1:0", "--truth", f"udpout:127.0.0.1:{self.truth.port()}",
        ])

    def kill(self, daemon):
        daemon.proc.send_signal(signal.SIGKILL)
        daemon.proc.wait(timeout=5)

    def close(self):
        for d in (self.plant, self.ap):
            if d is not None:
                d.stop()
        self.truth.close()
        self.gcs.close()


def hold(pair, seconds, roll_deg=ROLL_DEG, on_estimate=None, fresh=False):
    """Streams a roll setpoint at 20 Hz and a GCS heartbeat at 1 Hz for `seconds`, calling
    `on_estimate(t, att)` with each ATTITUDE from the vehicle (t from the start). With
    `fresh`, what was queued is dropped before each read: the ATTITUDE passed is one
    that arrived after it, so a ground station slowed by a loaded machine compares a fresh
    estimate with the truth, not one from a second ago."""
    q = quat(math.radians(roll_deg), 0, 0)
    t0 = time.monotonic()
    next_sp = next_hb = 0.0
    while (t := time.monotonic() - t0) < seconds:
        if t >= next_sp:
            send_setpoint(pair.gcs, q)
            next_sp = t + 0.05
        if t >= next_hb:
            pair.gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            next_hb = t + 1.0
        if fresh:
            drain(pair.gcs)
        m = recv(pair.gcs, "ATTITUDE", 0.05)
        if m is not None and on_estimate is not None:
            on_estimate(t, m)


def estimate_errors_deg(pair, start_s, seconds):
    """Holds the setpoint for `start_s` + `seconds` and returns, for ATTITUDE received
    from `start_s` on, the per-axis |estimate − truth| in degrees (roll, pitch)."""
    errs = []

    def note(t, m):
        tr = pair.truth.latest
        if t >= start_s and tr is not None:
            e = [math.degrees(abs(math.remainder(a - b, 2 * math.pi)))
                 for a, b in zip([m.roll, m.pitch], tr[:2])]
            errs.append(e)

    hold(pair, start_s + seconds, on_estimate=note, fresh=True)
    return errs


def fly_up(pair):
    """Connects, arms and flies to the roll setpoint."""
    assert wait_heartbeat(pair.gcs, 10) is not None
    assert arm(pair.gcs)
    hold(pair, 3.0)
    # The machine's own deadline misses before any fault, over the window that
    # `assert_no_misses_after` judges.
    before = deadline_misses(pair)
    hold(pair, NO_MISS_WINDOW_S)
    pair.base_misses = deadline_misses(pair) - before
    tr = pair.truth.latest
    assert tr is not None and abs(math.degrees(tr[0]) - ROLL_DEG) < 4.0, f"not at the setpoint: {tr}"


def deadline_misses(pair):
    """The vehicle's deadline-miss count (DL_MISS), as it streams it."""
    m = recv(pair.gcs, "NAMED_VALUE_FLOAT", 3, lambda m: m.name == "DL_MISS")
    assert m is not None, "no DL_MISS streamed"
    return m.value


CONTROL_HZ = 250


NO_MISS_WINDOW_S = 3.0


def assert_no_misses_after(pair, what):
    """Holds the setpoint for NO_MISS_WINDOW_S: the fault left nothing behind that keeps
    control steps late (its own window is over). A shared two-core machine makes steps late
    on its own, in bursts (15 in 750 here while a compiler ran beside it); the bound is the
    same run's count before the fault, taken twice, plus 5 % of the steps. A vehicle still
    working off a fault misses most of them."""
    before = deadline_misses(pair)
    hold(pair, NO_MISS_WINDOW_S)
    after = deadline_misses(pair)
    allowed = 1 + int(0.05 * CONTROL_HZ * NO_MISS_WINDOW_S) + 2 * pair.base_misses
    assert after - before <= allowed, (
        f"{what}: {after - before:.0f} deadline misses in {NO_MISS_WINDOW_S} s "
        f"(at most {allowed:.0f}; {pair.base_misses:.0f} before the fault)")


def assert_tracking(errs, what):
    assert len(errs) > 20, f"{what}: too few estimates ({len(errs)})"
    for axis, name in enumerate(["roll", "pitch"]):
        med = statistics.median(e[axis] for e in errs)
        assert med < 3.0, f"{what}: median {name} estimate error {med:.1f}°"


def test_plant_killed_and_restarted_the_estimate_follows_the_new_plant(tmp_path):
    pair = Pair(quiet_scenario(tmp_path))
    try:
        fly_up(pair)
        pair.kill(pair.plant)
        pair.start_plant()  # a new process, a new port, its clock and attitude from zero
        errs = estimate_errors_deg(pair, 2.0, 3.0)
        assert_tracking(errs, "after the plant's restart")
        hold(pair, 6.0)
        tr = pair.truth.latest
        assert abs(math.degrees(tr[0]) - ROLL_DEG) < 4.0, f"not following the setpoint: {tr}"
    finally:
        pair.close()


def test_autopilot_restarted_after_a_plant_restart_commands_the_plant(tmp_path):
    """The new autopilot's stamps start over below the old one's: the plant must follow it
    (not drop its commands as older than the last one it applied)."""
    pair = Pair(quiet_scenario(tmp_path))
    try:
        fly_up(pair)
        pair.kill(pair.plant)
        pair.start_plant()
        hold(pair, 3.0)
        pair.kill(pair.ap)
        pair.start_autopilot()  # the same plant port: the running plant finds it again
        assert wait_heartbeat(pair.gcs, 10) is not None
        assert arm(pair.gcs)
        errs = estimate_errors_deg(pair, 2.0, 3.0)
        assert_tracking(errs, "after the autopilot's restart")
        hold(pair, 6.0)
        tr = pair.truth.latest
        assert abs(math.degrees(tr[0]) - ROLL_DEG) < 4.0, f"the plant ignores the new autopilot: {tr}"
    finally:
        pair.close()


def test_a_stranger_on_the_plant_link_is_refused_and_changes_nothing(tmp_path):
    """Samples of a wrong attitude, with a clock far in the future and the plant's own
    system id, from another socket, while the plant streams: refused and counted, no
    "sensor restarted", the estimate stays on the truth."""
    pair = Pair(quiet_scenario(tmp_path))
    spoof = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{pair.plant_port}", source_system=250, source_component=1)
    stop = threading.Event()

    def spoofer():
        k = 0
        while not stop.is_set():
            spoof.mav.attitude_send(4_000_000_000 + k, -1.0, 0.8, 2.0, 0, 0, 0)
            k += 20
            time.sleep(0.01)  # the spoofer's own pace

    try:
        fly_up(pair)
        rej0 = recv(pair.gcs, "NAMED_VALUE_FLOAT", 3, lambda m: m.name == "RX_REJECT")
        assert rej0 is not None
        threading.Thread(target=spoofer, daemon=True).start()
        texts = []

        def note_text():
            m = pair.gcs.recv_match(type="STATUSTEXT", blocking=False)
            if m is not None:
                texts.append(m.text)

        errs = []

        def note(t, m):
            note_text()
            tr = pair.truth.latest
            if tr is not None:
                errs.append([math.degrees(abs(math.remainder(a - b, 2 * math.pi)))
                             for a, b in zip([m.roll, m.pitch], tr[:2])])

        hold(pair, 4.0, on_estimate=note)
        assert_tracking(errs, "beside a plant-link spoofer")
        assert not any("restarted" in t for t in texts), texts
        rej = recv(pair.gcs, "NAMED_VALUE_FLOAT", 3, lambda m: m.name == "RX_REJECT")
        assert rej is not None and rej.value >= rej0.value + 100, "the spoofer's samples were not counted"
    finally:
        stop.set()
        spoof.close()
        pair.close()


def test_a_param_set_flood_with_a_parameter_file_keeps_control(tmp_path):
    """3000 PARAM_SET/s for 5 s (the value in force and a new one, alternating) while the
    vehicle holds its setpoint with --params: the file is written a few times a second at
    most (not once per write), the vehicle stays on its setpoint, no deadline is missed
    once the flood is over, and the file ends with the last value set. (Deadline misses
    during the flood and the telemetry rate are printed, not asserted: they depend on the
    machine's load; `tern bench` measures the loop.)"""
    params = tmp_path / "params.toml"
    pair = Pair(quiet_scenario(tmp_path), params=params)
    stop = threading.Event()
    flooder = mavutil.mavlink_connection(
        "udpout:%s:%d" % pair.gcs_target, source_system=255, source_component=190)
    sent = [0]

    def flood():
        t0 = time.monotonic()
        while not stop.is_set():
            for _ in range(30):
                value = 100.0 if sent[0] % 2 else 120.0
                flooder.mav.param_set_send(SYS, COMP, b"LQR_Q_ANG", value, mav.MAV_PARAM_TYPE_REAL32)
                sent[0] += 1
            ahead = sent[0] / 3000 - (time.monotonic() - t0)
            if ahead > 0:
                time.sleep(ahead)

    try:
        fly_up(pair)
        miss0 = deadline_misses(pair)
        writes = set()
        flood_thread = threading.Thread(target=flood, daemon=True)
        flood_thread.start()
        atts = []
        t_flood = time.monotonic()

        def note(t, m):
            atts.append(t)
            if params.exists():
                writes.add(params.stat().st_mtime_ns)

        hold(pair, 5.0, on_estimate=note)
        stop.set()
        elapsed = time.monotonic() - t_flood
        assert sent[0] > 10_000, f"flood too slow: {sent[0]} in {elapsed:.1f} s"
        rate = len([t for t in atts if t > 1.0]) / 4.0
        miss = deadline_misses(pair)
        print(f"\n{sent[0]} PARAM_SET in {elapsed:.1f} s: ATTITUDE {rate:.0f}/s, "
              f"DL_MISS +{miss - miss0:.0f}, {len(writes)} file writes seen")
        assert len(writes) <= 2 * 5 + 2, f"the file was rewritten {len(writes)} times in 5 s"
        tr = pair.truth.latest
        assert abs(math.degrees(tr[0]) - ROLL_DEG) < 4.0, f"lost the setpoint under the flood: {tr}"
        flood_thread.join(timeout=5)
        hold(pair, 1.0)
        assert_no_misses_after(pair, "after the flood")
        # The last value set is the one on disk once the writer has caught up: the flood
        # over (its thread joined), one more write of a value of its own.
        gcs = pair.gcs
        gcs.mav.param_set_send(SYS, COMP, b"LQR_Q_ANG", 111.0, mav.MAV_PARAM_TYPE_REAL32)
        pv = recv(gcs, "PARAM_VALUE", 3, lambda m: m.param_id == "LQR_Q_ANG" and m.param_value == 111.0)
        assert pv is not None
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and "LQR_Q_ANG = 111.0" not in params.read_text():
            time.sleep(0.1)  # polling a file another process writes, bounded
        assert "LQR_Q_ANG = 111.0" in params.read_text()
    finally:
        stop.set()
        flooder.close()
        pair.close()


def test_chatty_sockets_cannot_starve_a_station_that_connected_by_talking(tmp_path):
    """16 sockets sending GCS heartbeats at 10 Hz each, beside a ground station that
    connected as MAVProxy does (by talking: heartbeats and setpoints, not configured as a
    peer): the station keeps its telemetry."""
    pair = Pair(quiet_scenario(tmp_path))
    crowd = [mavutil.mavlink_connection("udpout:%s:%d" % pair.gcs_target,
                                        source_system=200 + k, source_component=190)
             for k in range(16)]
    station = mavutil.mavlink_connection("udpout:%s:%d" % pair.gcs_target,
                                         source_system=255, source_component=190)
    stop = threading.Event()

    def chatter():
        while not stop.is_set():
            for c in crowd:
                c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            time.sleep(0.1)  # the crowd's own pace

    try:
        assert wait_heartbeat(pair.gcs, 10) is not None
        # The station speaks first, then the crowd arrives and keeps chattering.
        assert wait_heartbeat(station, 10) is not None
        threading.Thread(target=chatter, daemon=True).start()
        q = quat(0, 0, 0)
        t0 = time.monotonic()
        got = 0
        next_sp = next_hb = 0.0
        while (t := time.monotonic() - t0) < 5.0:
            if t >= next_sp:
                station.mav.set_attitude_target_send(0, SYS, COMP, 7, q, 0, 0, 0, 0.5)
                next_sp = t + 0.05
            if t >= next_hb:
                station.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_hb = t + 1.0
            m = recv(station, "ATTITUDE", 0.05)
            if m is not None and t > 1.0:
                got += 1
        rate = got / 4.0
        assert rate > 40, f"the talking station got {rate:.1f} ATTITUDE/s beside the crowd"
    finally:
        stop.set()
        for c in crowd:
            c.close()
        station.close()
        pair.close()


@pytest.mark.parametrize("which", ["plant", "autopilot"])
def test_either_daemon_stopped_for_a_second_and_continued(tmp_path, which):
    """SIGSTOP then SIGCONT of the plant or of the autopilot, one second: the estimate back
    on the truth (median error over the 3 s from 2 s after) and the vehicle on its
    setpoint. A paused autopilot finds a second of samples queued and a vehicle that flew
    on without it: it refuses the backlog and starts its estimate again."""
    pair = Pair(quiet_scenario(tmp_path))
    try:
        fly_up(pair)
        daemon = pair.plant if which == "plant" else pair.ap
        daemon.proc.send_signal(signal.SIGSTOP)
        hold(pair, 1.0)
        daemon.proc.send_signal(signal.SIGCONT)
        errs = estimate_errors_deg(pair, 2.0, 3.0)
        assert_tracking(errs, f"after the {which} was stopped for 1 s")
        assert_no_misses_after(pair, f"after the {which} was stopped")
        hold(pair, 1.0)
        tr = pair.truth.latest
        assert abs(math.degrees(tr[0]) - ROLL_DEG) < 4.0, f"off the setpoint: {tr}"
        assert pair.plant.alive() and pair.ap.alive()
    finally:
        pair.close()
