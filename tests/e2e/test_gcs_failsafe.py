"""The GCS-heartbeat failsafe end to end: with GCS_TIMEOUT_S set, a vehicle whose ground
station stops sending HEARTBEATs holds level within the timeout (even while setpoints keep
arriving), says so, and stays in STABILIZED when the heartbeat comes back until the ground
station asks for OFFBOARD again. Spoofed heartbeats (the vehicle's own system id, or a
sender that is not a GCS) never keep it alive."""

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from mavhelpers import SYS, COMP, arm, quat, recv, send_setpoint, wait_ack  # noqa: E402

TIMEOUT_S = 1.0
OFFBOARD, STABILIZED = 6, 7  # PX4 custom main modes (bits 16..23)


def fly(gcs, spoofers, seconds, heartbeat, until=None):
    """Streams a 20° roll setpoint at 20 Hz for up to `seconds`, a GCS heartbeat at 4 Hz
    when `heartbeat`, and spoofed heartbeats always; returns the first message `until`
    accepts (or None)."""
    q = quat(math.radians(20), 0, 0)
    deadline = time.monotonic() + seconds
    next_sp = next_hb = 0.0
    while time.monotonic() < deadline:
        now = time.monotonic()
        if now >= next_sp:
            send_setpoint(gcs, q)
            next_sp = now + 0.05
        if now >= next_hb:
            if heartbeat:
                gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            for s, kind in spoofers:
                s.mav.heartbeat_send(kind, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            next_hb = now + 0.25
        m = gcs.recv_match(blocking=True, timeout=0.02)
        if m is not None and m.get_srcSystem() == SYS and until is not None and until(m):
            return m
    return None


def test_gcs_heartbeat_loss_levels_ignores_spoofs_and_recovers_without_flapping(vehicle):
    gcs, ap = vehicle["gcs"], vehicle["autopilot"]
    host, port = ap.addr("gcs")
    # The vehicle's own system id claiming to be a GCS, and a non-GCS sender.
    spoofers = [
        (mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=SYS, source_component=190),
         mav.MAV_TYPE_GCS),
        (mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=77, source_component=1),
         mav.MAV_TYPE_QUADROTOR),
    ]
    try:
        assert recv(gcs, "HEARTBEAT", 10) is not None
        gcs.mav.param_set_send(SYS, COMP, b"GCS_TIMEOUT_S", TIMEOUT_S, mav.MAV_PARAM_TYPE_REAL32)
        assert recv(gcs, "PARAM_VALUE", 3, lambda m: m.param_id == "GCS_TIMEOUT_S")
        assert arm(gcs)
        rolled = fly(gcs, spoofers, 8, True,
                     lambda m: m.get_type() == "ATTITUDE" and abs(math.degrees(m.roll) - 20) < 2)
        assert rolled is not None, "did not reach the 20° setpoint with the GCS alive"

        # Trigger: the GCS heartbeat stops (setpoints and spoofs go on).
        stopped = time.monotonic()
        lost = fly(gcs, spoofers, TIMEOUT_S + 2, False,
                   lambda m: m.get_type() == "STATUSTEXT" and "GCS heartbeat lost" in m.text)
        assert lost is not None, "no GCS-loss STATUSTEXT: a spoof kept it alive?"
        assert lost.severity == mav.MAV_SEVERITY_CRITICAL
        # Within its time: the timeout plus one 4 Hz heartbeat period and scheduling slack.
        assert time.monotonic() - stopped < TIMEOUT_S + 0.5
        hb = recv(gcs, "HEARTBEAT", 2)
        assert hb is not None and hb.custom_mode >> 16 == STABILIZED
        assert hb.system_status == mav.MAV_STATE_CRITICAL
        # Action: level, although the 20° setpoints keep coming.
        level = fly(gcs, spoofers, 6, False,
                    lambda m: m.get_type() == "ATTITUDE" and abs(math.degrees(m.roll)) < 2)
        assert level is not None, "did not level after losing the GCS"

        # Recovery: the heartbeat is back; the vehicle says so and stays STABILIZED (no flap).
        back = fly(gcs, spoofers, 3, True,
                   lambda m: m.get_type() == "STATUSTEXT" and "GCS heartbeat regained" in m.text)
        assert back is not None
        flapped = fly(gcs, spoofers, 1.5, True,
                      lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode >> 16 != STABILIZED)
        assert flapped is None, "left STABILIZED without being asked"
        # The operator takes OFFBOARD again and the setpoints fly it.
        gcs.mav.command_long_send(SYS, COMP, mav.MAV_CMD_DO_SET_MODE, 0,
                                  mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, OFFBOARD, 0, 0, 0, 0, 0)
        ack = wait_ack(gcs, mav.MAV_CMD_DO_SET_MODE)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
        rolled = fly(gcs, spoofers, 8, True,
                     lambda m: m.get_type() == "ATTITUDE" and abs(math.degrees(m.roll) - 20) < 2)
        assert rolled is not None, "did not fly the setpoints again in OFFBOARD"
    finally:
        for s, _ in spoofers:
            s.close()
