"""A pymavlink ground station against the real daemons, in real time."""

import math
import socket
import struct
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

SYS, COMP = 1, 1


def recv(gcs, types, timeout, cond=lambda m: True):
    """The first message of `types` satisfying `cond` within `timeout` s, else None."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = gcs.recv_match(type=types, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
        if m is not None and m.get_srcSystem() == SYS and cond(m):
            return m
    return None


def quat(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def send_setpoint(gcs, q, target=SYS, mask=0b0000_0111):
    gcs.mav.set_attitude_target_send(0, target, COMP, mask, q, 0, 0, 0, 0.5)


def wait_ack(gcs, command, timeout=3):
    return recv(gcs, "COMMAND_ACK", timeout, lambda m: m.command == command)


def arm(gcs):
    for _ in range(20):
        gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = wait_ack(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM)
        if ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED:
            return True
    return False


def fly_to(gcs, roll_deg, within_deg, timeout):
    """Streams a roll setpoint at 20 Hz until ATTITUDE is within `within_deg`."""
    q = quat(math.radians(roll_deg), 0, 0)
    deadline = time.monotonic() + timeout
    next_sp = 0.0
    while time.monotonic() < deadline:
        if time.monotonic() >= next_sp:
            send_setpoint(gcs, q)
            next_sp = time.monotonic() + 0.05
        m = recv(gcs, "ATTITUDE", 0.05)
        if m is not None and abs(math.degrees(m.roll) - roll_deg) <= within_deg:
            return m
    return None


def test_heartbeat_params_arm_and_a_roll_step(vehicle):
    gcs = vehicle["gcs"]
    hb = recv(gcs, "HEARTBEAT", 10)
    assert hb is not None, "no heartbeat"
    assert hb.type == mav.MAV_TYPE_QUADROTOR
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert (hb.custom_mode >> 16) == 6, "PX4-style OFFBOARD main mode"
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED

    # Capabilities.
    gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    ver = recv(gcs, "AUTOPILOT_VERSION", 5)
    assert ver is not None
    assert ver.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    assert ver.capabilities & mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET

    # Download every parameter: count and indices right, names at most 16 chars.
    gcs.mav.param_request_list_send(SYS, COMP)
    params, count = {}, None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (count is None or len(params) < count):
        m = recv(gcs, "PARAM_VALUE", 1)
        if m is None:
            continue
        count = m.param_count
        params[m.param_index] = (m.param_id, m.param_value)
    assert count is not None and count >= 20
    assert sorted(params) == list(range(count))
    assert all(len(name) <= 16 for name, _ in params.values())
    names = {name: value for name, value in params.values()}
    assert names["LQR_Q_ANG"] == 100.0 and abs(names["LQR_R"] - 0.01) < 1e-9

    # Set one and read it back; an out-of-range value is refused and the old one kept.
    gcs.mav.param_set_send(SYS, COMP, b"SP_TIMEOUT_S", 2.5, mav.MAV_PARAM_TYPE_REAL32)
    m = recv(gcs, "PARAM_VALUE", 3, lambda m: m.param_id == "SP_TIMEOUT_S")
    assert m is not None and m.param_value == 2.5
    gcs.mav.param_request_read_send(SYS, COMP, b"SP_TIMEOUT_S", -1)
    m = recv(gcs, "PARAM_VALUE", 3, lambda m: m.param_id == "SP_TIMEOUT_S")
    assert m is not None and m.param_value == 2.5
    gcs.mav.param_set_send(SYS, COMP, b"LQR_R", -1.0, mav.MAV_PARAM_TYPE_REAL32)
    m = recv(gcs, "PARAM_VALUE", 3, lambda m: m.param_id == "LQR_R")
    assert m is not None and abs(m.param_value - 0.01) < 1e-9

    # Arm, then a 20° roll step: ATTITUDE within 2° of it within 5 s.
    assert arm(gcs), "arming refused"
    hb = recv(gcs, "HEARTBEAT", 3, lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and hb.system_status == mav.MAV_STATE_ACTIVE
    t0 = time.monotonic()
    reached = fly_to(gcs, 20.0, 2.0, 5.0)
    assert reached is not None, "roll step not reached within 5 s"
    assert time.monotonic() - t0 <= 5.0
    target = recv(gcs, "ATTITUDE_TARGET", 3)
    assert target is not None and abs(target.q[1] - quat(math.radians(20), 0, 0)[1]) < 1e-3


def test_garbage_nan_and_wrong_targets_leave_it_flying_and_answering(vehicle):
    gcs = vehicle["gcs"]
    assert recv(gcs, "HEARTBEAT", 10) is not None
    assert arm(gcs)
    assert fly_to(gcs, 20.0, 2.0, 6.0) is not None
    host, port = vehicle["autopilot"].addr("gcs")
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rnd = 12345
    for i in range(2000):
        rnd = (1103515245 * rnd + 12345) % (1 << 31)
        size = rnd % 300
        junk.sendto(struct.pack("<I", rnd) * (size // 4 + 1), (host, port))
        if i % 100 == 0:
            # A NaN quaternion, a non-unit one, one for another vehicle, a rate-only one.
            send_setpoint(gcs, [float("nan"), 0, 0, 0])
            send_setpoint(gcs, [0.5, 0.0, 0.0, 0.0])
            send_setpoint(gcs, quat(-1.0, 0, 0), target=42)
            send_setpoint(gcs, quat(-1.0, 0, 0), mask=0b1000_0000)
    junk.close()
    # Still flying where it was told (20°), still answering.
    m = fly_to(gcs, 20.0, 2.0, 3.0)
    assert m is not None, "the vehicle left its setpoint"
    assert vehicle["autopilot"].alive()
    gcs.mav.param_request_read_send(SYS, COMP, b"LQR_Q_ANG", -1)
    assert recv(gcs, "PARAM_VALUE", 3, lambda m: m.param_id == "LQR_Q_ANG") is not None
    hb = recv(gcs, "HEARTBEAT", 3)
    assert hb is not None and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    # Every command is answered; an unknown number with UNSUPPORTED.
    gcs.mav.command_long_send(SYS, COMP, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = wait_ack(gcs, 31999)
    assert ack is not None and ack.result == mav.MAV_RESULT_UNSUPPORTED
    gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = wait_ack(gcs, mav.MAV_CMD_NAV_TAKEOFF)
    assert ack is not None and ack.result == mav.MAV_RESULT_UNSUPPORTED


def test_setpoint_timeout_levels_the_vehicle(vehicle):
    gcs = vehicle["gcs"]
    assert recv(gcs, "HEARTBEAT", 10) is not None
    assert arm(gcs)
    assert fly_to(gcs, 20.0, 2.0, 6.0) is not None
    # Stop streaming: after SP_TIMEOUT_S (1 s) the vehicle levels and says so.
    text = recv(gcs, "STATUSTEXT", 3, lambda m: "Setpoint timeout" in m.text)
    assert text is not None
    level = recv(gcs, "ATTITUDE", 6, lambda m: abs(math.degrees(m.roll)) < 2.0)
    assert level is not None, "did not level after the setpoint stream stopped"
