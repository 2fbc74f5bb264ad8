"""A pymavlink ground station against the real daemons, in real time."""

import math
import socket
import struct
import time

from pymavlink.dialects.v20 import common as mav

from mavhelpers import (  # noqa: E402
    COMP, SYS, arm, download_params, fly_to, quat, read_param, recv, recv_holding, send_setpoint, wait_ack,
)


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
    params, count = download_params(gcs)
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
    assert read_param(gcs, "LQR_Q_ANG") is not None
    hb = recv(gcs, "HEARTBEAT", 3)
    assert hb is not None and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    # Every command is answered; an unknown number with UNSUPPORTED.
    gcs.mav.command_long_send(SYS, COMP, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = wait_ack(gcs, 31999)
    assert ack is not None and ack.result == mav.MAV_RESULT_UNSUPPORTED
    gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = wait_ack(gcs, mav.MAV_CMD_NAV_TAKEOFF)
    assert ack is not None and ack.result == mav.MAV_RESULT_UNSUPPORTED


def test_setpoint_timeout_levels_the_vehicle_and_the_next_setpoint_recovers(vehicle):
    gcs = vehicle["gcs"]
    assert recv(gcs, "HEARTBEAT", 10) is not None
    assert arm(gcs)
    assert fly_to(gcs, 20.0, 2.0, 6.0) is not None
    # Stop streaming: within SP_TIMEOUT_S (1 s) the vehicle levels and says so.
    stopped = time.monotonic()
    text = recv(gcs, "STATUSTEXT", 3, lambda m: "Setpoint timeout" in m.text)
    assert text is not None
    assert time.monotonic() - stopped < 1.0 + 0.3, "late setpoint-timeout action"
    hb = recv(gcs, "HEARTBEAT", 2)
    assert hb is not None and hb.system_status == mav.MAV_STATE_CRITICAL
    level = recv(gcs, "ATTITUDE", 6, lambda m: abs(math.degrees(m.roll)) < 2.0)
    assert level is not None, "did not level after the setpoint stream stopped"
    # Recovery: the next setpoints fly it again, and it is no longer critical.
    assert fly_to(gcs, 20.0, 2.0, 6.0) is not None, "did not recover on new setpoints"
    hb = recv_holding(gcs, quat(math.radians(20.0), 0, 0), "HEARTBEAT", 2.0)
    assert hb is not None and hb.system_status == mav.MAV_STATE_ACTIVE
