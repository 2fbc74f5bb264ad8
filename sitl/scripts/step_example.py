#!/usr/bin/env python3
"""Connect to a Tern vehicle (or any MAVLink vehicle), arm, command a roll step and print
the response.

    python3 sitl/scripts/step_example.py --connect udpin:0.0.0.0:14550 --roll 20

Tern's autopilot streams to 127.0.0.1:14550 by default, so `udpin:0.0.0.0:14550` hears it;
`udpout:127.0.0.1:18570` talks to its GCS port directly.
"""

import argparse
import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def quat(roll, pitch, yaw):
    """(w, x, y, z), NED to FRD, of ZYX Euler angles in rad."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--connect", default="udpin:0.0.0.0:14550")
    ap.add_argument("--roll", type=float, default=20.0, help="roll step, deg")
    ap.add_argument("--seconds", type=float, default=6.0, help="how long to stream the step")
    a = ap.parse_args()

    m = mavutil.mavlink_connection(a.connect, source_system=255, source_component=190)
    m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = m.wait_heartbeat(timeout=10)
    if hb is None:
        raise SystemExit("no heartbeat")
    print(f"vehicle {m.target_system}: type {hb.type}, custom mode {hb.custom_mode >> 16}")

    for _ in range(20):
        m.mav.command_long_send(m.target_system, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                0, 1, 0, 0, 0, 0, 0, 0)
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
        if ack and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED:
            print("armed")
            break
    else:
        raise SystemExit("arming refused")

    q = quat(math.radians(a.roll), 0.0, 0.0)
    t0 = time.monotonic()
    next_sp, next_print = 0.0, 0.0
    while time.monotonic() - t0 < a.seconds:
        now = time.monotonic() - t0
        if now >= next_sp:  # stream the setpoint at 20 Hz
            m.mav.set_attitude_target_send(0, m.target_system, 1, 0b0000_0111, q, 0, 0, 0, 0.5)
            next_sp = now + 0.05
        att = m.recv_match(type="ATTITUDE", blocking=True, timeout=0.05)
        if att and now >= next_print:
            print(f"t={now:5.2f} s  roll={math.degrees(att.roll):6.2f}°  "
                  f"pitch={math.degrees(att.pitch):6.2f}°  yaw={math.degrees(att.yaw):6.2f}°")
            next_print = now + 0.25
    m.mav.command_long_send(m.target_system, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                            0, 0, 0, 0, 0, 0, 0, 0)


if __name__ == "__main__":
    main()
