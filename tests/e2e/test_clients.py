"""Real ground stations, each with its own defaults, against the real-time pair started with
no flag: MAVProxy (driven over stdin, its console text checked), MAVSDK (its whole offboard
flow, rates included), and a pymavlink script that does what QGroundControl does on
connect."""

import math
import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from conftest import BIN, SCENARIO, Daemon, free_udp_port, quiet_scenario  # noqa: E402
from mavhelpers import COMP, SYS, arm, recv, wait_ack  # noqa: E402


class Pair:
    """The real-time autopilot (no flag but the ports, and `extra`) and plant; the
    autopilot streams to `gcs_port` when one is given (as it streams to 14550 by default)."""

    def __init__(self, gcs_port=None, extra=(), scenario=SCENARIO):
        args = [str(BIN / "tern-autopilot"), "--scenario", str(scenario), "--mode", "realtime",
                "--plant", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0", *extra]
        if gcs_port is not None:
            args += ["--gcs-peer", f"udpout:127.0.0.1:{gcs_port}"]
        self.ap = Daemon(args)
        host, port = self.ap.addr("plant")
        self.gcs_addr = self.ap.addr("gcs")
        self.plant = Daemon([
            str(BIN / "tern-plant"), "--scenario", str(scenario), "--mode", "realtime",
            "--forever", "--autopilot", f"udpout:{host}:{port}", "--bind", "udpin:127.0.0.1:0",
        ])

    def close(self):
        self.plant.stop()
        self.ap.stop()


class Console:
    """MAVProxy's console over stdin/stdout: commands in, lines out, waited for with a
    deadline."""

    def __init__(self, args, cwd):
        mavproxy = Path(sys.executable).with_name("mavproxy.py")
        self.proc = subprocess.Popen(
            [sys.executable, "-u", str(mavproxy), *args], cwd=cwd, text=True,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.lines = queue.Queue()
        self.seen = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip())

    def send(self, command):
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern, timeout):
        """The first line matching `pattern` within `timeout` s (a regex match), else None."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                break
            self.seen.append(line)
            m = re.search(pattern, line)
            if m:
                return m
        return None

    def close(self):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def test_mavproxy_names_the_mode_and_has_every_parameter_within_3_s(tmp_path):
    """MAVProxy as a user starts it: `--master` at the vehicle's GCS port, nothing else. It
    names the mode (OFFBOARD, not a number), has all parameters within 3 s of seeing the
    vehicle (its FTP attempt is refused at once, so it falls back to the parameter
    protocol), and `param show`, `param set` and `arm throttle` work."""
    pair = Pair()
    host, port = pair.gcs_addr
    con = Console([f"--master=udpout:{host}:{port}"], tmp_path)
    try:
        assert con.expect(r"Detected vehicle 1:1", 10), con.seen
        t_seen = time.monotonic()
        assert con.expect(r"Mode OFFBOARD", 5), f"mode not named: {con.seen}"
        m = con.expect(r"Received (\d+) parameters", 5)
        assert m, f"no parameters: {con.seen}"
        assert time.monotonic() - t_seen <= 3.0, "parameters took more than 3 s"
        count = int(m.group(1))
        assert count >= 20
        con.send("param show LQR_Q_ANG")
        assert con.expect(r"LQR_Q_ANG\s+100(\.0)?\b", 5), con.seen
        con.send("param set SP_TIMEOUT_S 2.5")
        # The set completes when the vehicle answers with PARAM_VALUE; ask until it shows.
        for _ in range(5):
            con.send("param show SP_TIMEOUT_S")
            shown = con.expect(r"SP_TIMEOUT_S\s+([0-9.]+)", 2)
            if shown and float(shown.group(1)) == 2.5:
                break
        assert shown and float(shown.group(1)) == 2.5, "\n".join(con.seen)
        con.send("arm throttle")
        assert con.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 5), con.seen
        assert con.expect(r"^ARMED|AP: Armed", 5), con.seen
        assert not any("fence breach" in line for line in con.seen), "a fence the vehicle lacks"
    finally:
        con.close()
        pair.close()


def test_mavsdk_offboard_flow_start_to_finish():
    """MAVSDK with its defaults: connect, telemetry, arm, an attitude setpoint and
    offboard.start(), a 20° roll reached; body rates (set_attitude_rate) turn the vehicle;
    offboard.stop() (PX4's Hold) accepted and the vehicle levels, reported as HOLD; home
    position answered; disarm."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Attitude, AttitudeRate, Offboard
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    port = free_udp_port()
    pair = Pair(gcs_port=port)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, act, off = Telemetry(system), Action(system), Offboard(system)

        def wait_for(cond, timeout, what):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if cond():
                    return
                time.sleep(0.05)  # polling MAVSDK's telemetry cache, bounded
            pytest.fail(f"{what} within {timeout} s")

        def attitude():
            return tel.attitude_euler()

        wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 5, "OFFBOARD reported")
        wait_for(lambda: act.arm() is None or tel.armed(), 10, "armed")
        assert tel.armed()
        off.set_attitude(Attitude(20.0, 0.0, 0.0, 0.5))
        off.start()
        deadline = time.monotonic() + 6
        while time.monotonic() < deadline and abs(attitude().roll_deg - 20.0) > 2.0:
            off.set_attitude(Attitude(20.0, 0.0, 0.0, 0.5))
            time.sleep(0.05)  # the setpoint stream's period
        assert abs(attitude().roll_deg - 20.0) <= 2.0, f"roll {attitude()}"

        # Level, then 30 °/s of body yaw rate for 2 s: about 60° of heading.
        t_end = time.monotonic() + 3
        while time.monotonic() < t_end:
            off.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
            time.sleep(0.05)
        yaw0 = attitude().yaw_deg
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            off.set_attitude_rate(AttitudeRate(0.0, 0.0, 30.0, 0.5))
            time.sleep(0.05)
        turned = (attitude().yaw_deg - yaw0 + 180.0) % 360.0 - 180.0
        assert 40.0 <= turned <= 75.0, f"turned {turned:.1f}° at 30 °/s for 2 s"

        off.stop()  # raises unless the vehicle accepts PX4's Hold
        wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 3, "HOLD reported")
        wait_for(lambda: abs(attitude().roll_deg) < 3.0 and abs(attitude().pitch_deg) < 3.0,
                 5, "level in Hold")
        home = tel.home()
        assert home.local_north_m == 0.0 and home.local_down_m == 0.0
        act.disarm()
        wait_for(lambda: not tel.armed(), 5, "disarmed")
    finally:
        sdk.destroy()
        pair.close()


def modes_listed(gcs):
    """AVAILABLE_MODES, all of them, as a station that knows no autopilot asks."""
    gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_REQUEST_MESSAGE, 0, 435, 0, 0, 0, 0, 0, 0)
    ack = wait_ack(gcs, mav.MAV_CMD_REQUEST_MESSAGE)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    listed = {}
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline:
        m = recv(gcs, "AVAILABLE_MODES", 0.5)
        if m is not None:
            listed[m.mode_index] = m
            if len(listed) == m.number_modes:
                break
    return listed


def test_qgroundcontrol_connect_sequence():
    """What QGroundControl does on connect, with pymavlink: heartbeat (PX4, the mode named),
    AUTOPILOT_VERSION, the full parameter download with re-requests of what was missed,
    message intervals, mission, fence and rally lists, the standard modes (listed by name,
    one selected by its custom_mode, CURRENT_MODE), home position and an FTP probe: each
    answered at once."""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    pair = Pair(gcs_port=gcs.port.getsockname()[1])
    try:
        hb = recv(gcs, "HEARTBEAT", 10)
        assert hb is not None
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
        assert mavutil.mode_string_v10(hb) == "OFFBOARD"

        gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        assert recv(gcs, "AUTOPILOT_VERSION", 3) is not None

        # Parameters: the list, then each index not seen re-requested by index, as QGC does
        # after a lossy download (the first five PARAM_VALUEs are dropped here on purpose).
        gcs.mav.param_request_list_send(SYS, COMP)
        got, count, dropped = {}, None, 0
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            m = recv(gcs, "PARAM_VALUE", 0.5)
            if m is None:
                break
            count = m.param_count
            if dropped < 5:
                dropped += 1
                continue
            got[m.param_index] = m.param_id
        assert count is not None and dropped == 5
        for i in sorted(set(range(count)) - set(got)):
            gcs.mav.param_request_read_send(SYS, COMP, b"", i)
            m = recv(gcs, "PARAM_VALUE", 2, lambda m, i=i: m.param_index == i)
            assert m is not None, f"index {i} not re-sent"
            got[i] = m.param_id
        assert sorted(got) == list(range(count))

        gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                  mav.MAVLINK_MSG_ID_ATTITUDE, 100_000, 0, 0, 0, 0, 0)
        ack = wait_ack(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED

        for t in (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY):
            gcs.mav.mission_request_list_send(SYS, COMP, t)
            c = recv(gcs, "MISSION_COUNT", 2, lambda m, t=t: m.mission_type == t)
            assert c is not None and c.count == 0, f"mission type {t}"
        gcs.mav.mission_count_send(SYS, COMP, 2, mav.MAV_MISSION_TYPE_MISSION)
        a = recv(gcs, "MISSION_ACK", 2)
        assert a is not None and a.type == mav.MAV_MISSION_UNSUPPORTED

        listed = modes_listed(gcs)
        names = {m.mode_name: m for m in listed.values()}
        assert set(names) == {"Offboard", "Stabilized", "Hold"}
        gcs.mav.set_mode_send(SYS, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, names["Stabilized"].custom_mode)
        cur = recv(gcs, "CURRENT_MODE", 3, lambda m: m.custom_mode == names["Stabilized"].custom_mode)
        assert cur is not None, "CURRENT_MODE not sent on the change"
        hb = recv(gcs, "HEARTBEAT", 3, lambda m: m.custom_mode == names["Stabilized"].custom_mode)
        assert hb is not None and mavutil.mode_string_v10(hb) == "STABILIZED"

        gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)
        home = recv(gcs, "HOME_POSITION", 2)
        assert home is not None and (home.x, home.y, home.z) == (0.0, 0.0, 0.0)

        payload = bytearray(251)
        payload[0:2] = (7).to_bytes(2, "little")
        payload[3] = 3  # ListDirectory
        payload[12:14] = b"/\0"
        payload[4] = 2
        t0 = time.monotonic()
        gcs.mav.file_transfer_protocol_send(0, SYS, COMP, payload)
        nak = recv(gcs, "FILE_TRANSFER_PROTOCOL", 2, lambda m: m.target_system == 255)
        assert nak is not None and nak.payload[3] == 129 and nak.payload[5] == 3
        assert int.from_bytes(bytes(nak.payload[0:2]), "little") == 8
        assert time.monotonic() - t0 < 1.0
    finally:
        pair.close()
        gcs.close()


def test_a_generic_identity_still_lists_its_modes_by_name():
    """`--generic` (the opt-out): HEARTBEAT says MAV_AUTOPILOT_GENERIC, and AVAILABLE_MODES
    still gives every mode its name and number, so a station can still select by name."""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    pair = Pair(gcs_port=gcs.port.getsockname()[1], extra=["--generic"])
    try:
        hb = recv(gcs, "HEARTBEAT", 10)
        assert hb is not None and hb.autopilot == mav.MAV_AUTOPILOT_GENERIC
        names = {m.mode_name: m.custom_mode for m in modes_listed(gcs).values()}
        assert names.get("Offboard") == hb.custom_mode
        gcs.mav.set_mode_send(SYS, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, names["Hold"])
        cur = recv(gcs, "CURRENT_MODE", 3, lambda m: m.custom_mode == names["Hold"])
        assert cur is not None and cur.intended_custom_mode == names["Hold"]
    finally:
        pair.close()
        gcs.close()


def test_rate_setpoints_are_validated():
    """Body-rate setpoints beyond the vehicle's limit or not finite are refused and counted
    (RX_REJECT), and the vehicle keeps its heading."""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    pair = Pair(gcs_port=gcs.port.getsockname()[1])
    try:
        assert recv(gcs, "HEARTBEAT", 10) is not None
        before = recv(gcs, "NAMED_VALUE_FLOAT", 3, lambda m: m.name == "RX_REJECT")
        assert before is not None
        target0 = recv(gcs, "ATTITUDE_TARGET", 3)
        assert target0 is not None
        ignore_att = mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
        for rates in ((0, 0, 10.0), (float("nan"), 0, 0), (0, float("inf"), 0)):
            gcs.mav.set_attitude_target_send(0, SYS, COMP, ignore_att, [1, 0, 0, 0], *rates, 0.5)
        after = recv(gcs, "NAMED_VALUE_FLOAT", 3,
                     lambda m: m.name == "RX_REJECT" and m.value >= before.value + 3)
        assert after is not None, "refusals not counted"
        # The reference does not start turning: every ATTITUDE_TARGET over the next half
        # second is the one before (a 10 rad/s yaw accepted would move it by radians).
        seen = 0
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            t = recv(gcs, "ATTITUDE_TARGET", 0.2)
            if t is not None:
                seen += 1
                assert all(abs(a - b) < 1e-4 for a, b in zip(t.q, target0.q)), f"{target0.q} -> {t.q}"
        assert seen >= 2
    finally:
        pair.close()
        gcs.close()


def test_sticks_fly_the_vehicle_in_stabilized_and_silence_levels_it(tmp_path):
    """MANUAL_CONTROL as QGroundControl's virtual joystick sends it (20 Hz): in Stabilized,
    half right roll stick is (0.5 − 0.05) / 0.95 of the 30° full-stick tilt, about 14.2°;
    sticks silent, the vehicle levels. (Under a tenth of the paper's noise: at its full noise
    the estimate's own slow error, about 2° RMS, would decide a 2° criterion now and then.)"""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    pair = Pair(gcs_port=gcs.port.getsockname()[1], scenario=quiet_scenario(tmp_path))
    try:
        assert recv(gcs, "HEARTBEAT", 10) is not None
        gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_DO_SET_MODE, 0,
                                  mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 7, 0, 0, 0, 0, 0)
        ack = wait_ack(gcs, mav.MAV_CMD_DO_SET_MODE)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
        assert arm(gcs)
        want = (0.5 - 0.05) / 0.95 * 30.0
        rolls = []
        t0 = time.monotonic()
        next_send = 0.0
        while (t := time.monotonic() - t0) < 5.0:
            if t >= next_send:
                gcs.mav.manual_control_send(SYS, 0, 500, 500, 0, 0)
                next_send = t + 0.05
            m = recv(gcs, "ATTITUDE", 0.05)
            if m is not None and t > 3.0:
                rolls.append(math.degrees(m.roll))
        assert rolls, "no ATTITUDE"
        mean = sum(rolls) / len(rolls)
        assert abs(mean - want) < 2.0, f"roll {mean:.1f}° for {want:.1f}°"
        # Silent sticks: level within 3° after MAN_TIMEOUT_S (0.5 s) and the settling.
        deadline = time.monotonic() + 3.0
        last = None
        while time.monotonic() < deadline:
            m = recv(gcs, "ATTITUDE", 0.2)
            if m is not None:
                last = m
        assert last is not None and abs(math.degrees(last.roll)) < 3.0, f"not level: {last}"
    finally:
        pair.close()
        gcs.close()
