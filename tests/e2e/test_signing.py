"""MAVLink 2 signing on the GCS link, with pymavlink as the client: the matrix of valid,
bad signature, unsigned, replayed, stale new stream, other link id, and after a restart."""

import hashlib
import math
import os
import socket
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from conftest import BIN, SCENARIO, Daemon  # noqa: E402
from mavhelpers import COMP, SYS, quat, recv  # noqa: E402

PASSPHRASE = "tern signing test"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()
EPOCH_2015 = 1420070400


def now_stamp():
    return int((time.time() - EPOCH_2015) * 100_000)


def crafted(roll_deg, key=KEY, link_id=7, timestamp=None, signed=True):
    """A SET_ATTITUDE_TARGET datagram built outside any connection."""
    m = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    if signed:
        m.signing.secret_key = key
        m.signing.sign_outgoing = True
        m.signing.link_id = link_id
        m.signing.timestamp = now_stamp() if timestamp is None else timestamp
    msg = m.set_attitude_target_encode(0, SYS, COMP, 0b0000_0111, quat(math.radians(roll_deg), 0, 0),
                                       0, 0, 0, 0.5)
    return msg.pack(m)


def target_roll(gcs, timeout=3):
    """The roll of the next ATTITUDE_TARGET the (signature-checking) client accepts."""
    m = recv(gcs, "ATTITUDE_TARGET", timeout)
    assert m is not None, "no (validly signed) ATTITUDE_TARGET"
    w, x, y, z = m.q
    return math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))


def settle(gcs, want, timeout=3):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if abs(target_roll(gcs) - want) < 0.01:
            return True
    return False


def start_autopilot(state, gcs_port):
    return Daemon([
        str(BIN / "tern-autopilot"), "--scenario", str(SCENARIO), "--mode", "realtime",
        "--plant", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0",
        "--gcs-peer", f"udpout:127.0.0.1:{gcs_port}",
        "--signing-passphrase", PASSPHRASE, "--signing-state", str(state),
    ])


def signed_client():
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    gcs.setup_signing(KEY, sign_outgoing=True, allow_unsigned_callback=None, link_id=1)
    return gcs, gcs.port.getsockname()[1]


@pytest.fixture
def signed(tmp_path):
    gcs, port = signed_client()
    ap = start_autopilot(tmp_path / "signing.json", port)
    try:
        yield {"gcs": gcs, "ap": ap, "state": tmp_path / "signing.json", "port": port}
    finally:
        ap.stop()
        gcs.close()


def test_the_signing_matrix(signed):
    gcs, ap = signed["gcs"], signed["ap"]
    host, port = ap.addr("gcs")
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # Valid: the signed client is obeyed, and accepts the vehicle's signed telemetry.
    assert recv(gcs, "HEARTBEAT", 5) is not None, "no validly signed heartbeat"
    gcs.mav.set_attitude_target_send(0, SYS, COMP, 0b0000_0111, quat(math.radians(10), 0, 0), 0, 0, 0, 0.5)
    assert settle(gcs, 10.0)
    # Bad signature, unsigned: not applied.
    raw.sendto(crafted(-30, key=b"\x01" * 32), (host, port))
    raw.sendto(crafted(-30, signed=False), (host, port))
    unsigned_arm = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    raw.sendto(unsigned_arm.command_long_encode(SYS, COMP, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                1, 21196, 0, 0, 0, 0, 0).pack(unsigned_arm), (host, port))
    assert not settle(gcs, -30.0, 1.0)
    hb = recv(gcs, "HEARTBEAT", 3)
    assert hb is not None and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, "unsigned arm applied"
    # A fresh signed stream on another link id is accepted; its replay is not.
    pkt = crafted(20, link_id=7)
    raw.sendto(pkt, (host, port))
    assert settle(gcs, 20.0)
    gcs.mav.set_attitude_target_send(0, SYS, COMP, 0b0000_0111, quat(math.radians(10), 0, 0), 0, 0, 0, 0.5)
    assert settle(gcs, 10.0)
    raw.sendto(pkt, (host, port))
    assert not settle(gcs, 20.0, 1.0), "replay applied"
    # A new stream more than a minute behind is refused.
    raw.sendto(crafted(-15, link_id=9, timestamp=now_stamp() - 2 * 60 * 100_000), (host, port))
    assert not settle(gcs, -15.0, 1.0), "stale stream applied"
    # Other link id, fresh: another stream, accepted.
    raw.sendto(crafted(5, link_id=11), (host, port))
    assert settle(gcs, 5.0)
    # SETUP_SIGNING over the network is refused.
    gcs.mav.setup_signing_send(SYS, COMP, b"\x00" * 32, 0)
    txt = recv(gcs, "STATUSTEXT", 3, lambda m: "SETUP_SIGNING refused" in m.text)
    assert txt is not None
    # The refusals are counted and visible.
    rej = recv(gcs, "NAMED_VALUE_FLOAT", 3, lambda m: m.name == "RX_REJECT" and m.value >= 5)
    assert rej is not None


def test_a_restart_cannot_be_replayed_into(signed):
    gcs, ap = signed["gcs"], signed["ap"]
    host, port = ap.addr("gcs")
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    assert recv(gcs, "HEARTBEAT", 5) is not None
    pkt = crafted(12, link_id=21)
    raw.sendto(pkt, (host, port))
    assert settle(gcs, 12.0)
    ap.stop()  # SIGTERM: the signing state is written on the way out
    assert signed["state"].exists()
    gcs.close()

    def after(gcs2, addr):
        # Frames of that stream newer than the restore margin (2 s) are accepted.
        raw.sendto(crafted(-7, link_id=21, timestamp=now_stamp() + 300_000), addr)
        assert settle(gcs2, -7.0)

    replay_into_a_restart(signed["state"], raw, pkt, 12.0, after)


def replay_into_a_restart(state, raw, pkt, roll_deg, then=lambda gcs, addr: None):
    """Starts the autopilot again on `state`, replays `pkt` (a setpoint of `roll_deg`) into
    it and checks it is refused; `then(gcs, addr)` checks more on the new process."""
    gcs2, port2 = signed_client()
    ap2 = start_autopilot(state, port2)
    try:
        addr = ap2.addr("gcs")
        assert recv(gcs2, "HEARTBEAT", 5) is not None
        raw.sendto(pkt, addr)
        assert not settle(gcs2, roll_deg, 1.0), "a frame applied before the restart was replayed"
        then(gcs2, addr)
    finally:
        ap2.stop()
        gcs2.close()


def test_a_kill_within_the_first_second_cannot_be_replayed_into(signed):
    """kill -9 right after a new stream's first frame was applied (before any periodic save
    of the signing state): the frame's timestamp was on disk before it was acted on, so its
    replay into the restarted process is refused."""
    gcs, ap = signed["gcs"], signed["ap"]
    host, port = ap.addr("gcs")
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    assert recv(gcs, "HEARTBEAT", 5) is not None
    pkt = crafted(14, link_id=33)
    raw.sendto(pkt, (host, port))
    assert settle(gcs, 14.0)
    ap.proc.kill()  # SIGKILL: nothing is written on the way out
    ap.proc.wait(timeout=5)
    gcs.close()
    replay_into_a_restart(signed["state"], raw, pkt, 14.0)
