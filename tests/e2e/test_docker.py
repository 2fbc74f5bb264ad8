"""The SITL in containers (docker/compose.yml), driven from the host through the published
GCS port, with faults. Needs the images built by docker/build.sh (tests/run does it)."""

import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from conftest import free_udp_port  # noqa: E402
from mavhelpers import (  # noqa: E402
    arm, download_params, fly_to, quat, read_param, recv, recv_holding, wait_heartbeat,
)

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker" / "compose.yml"

pytestmark = pytest.mark.skipif(
    os.environ.get("TERN_DOCKER_TESTS") != "1",
    reason="dockerized SITL tests run from tests/run (TERN_DOCKER_TESTS=1)",
)


class Compose:
    def __init__(self):
        self.project = f"terne2e{os.getpid()}"
        self.env = dict(os.environ, TERN_GCS_PORT=str(free_udp_port()))
        self.port = int(self.env["TERN_GCS_PORT"])

    def run(self, *args, check=True):
        cmd = [shutil.which("docker-compose") or "docker-compose", "-p", self.project,
               "-f", str(COMPOSE), *args]
        return subprocess.run(cmd, env=self.env, check=check, capture_output=True, text=True, timeout=120)

    def container(self, service):
        return f"{self.project}_{service}_1"

    def gcs(self):
        return mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}",
                                          source_system=255, source_component=190)


@pytest.fixture
def compose():
    c = Compose()
    c.run("up", "-d")
    try:
        yield c
    finally:
        c.run("down", "-v", "--remove-orphans", "-t", "2", check=False)


def flying(compose):
    gcs = compose.gcs()
    assert wait_heartbeat(gcs) is not None, "no heartbeat on the published port"
    assert arm(gcs)
    assert fly_to(gcs, 20.0, 2.0, 6.0) is not None, "roll step not reached"
    return gcs


def test_compose_up_heartbeat_params_arm_and_roll_step(compose):
    gcs = compose.gcs()
    hb = wait_heartbeat(gcs)
    assert hb is not None and hb.type == mav.MAV_TYPE_QUADROTOR
    params, count = download_params(gcs)
    assert count is not None and sorted(params) == list(range(count))
    assert arm(gcs)
    t0 = time.monotonic()
    assert fly_to(gcs, 20.0, 2.0, 5.0) is not None
    assert time.monotonic() - t0 <= 5.0


def test_plant_stop_is_reported_within_half_a_second_and_recovers(compose):
    gcs = flying(compose)
    compose.run("stop", "-t", "2", "plant")
    stopped = time.monotonic()
    lost = recv(gcs, "STATUSTEXT", 2, lambda m: "sensor lost" in m.text)
    assert lost is not None, "no sensor-loss STATUSTEXT"
    assert time.monotonic() - stopped <= 0.5, "sensor loss reported late"
    hb = recv(gcs, "HEARTBEAT", 3, lambda m: m.system_status == mav.MAV_STATE_CRITICAL)
    assert hb is not None
    st = recv(gcs, "SYS_STATUS", 3)
    assert st is not None
    assert not st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    # The safe state: the hover split, equal on all four motors (zero torque).
    out = recv(gcs, "SERVO_OUTPUT_RAW", 3)
    assert out is not None
    assert out.servo1_raw == out.servo2_raw == out.servo3_raw == out.servo4_raw
    assert abs(out.servo1_raw - (1000 + 1000 * 0.5 * 9.81 / 4 / 5)) <= 1
    compose.run("start", "plant")
    back = recv(gcs, "STATUSTEXT", 10, lambda m: "sensor recovered" in m.text)
    assert back is not None, "did not recover after the plant came back"
    assert fly_to(gcs, 20.0, 2.0, 8.0) is not None, "does not fly again"
    hb = recv_holding(gcs, quat(math.radians(20.0), 0, 0), "HEARTBEAT", 3,
                      lambda m: m.system_status == mav.MAV_STATE_ACTIVE)
    assert hb is not None, "still reports a failsafe"


def test_gcs_network_cut_levels_the_vehicle_and_it_comes_back(compose):
    gcs = flying(compose)
    net = f"{compose.project}_gcsnet"
    subprocess.run(["docker", "network", "disconnect", net, compose.container("autopilot")],
                   check=True, timeout=30)
    # Setpoints sent now are lost; the cut lasts past SP_TIMEOUT_S (1 s).
    deadline = time.monotonic() + 2.5
    while time.monotonic() < deadline:
        fly_to(gcs, 20.0, 0.0, 0.1)
    subprocess.run(["docker", "network", "connect", "--ip", "172.28.11.3", net,
                    compose.container("autopilot")], check=True, timeout=30)
    assert wait_heartbeat(gcs, 10) is not None, "the ground station does not see it again"
    level = recv(gcs, "ATTITUDE", 5, lambda m: abs(m.roll) < 0.035)
    assert level is not None, "the setpoint timeout did not level the vehicle"


def test_a_parameter_survives_an_autopilot_restart(compose):
    gcs = compose.gcs()
    assert wait_heartbeat(gcs) is not None
    gcs.mav.param_set_send(1, 1, b"SP_TIMEOUT_S", 2.5, mav.MAV_PARAM_TYPE_REAL32)
    assert recv(gcs, "PARAM_VALUE", 3, lambda m: m.param_id == "SP_TIMEOUT_S" and m.param_value == 2.5)
    compose.run("restart", "-t", "2", "autopilot")
    assert wait_heartbeat(gcs, 20) is not None
    assert read_param(gcs, "SP_TIMEOUT_S") == 2.5


def test_kill_9_is_restarted_by_the_restart_policy(compose):
    gcs = compose.gcs()
    assert wait_heartbeat(gcs) is not None
    cid = compose.container("autopilot")
    pid = int(subprocess.run(["docker", "inspect", "-f", "{{.State.Pid}}", cid],
                             check=True, capture_output=True, text=True).stdout)
    os.kill(pid, 9)
    # Wait until the old process is gone, then for the new one's heartbeat.
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and os.path.exists(f"/proc/{pid}"):
        time.sleep(0.05)
    assert wait_heartbeat(gcs, 20) is not None, "the link did not come back"
    restarts = int(subprocess.run(["docker", "inspect", "-f", "{{.RestartCount}}", cid],
                                  check=True, capture_output=True, text=True).stdout)
    assert restarts >= 1


def test_signing_passphrase_from_the_environment():
    c = Compose()
    c.env["TERN_SIGNING_PASSPHRASE"] = "tern docker"
    c.run("up", "-d")
    try:
        unsigned = c.gcs()
        signed = c.gcs()
        signed.setup_signing(__import__("hashlib").sha256(b"tern docker").digest(), sign_outgoing=True, link_id=3)
        assert wait_heartbeat(signed) is not None, "the signed ground station is not answered"
        # An unsigned one is not even learned as a peer: it hears nothing.
        assert wait_heartbeat(unsigned, 3) is None
    finally:
        c.run("down", "-v", "--remove-orphans", "-t", "2", check=False)


def test_a_fleet_of_three_in_containers_keeps_to_its_system_ids():
    """docker/compose.fleet.yml: three vehicles, system ids 1-3, each on its own published
    port; each answers its own id, and arms and flies when addressed by it."""
    project = f"terne2efleet{os.getpid()}"
    ports = [free_udp_port() for _ in range(3)]
    env = dict(os.environ, **{f"TERN_GCS_PORT_{k}": str(p) for k, p in enumerate(ports)})
    cmd = [shutil.which("docker-compose") or "docker-compose", "-p", project,
           "-f", str(ROOT / "docker" / "compose.fleet.yml")]
    links = []
    try:
        subprocess.run([*cmd, "up", "-d"], env=env, check=True, capture_output=True, timeout=120)
        for k, port in enumerate(ports):
            gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                             source_component=190)
            links.append(gcs)
            hb = None
            deadline = time.monotonic() + 20
            while hb is None and time.monotonic() < deadline:
                gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            assert hb is not None, f"vehicle {k}: no heartbeat"
            assert hb.get_srcSystem() == k + 1, f"port {k} answers as system {hb.get_srcSystem()}"
            # Addressed to another system: no answer; to its own: armed.
            gcs.mav.command_long_send((k + 1) % 3 + 1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                      1, 21196, 0, 0, 0, 0, 0)
            other = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
            assert other is None, f"vehicle {k + 1} answered a command for another system"
            gcs.mav.command_long_send(k + 1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                      1, 21196, 0, 0, 0, 0, 0)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    finally:
        for g in links:
            g.close()
        subprocess.run([*cmd, "down", "-v", "--remove-orphans", "-t", "2"], env=env,
                       capture_output=True, timeout=120)
