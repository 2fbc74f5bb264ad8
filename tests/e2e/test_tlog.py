"""Flight logs: Tern's .tlog files are read by pymavlink (and mavlogdump.py) with the
expected message counts, and `tern report` recomputes from a log the tables `tern sitl`
printed for that flight."""

import json
import math
import os
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from conftest import BIN, ROOT, SCENARIO, Daemon  # noqa: E402
from mavhelpers import SYS, arm, quat, recv, send_setpoint  # noqa: E402

PLANT_SYS = 250


def counts(path):
    log = mavutil.mavlink_connection(str(path))
    c = Counter()
    while True:
        m = log.recv_match()
        if m is None:
            return c
        if m.get_type() != "BAD_DATA":
            c[(m.get_type(), m.get_srcSystem())] += 1


def scenario_samples(path):
    text = Path(path).read_text()
    get = lambda key: float(next(l.split("=")[1].split("#")[0] for l in text.splitlines() if l.startswith(key)))  # noqa: E731
    return int(round(get("duration_s") * get("sensor_hz"))), int(get("duration_s"))


def test_a_sitl_log_has_every_sample_and_reports_the_same_tables(tmp_path):
    tlog = tmp_path / "flight.tlog"
    out = subprocess.run(
        [str(BIN / "tern"), "sitl", "--scenario", str(SCENARIO), "--particles", "100",
         "--tlog", str(tlog), "--json"],
        check=True, capture_output=True, text=True, timeout=300,
    )
    flown = json.loads(out.stdout)
    samples, seconds = scenario_samples(SCENARIO)
    c = counts(tlog)
    assert c[("ATTITUDE", PLANT_SYS)] == samples  # measurements
    assert c[("SIM_STATE", PLANT_SYS)] == samples  # ground truth
    # Estimates: from the observer's start on, which waits for two samples that agree (at
    # most eight).
    assert samples - 8 <= c[("ATTITUDE", SYS)] <= samples - 1
    assert c[("ATTITUDE_TARGET", SYS)] == samples
    assert c[("HEARTBEAT", SYS)] == seconds
    # mavlogdump.py, the tool people reach for, reads it too.
    dump = subprocess.run(
        [sys.executable, str(Path(sys.executable).parent / "mavlogdump.py"), "--types", "SIM_STATE", str(tlog)],
        check=True, capture_output=True, text=True, timeout=60,
    )
    assert sum(1 for l in dump.stdout.splitlines() if "SIM_STATE" in l) == samples
    # `tern report` on the log gives the tables of the flight (to single precision, the
    # log's float32 fields).
    rep = subprocess.run(
        [str(BIN / "tern"), "report", str(tlog), "--scenario", str(SCENARIO), "--json"],
        check=True, capture_output=True, text=True, timeout=60,
    )
    again = json.loads(rep.stdout)
    for table in ("noise", "estimate", "tracking"):
        for key in ("std_rad", "max_abs_rad"):
            for a, b in zip(flown[table][key], again[table][key]):
                assert math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-7), (table, key, a, b)


def test_the_daemon_logs_both_links_and_a_log_without_truth_still_reports(tmp_path):
    tlog = tmp_path / "autopilot.tlog"
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    ap = Daemon([
        str(BIN / "tern-autopilot"), "--scenario", str(SCENARIO), "--mode", "realtime",
        "--plant", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0",
        "--gcs-peer", f"udpout:127.0.0.1:{gcs.port.getsockname()[1]}", "--tlog", str(tlog),
    ])
    host, port = ap.addr("plant")
    plant = Daemon([
        str(BIN / "tern-plant"), "--scenario", str(SCENARIO), "--mode", "realtime", "--forever",
        "--autopilot", f"udpout:{host}:{port}", "--bind", "udpin:127.0.0.1:0",
    ])
    # The ground station records what it receives, as MAVProxy does (pymavlink's own
    # setup_logfile does not log UDP links): time stamp, then the frame as received.
    gcs_log = tmp_path / "gcs.tlog"
    recording = open(gcs_log, "wb")
    gcs.message_hooks.append(
        lambda _, m: m.get_type() != "BAD_DATA"
        and recording.write(struct.pack(">Q", int(time.time() * 1e6)) + m.get_msgbuf())
    )
    try:
        assert recv(gcs, "HEARTBEAT", 10) is not None
        assert arm(gcs)
        q = quat(math.radians(10), 0, 0)
        sent = 0
        # Long enough for the step to rise (the designed loop's time constant is 1 s).
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            send_setpoint(gcs, q)
            sent += 1
            recv(gcs, "ATTITUDE", 0.05)  # paces the 20 Hz stream on the vehicle's replies
    finally:
        plant.stop()
        ap.stop()  # SIGTERM: the log is flushed on the way out
        gcs.close()
    c = counts(tlog)
    assert c[("HEARTBEAT", SYS)] >= 2
    assert c[("ATTITUDE", PLANT_SYS)] >= 30  # 10 Hz samples from the plant, for 4 s and more
    assert c[("HIL_ACTUATOR_CONTROLS", SYS)] >= 250  # 250 Hz outputs to the plant
    assert c[("COMMAND_LONG", 255)] >= 1 and c[("COMMAND_ACK", SYS)] >= 1  # the arming
    assert c[("SET_ATTITUDE_TARGET", 255)] == sent
    rep = subprocess.run(
        [str(BIN / "tern"), "report", str(tlog), "--json"],
        check=True, capture_output=True, text=True, timeout=60,
    )
    # No SIM_STATE on a daemon's links: the report says so, and pairs each plant sample
    # with the estimate the vehicle streamed next.
    report = json.loads(rep.stdout)
    assert report["has_truth"] is False
    assert report["samples"] >= 30
    assert "no ground truth" in rep.stderr
    recording.close()
    # The ground station's own recording has no plant samples: the report judges the
    # estimate against the reference, and finds the 10° roll step.
    rep = subprocess.run(
        [str(BIN / "tern"), "report", str(gcs_log), "--json"],
        check=True, capture_output=True, text=True, timeout=60,
    )
    t = json.loads(rep.stdout)["reference_tracking"]
    assert t["steps"] == 1 and t["attitudes"] > 20
    roll = dict((axis, info) for axis, info in t["first_step"])[0]
    assert roll["rise_time_s"] is not None and roll["rise_time_s"] < 3.5, roll
