"""A fleet in one command: `tern fleet --count 3` starts three vehicles, system ids 1, 2, 3,
each its own ports; one ground station sees them all, downloads each one's parameters, arms
each and commands each a different roll, and each reaches its own while the others hold
theirs; what is addressed to one vehicle moves only that one. Ctrl-C (SIGINT) stops them all."""

import json
import math
import os
import signal
import subprocess
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from conftest import BIN, SCENARIO  # noqa: E402
from mavhelpers import COMP, arm, quat, recv  # noqa: E402


class Fleet:
    def __init__(self, count, *gcs_ports, scenario=SCENARIO, extra=()):
        peers = [a for p in gcs_ports for a in ("--gcs-peer", f"udpout:127.0.0.1:{p}")]
        self.proc = subprocess.Popen(
            [str(BIN / "tern"), "fleet", "--count", str(count), "--scenario", str(scenario),
             "--any-ports", *peers, *extra],
            stdout=subprocess.PIPE, text=True)
        self.vehicles = {}
        deadline = time.monotonic() + 60
        for line in self.proc.stdout:
            if line.startswith("vehicle "):
                f = dict(w.split("=", 1) for w in line.split()[2:])
                host, port = f["gcs"].rsplit(":", 1)
                self.vehicles[int(f["sysid"])] = ("127.0.0.1" if host == "0.0.0.0" else host, int(port))
            if line.startswith("fleet ready") or time.monotonic() > deadline:
                break
        assert len(self.vehicles) == count, f"fleet not ready: {self.vehicles}"
        threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True).start()

    def stop(self):
        self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout=20)


def test_one_station_flies_three_vehicles_each_to_its_own_roll():
    station = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    fleet = Fleet(3, station.port.getsockname()[1])
    links = {}
    try:
        # The one station on the streaming port sees every vehicle.
        seen = set()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and seen != {1, 2, 3}:
            m = station.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if m is not None:
                seen.add(m.get_srcSystem())
        assert seen == {1, 2, 3}, f"heartbeats from {seen}"
        # Command links, one per vehicle (each vehicle's own GCS port).
        for sysid, (host, port) in fleet.vehicles.items():
            links[sysid] = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=255,
                                                      source_component=190)
        for sysid, c in links.items():
            c.mav.param_request_list_send(sysid, COMP)
            got = set()
            count = None
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and (count is None or len(got) < count):
                m = recv(c, "PARAM_VALUE", 1, sysid=sysid)
                if m is not None:
                    count = m.param_count
                    got.add(m.param_index)
            assert count is not None and len(got) == count, f"vehicle {sysid}: {len(got)} of {count}"
        for sysid, c in links.items():
            assert arm(c, sysid), f"vehicle {sysid} not armed"
        want = {1: 10.0, 2: 20.0, 3: 30.0}
        last = {}
        t0 = time.monotonic()
        next_sp = 0.0
        while (t := time.monotonic() - t0) < 7.0:
            if t >= next_sp:
                for sysid, c in links.items():
                    c.mav.set_attitude_target_send(0, sysid, COMP, 0b0000_0111,
                                                   quat(math.radians(want[sysid]), 0, 0), 0, 0, 0, 0.5)
                    c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_sp = t + 0.05
            m = station.recv_match(type="ATTITUDE", blocking=True, timeout=0.05)
            if m is not None:
                last[m.get_srcSystem()] = math.degrees(m.roll)
        for sysid, roll in want.items():
            assert abs(last[sysid] - roll) < 2.0, f"vehicle {sysid}: {last[sysid]:.1f}° for {roll}°"
        # A setpoint for vehicle 2 sent to vehicle 1's port, beside each one's own: vehicle 1
        # ignores it (not its system) and vehicle 2 never sees it.
        before = dict(last)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            for sysid, c in links.items():
                c.mav.set_attitude_target_send(0, sysid, COMP, 0b0000_0111,
                                               quat(math.radians(want[sysid]), 0, 0), 0, 0, 0, 0.5)
            links[1].mav.set_attitude_target_send(0, 2, COMP, 0b0000_0111, quat(math.radians(-25), 0, 0),
                                                  0, 0, 0, 0.5)
            m = station.recv_match(type="ATTITUDE", blocking=True, timeout=0.05)
            if m is not None:
                last[m.get_srcSystem()] = math.degrees(m.roll)
        assert abs(last[1] - before[1]) < 3.0 and abs(last[2] - before[2]) < 3.0, f"{before} -> {last}"
        assert fleet.stop() == 0
    finally:
        if fleet.proc.poll() is None:
            fleet.proc.kill()
        for c in links.values():
            c.close()
        station.close()


def test_mavsdk_discovers_every_vehicle_of_the_fleet():
    """MAVSDK's multi-system API with its defaults sees three autopilots, system ids 1-3."""
    from mavsdk import ComponentType, Configuration, Mavsdk

    from conftest import free_udp_port
    port = free_udp_port()
    fleet = Fleet(3, port)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        ids = set()
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and ids != {1, 2, 3}:
            ids = {s.get_system_id() for s in sdk.get_systems() if s.has_autopilot()}
            time.sleep(0.2)  # polling MAVSDK's discovery, bounded
        assert ids == {1, 2, 3}, f"MAVSDK sees autopilots {ids}"
        assert fleet.stop() == 0
    finally:
        sdk.destroy()
        if fleet.proc.poll() is None:
            fleet.proc.kill()


def test_speed_runs_simulated_time_faster_and_every_timeout_with_it():
    """`--speed 4` on both daemons (lockstep paced at 4): what the vehicle stamps (ATTITUDE
    time_boot_ms) runs 4 times the wall clock, its heartbeat comes 4 times a wall second
    (1 Hz of simulated time), and the setpoint timeout (1 s) levels it after a quarter of a
    wall second."""
    from conftest import Daemon
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    ap = Daemon([str(BIN / "tern-autopilot"), "--scenario", str(SCENARIO),
                 "--speed", "4", "--particles", "200", "--plant", "udpin:127.0.0.1:0",
                 "--gcs", "udpin:127.0.0.1:0",
                 "--gcs-peer", f"udpout:127.0.0.1:{gcs.port.getsockname()[1]}"])
    host, port = ap.addr("plant")
    plant = Daemon([str(BIN / "tern-plant"), "--scenario", str(SCENARIO),
                    "--speed", "4", "--forever", "--autopilot", f"udpout:{host}:{port}"])
    try:
        first = recv(gcs, "ATTITUDE", 10)
        assert first is not None
        t0 = time.monotonic()
        beats = 0
        last = first
        while time.monotonic() - t0 < 3.0:
            m = gcs.recv_match(type=["ATTITUDE", "HEARTBEAT"], blocking=True, timeout=0.1)
            if m is None or m.get_srcSystem() != 1:
                continue
            if m.get_type() == "HEARTBEAT":
                beats += 1
            else:
                last = m
        wall = time.monotonic() - t0
        factor = (last.time_boot_ms - first.time_boot_ms) / 1000.0 / wall
        assert 3.6 <= factor <= 4.4, f"simulated time ran {factor:.2f} times the wall clock"
        assert 10 <= beats <= 14, f"{beats} heartbeats in 3 s of wall time (12 at 1 Hz of simulated time)"
        # Arm, stream one setpoint burst, stop: the 1 s timeout is 0.25 s of wall time.
        gcs.mav.command_long_send(1, COMP, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0)
        for _ in range(3):
            gcs.mav.set_attitude_target_send(0, 1, COMP, 0b0000_0111, quat(math.radians(10), 0, 0), 0, 0, 0, 0.5)
        t_sent = time.monotonic()
        text = recv(gcs, "STATUSTEXT", 3, lambda m: "Setpoint timeout" in m.text)
        assert text is not None, "no setpoint timeout"
        assert time.monotonic() - t_sent < 0.8, "the timeout ran in wall time"
    finally:
        plant.stop()
        ap.stop()
        gcs.close()



def noise_free_ekf_scenario(tmp_dir):
    """paper-1 without noise, observed by the EKF: a flight whose response depends on
    nothing but the loop's timing (and the PF's particle count, which the speed may cut)."""
    text = SCENARIO.read_text()
    text = text.replace("variance = 0.01\n", "variance = 1e-9\n", 1)
    text = text.replace("variance = 0.02\n", "variance = 1e-9\n", 1)
    text = text.replace('estimator = "pf"', 'estimator = "ekf"', 1)
    assert text.count("1e-9") == 2 and '"ekf"' in text
    path = tmp_dir / "noise-free.toml"
    path.write_text(text)
    return path


def step_response(scenario, speed):
    """A one-vehicle `tern fleet --speed F` and `tern step --speed F` against it, as a user
    runs them: a 20 degree roll step 1 s in; the roll axis's rise and settling times, s."""
    fleet = Fleet(1, 9, scenario=scenario, extra=("--speed", str(speed)))
    try:
        host, port = fleet.vehicles[1]
        out = subprocess.run(
            [str(BIN / "tern"), "step", "--connect", f"udpout:{host}:{port}", "--arm",
             "--at", "1:roll=20", "--duration", "7", "--speed", str(speed), "--json"],
            capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        roll = json.loads(out.stdout)["steps"][0]["axes"][0]
        return roll["rise_time_s"], roll["settling_time_s"]
    finally:
        assert fleet.stop() == 0


def test_a_step_response_at_five_times_real_time_matches_one(tmp_path):
    """`--speed 5` against `--speed 1` on the same step schedule: rise and settling time
    within 5 % (the plant paced in lockstep, so no scheduling hiccup can run it ahead of
    its autopilot)."""
    scenario = noise_free_ekf_scenario(tmp_path)
    t0 = time.monotonic()
    rise1, settle1 = step_response(scenario, 1)
    wall1 = time.monotonic() - t0
    t0 = time.monotonic()
    rise5, settle5 = step_response(scenario, 5)
    wall5 = time.monotonic() - t0
    print(f"1x: rise {rise1:.3f} s settling {settle1:.3f} s ({wall1:.1f} s); "
          f"5x: rise {rise5:.3f} s settling {settle5:.3f} s ({wall5:.1f} s)")
    assert rise1 is not None and settle1 is not None, "the 1x step never rose or settled"
    assert abs(rise5 / rise1 - 1) <= 0.05, f"rise {rise5:.3f} s at 5x, {rise1:.3f} s at 1x"
    assert abs(settle5 / settle1 - 1) <= 0.05, f"settling {settle5:.3f} s at 5x, {settle1:.3f} s at 1x"
    assert wall5 < wall1, "5x took no less wall time than 1x"
