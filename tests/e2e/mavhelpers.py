"""MAVLink helpers shared by the end-to-end tests (a pymavlink ground station)."""

import math
import time

from pymavlink.dialects.v20 import common as mav

SYS, COMP = 1, 1


def recv(gcs, types, timeout, cond=lambda m: True, sysid=SYS):
    """The first message of `types` from system `sysid` satisfying `cond` within `timeout`
    s, else None."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = gcs.recv_match(type=types, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
        if m is not None and m.get_srcSystem() == sysid and cond(m):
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


def recv_holding(gcs, q, types, timeout, cond=lambda m: True):
    """As `recv`, while streaming the setpoint `q` at 20 Hz: a wait as long as SP_TIMEOUT_S
    without one would time the setpoint out (a failsafe of the vehicle's own)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        send_setpoint(gcs, q)
        m = recv(gcs, types, min(0.05, max(0.0, deadline - time.monotonic())), cond)
        if m is not None:
            return m
    return None


def read_param(gcs, name, timeout=3, tries=3):
    """The value of parameter `name` (PARAM_VALUE), re-requested on silence as the parameter
    protocol has a ground station do (QGroundControl and MAVProxy retry too): `tries` requests
    over `timeout` s; None if none was answered."""
    for _ in range(tries):
        gcs.mav.param_request_read_send(SYS, COMP, name.encode(), -1)
        m = recv(gcs, "PARAM_VALUE", timeout / tries, lambda m: m.param_id == name)
        if m is not None:
            return m.param_value
    return None


def wait_ack(gcs, command, timeout=3, sysid=SYS):
    return recv(gcs, "COMMAND_ACK", timeout, lambda m: m.command == command, sysid=sysid)


def arm(gcs, sysid=SYS):
    """Arms vehicle `sysid`; while it refuses (no estimate yet: its start waits for samples
    that agree), waits for its first ATTITUDE (the estimate exists once it streams one) and
    asks again."""
    for _ in range(10):
        gcs.mav.command_long_send(sysid, COMP, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = wait_ack(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, sysid=sysid)
        if ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED:
            return True
        recv(gcs, "ATTITUDE", 1, sysid=sysid)
    return False


def drain(gcs):
    """Drops what the ground station has received and not read yet (so that what is read
    next is fresh)."""
    while gcs.recv_match(blocking=False) is not None:
        pass


def fly_to(gcs, roll_deg, within_deg, timeout):
    """Streams a roll setpoint at 20 Hz until a fresh ATTITUDE is within `within_deg`."""
    q = quat(math.radians(roll_deg), 0, 0)
    drain(gcs)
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


def download_params(gcs, timeout=10):
    """PARAM_REQUEST_LIST until every index arrived: {index: (name, value)}, count."""
    gcs.mav.param_request_list_send(SYS, COMP)
    params, count = {}, None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and (count is None or len(params) < count):
        m = recv(gcs, "PARAM_VALUE", 1)
        if m is None:
            continue
        count = m.param_count
        params[m.param_index] = (m.param_id, m.param_value)
    return params, count


def wait_heartbeat(gcs, timeout=15, cond=lambda m: True):
    """Sends GCS heartbeats (so the vehicle learns us) until it answers with one."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = recv(gcs, "HEARTBEAT", 0.5, cond)
        if hb is not None:
            return hb
    return None
