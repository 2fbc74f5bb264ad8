//! `tern sim` as a user runs it: the real binary, real files, exit codes and output.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn tern(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tern"))
        .args(args)
        .output()
        .expect("run tern")
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A scratch directory unique to this test process.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tern-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// paper-1 shortened to 2 s with 200 particles: quick but the real pipeline.
fn short_scenario(dir: &Path, edit: impl Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("sitl/scenarios/paper-1.toml")).unwrap();
    let text = text
        .replace("duration_s = 20.0", "duration_s = 2.0")
        .replace("particles = 1000", "particles = 200");
    let p = dir.join("scn.toml");
    std::fs::write(&p, edit(text)).unwrap();
    p
}

#[test]
fn bad_scenario_files_exit_2_name_the_file_and_field_and_print_nothing() {
    let dir = scratch("bad");
    type Edit = fn(String) -> String;
    let cases: [(&str, Edit, &str); 6] = [
        (
            "unknown key",
            |t| t.replace("[autopilot]\n", "[autopilot]\nwobble = 3\n"),
            "wobble",
        ),
        (
            "negative inertia",
            |t| t + "\n[plant]\ninertia_kg_m2 = [5.9e-3, 5.9e-3, -1.16e-3]\n",
            "plant.inertia_kg_m2[2]",
        ),
        (
            "NaN",
            |t| t.replace("variance = 0.02", "variance = nan"),
            "noise.external.variance",
        ),
        (
            "zero particles",
            |t| t.replace("particles = 200", "particles = 0"),
            "autopilot.pf.particles",
        ),
        (
            "sensor above physics",
            |t| t.replace("sensor_hz = 10 ", "sensor_hz = 2000 "),
            "sensor_hz",
        ),
        ("not TOML", |_| "name = [unclosed".to_string(), "scn.toml"),
    ];
    for (what, edit, field) in cases {
        let p = short_scenario(&dir, edit);
        let out = tern(&["sim", "--scenario", p.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{what}: {err}");
        assert!(out.stdout.is_empty(), "{what}: printed {:?}", out.stdout);
        assert!(err.contains(p.to_str().unwrap()), "{what}: {err}");
        assert!(err.contains(field), "{what}: {err}");
    }
    // A missing file and a bad override are bad input too.
    let out = tern(&["sim", "--scenario", "/nonexistent/x.toml"]);
    assert_eq!(out.status.code(), Some(2));
    let p = short_scenario(&dir, |t| t);
    let out = tern(&["sim", "--scenario", p.to_str().unwrap(), "--particles", "0"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("autopilot.pf.particles"));
    assert!(out.stdout.is_empty());
}

#[test]
fn json_has_the_documented_shape_and_is_byte_for_byte_repeatable() {
    let dir = scratch("json");
    let p = short_scenario(&dir, |t| t);
    let args = [
        "sim",
        "--scenario",
        p.to_str().unwrap(),
        "--seed",
        "4",
        "--seeds",
        "3",
        "--json",
    ];
    let a = tern(&args);
    assert!(a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    let b = tern(&args);
    assert_eq!(a.stdout, b.stdout, "same seed, same bytes");
    let v: serde_json::Value = serde_json::from_slice(&a.stdout).unwrap();
    assert_eq!(v["scenario"], "paper-1");
    assert_eq!(v["seeds"], 3);
    assert_eq!(v["seed"], 4);
    assert_eq!(v["sensor_hz"], 10);
    assert_eq!(v["estimator"], "pf");
    assert_eq!(v["particles"], 200);
    for group in ["noise", "estimate", "tracking"] {
        for key in ["std_rad", "snr_db", "max_abs_rad"] {
            let arr = v[group][key]
                .as_array()
                .unwrap_or_else(|| panic!("{group}.{key}"));
            assert_eq!(arr.len(), 3);
            assert!(arr.iter().all(|x| x.as_f64().is_some_and(f64::is_finite)));
        }
    }
    for group in ["noise", "method"] {
        assert_eq!(v["paper"][group]["std_rad"].as_array().unwrap().len(), 3);
    }
    // The filter beats the raw noise even on this short run.
    let est = v["estimate"]["std_rad"][0].as_f64().unwrap();
    let noise = v["noise"]["std_rad"][0].as_f64().unwrap();
    assert!(est < noise / 2.0, "{est} vs {noise}");
    // Each seed alone: the steady state's mean over them and its 95 % interval (Student t,
    // two degrees of freedom: t = 4.303) are the summary's.
    let alone: Vec<serde_json::Value> = ["4", "5", "6"]
        .iter()
        .map(|seed| {
            let o = tern(&[
                "sim",
                "--scenario",
                p.to_str().unwrap(),
                "--seed",
                seed,
                "--json",
            ]);
            assert!(o.status.success());
            serde_json::from_slice(&o.stdout).unwrap()
        })
        .collect();
    assert_ne!(alone[0], alone[1], "another seed, other numbers");
    for k in 0..3 {
        let ss: Vec<f64> = alone
            .iter()
            .map(|v| v["steady_state_rad"][k].as_f64().unwrap())
            .collect();
        let mean = ss.iter().sum::<f64>() / 3.0;
        let sd = (ss.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 2.0).sqrt();
        let half = v["steady_state_ci95_rad"][k].as_f64().unwrap();
        assert!((v["steady_state_rad"][k].as_f64().unwrap() - mean).abs() < 1e-12);
        assert!(
            (half - 4.303 * sd / 3f64.sqrt()).abs() < 1e-3 * half,
            "{half} vs {sd}"
        );
        assert_eq!(
            alone[0]["steady_state_ci95_rad"][k], 0.0,
            "one seed, no interval"
        );
    }
}

#[test]
fn tables_and_csv() {
    let dir = scratch("csv");
    let p = short_scenario(&dir, |t| t);
    let csv = dir.join("run.csv");
    let out = tern(&[
        "sim",
        "--scenario",
        p.to_str().unwrap(),
        "--estimator",
        "raw",
        "--sensor-hz",
        "50",
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for t in [
        "Table 8.2",
        "Table 8.3",
        "Table 8.4",
        "(paper)",
        "sensor 50 Hz",
        "raw",
    ] {
        assert!(text.contains(t), "missing {t}:\n{text}");
    }
    let rows = std::fs::read_to_string(&csv).unwrap();
    let lines: Vec<&str> = rows.lines().collect();
    // header + 2 s × 250 Hz control steps
    assert_eq!(lines.len(), 1 + 500);
    let cols = lines[0].split(',').count();
    assert!(lines.iter().all(|l| l.split(',').count() == cols));
    // A measurement every 5 control steps at 50 Hz, empty cells otherwise.
    assert!(!lines[1].split(',').nth(7).unwrap().is_empty());
    assert!(lines[2].split(',').nth(7).unwrap().is_empty());
}

#[test]
fn compare_shards_merge_into_the_full_sweep_and_refuse_an_incomplete_one() {
    let dir = scratch("compare");
    let scn = short_scenario(&dir, |t| t);
    let scn = scn.to_str().unwrap();
    let common = [
        "compare",
        "--scenario",
        scn,
        "--estimators",
        "pf,ekf,ekf_gated",
        "--controllers",
        "fl_lqr,lqr_hover",
        "--noise",
        "gaussian,outliers",
        "--matched",
        "--seeds",
        "3",
    ];
    let full = tern(
        &[
            &common[..],
            &["--json", dir.join("full.json").to_str().unwrap()],
        ]
        .concat(),
    );
    assert!(
        full.status.success(),
        "{}",
        String::from_utf8_lossy(&full.stderr)
    );
    let text = String::from_utf8(full.stdout).unwrap();
    // 3 estimators × 2 controllers × 2 noise families, one row each; then, with more than
    // one controller, the same cells against each controller's own noise-free flight.
    let (table, own) = text
        .split_once("Each controller against its own noise-free flight")
        .expect("the controllers' table");
    for t in [table, own] {
        assert_eq!(
            t.lines().filter(|l| l.starts_with("| paper-1 |")).count(),
            12
        );
    }
    let mut shards = Vec::new();
    for k in 0..3 {
        let out = dir.join(format!("shard{k}.json"));
        let r = tern(
            &[
                &common[..],
                &["--shard", &format!("{k}/3"), "--out", out.to_str().unwrap()],
            ]
            .concat(),
        );
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        shards.push(out.to_str().unwrap().to_string());
    }
    let merged_json = dir.join("merged.json");
    let mut args = vec!["compare", "merge"];
    args.extend(shards.iter().map(|s| s.as_str()));
    args.extend(["--json", merged_json.to_str().unwrap()]);
    let merged = tern(&args);
    assert!(
        merged.status.success(),
        "{}",
        String::from_utf8_lossy(&merged.stderr)
    );
    // The same numbers as the unsharded run: every flight is seeded by its cell and seed.
    assert_eq!(String::from_utf8(merged.stdout).unwrap(), text);
    assert_eq!(
        std::fs::read_to_string(&merged_json).unwrap(),
        std::fs::read_to_string(dir.join("full.json")).unwrap()
    );
    // A folder of shard-*.json files (what a container without a shell merges): the same.
    let folder = dir.join("results");
    std::fs::create_dir_all(&folder).unwrap();
    for (k, f) in shards.iter().enumerate() {
        std::fs::copy(f, folder.join(format!("shard-{k}.json"))).unwrap();
    }
    std::fs::write(folder.join("table.md"), "not a shard").unwrap();
    let r = tern(&["compare", "merge", folder.to_str().unwrap()]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert_eq!(String::from_utf8(r.stdout).unwrap(), text);
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let r = tern(&["compare", "merge", empty.to_str().unwrap()]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("no shard-*.json files"));
    // A shard missing: refused, exit 2, the one missing named.
    let r = tern(&["compare", "merge", &shards[0], &shards[2]]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("shard 1/3 absent"));
}

#[test]
fn figures_are_written_as_png_and_svg() {
    let dir = scratch("plot");
    let scn = short_scenario(&dir, |t| t);
    let figs = dir.join("figs");
    let r = tern(&[
        "sim",
        "--scenario",
        scn.to_str().unwrap(),
        "--plot",
        figs.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    for (name, legend) in [
        ("paper-1-response", "ideal response"),
        ("paper-1-error", "estimate error"),
    ] {
        let png = std::fs::read(figs.join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}.png is a PNG");
        let svg = std::fs::read_to_string(figs.join(format!("{name}.svg"))).unwrap();
        assert!(svg.contains("<svg") && svg.contains(legend), "{name}.svg");
    }
    let r = tern(&[
        "compare",
        "--scenario",
        scn.to_str().unwrap(),
        "--estimators",
        "pf,ekf",
        "--seeds",
        "2",
        "--plot",
        figs.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let svg = std::fs::read_to_string(figs.join("compare-estimate.svg")).unwrap();
    assert!(svg.contains("ekf") && svg.contains("pf"));
    assert!(figs.join("compare-tracking.png").exists());
}

#[test]
fn sensor_set_and_disturbance_keys_are_validated_by_field() {
    let dir = scratch("robust-keys");
    type Edit = fn(String) -> String;
    let cases: [(&str, Edit, &str); 11] = [
        (
            "NaN gyro bias",
            |t| t + "\n[noise]\ngyro_bias_rad_s = [0.0, 0.0, nan]\n",
            "noise.gyro_bias_rad_s[2]",
        ),
        (
            "gyro bias beyond any gyro",
            |t| t + "\n[noise]\ngyro_bias_rad_s = [2.0, 0.0, 0.0]\n",
            "noise.gyro_bias_rad_s[0]",
        ),
        (
            "gyro bias of two axes",
            |t| t + "\n[noise]\ngyro_bias_rad_s = [0.01, 0.01]\n",
            "gyro_bias_rad_s",
        ),
        (
            "NaN torque",
            |t| t + "\n[disturbance]\ntorque_nm = [0.02, nan, 0.0]\n",
            "disturbance.torque_nm[1]",
        ),
        (
            "huge torque",
            |t| t + "\n[disturbance]\ntorque_nm = [1e300, 0.0, 0.0]\n",
            "disturbance.torque_nm[0]",
        ),
        (
            "negative start",
            |t| t + "\n[disturbance]\ntorque_nm = [0.02, 0.0, 0.0]\nfrom_s = -1.0\n",
            "disturbance.from_s",
        ),
        (
            "unknown disturbance key",
            |t| t + "\n[disturbance]\nforce_n = 1.0\n",
            "force_n",
        ),
        (
            "NaN inertia spread",
            |t| t + "\n[autopilot.torque_bias]\ninertia_std = nan\n",
            "autopilot.torque_bias.inertia_std",
        ),
        (
            "inertia spread beyond a share",
            |t| t + "\n[autopilot.torque_bias]\ninertia_std = 1.5\n",
            "autopilot.torque_bias.inertia_std",
        ),
        (
            "negative EKF inertia walk",
            |t| t + "\n[autopilot.ekf]\ninertia_process_1_s = -1e-5\n",
            "autopilot.ekf.inertia_process_1_s",
        ),
        (
            "unknown sensor set",
            |t| t.replace("rates = \"none\"", "rates = \"lidar\""),
            "sensor.rates",
        ),
    ];
    for (what, edit, field) in cases {
        let p = short_scenario(&dir, edit);
        for cmd in ["sim", "bound"] {
            let out = tern(&[cmd, "--scenario", p.to_str().unwrap()]);
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{cmd} {what}: {err}");
            assert!(out.stdout.is_empty(), "{cmd} {what}");
            assert!(err.contains(field), "{cmd} {what}: {err}");
        }
    }
}

#[test]
fn bound_prints_the_bound_the_tables_and_json_carry() {
    let dir = scratch("bound");
    let p = short_scenario(&dir, |t| t);
    let out = tern(&["bound", "--scenario", p.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let b: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(b["rates"], "none");
    assert_eq!(b["first_sample"], 2);
    // 2 s at 10 Hz, from the second sample.
    assert_eq!(b["samples"], 19);
    let info = b["angle_information"][1].as_f64().unwrap();
    assert!((info * 0.03 - 1.0).abs() < 1e-3, "{info}");
    let sim = tern(&["sim", "--scenario", p.to_str().unwrap(), "--json"]);
    let s: serde_json::Value = serde_json::from_slice(&sim.stdout).unwrap();
    assert_eq!(s["bound"]["rms_rad"], b["bound"]["rms_rad"]);
    for k in 0..3 {
        let rms = s["estimate"]["rms_rad"][k].as_f64().unwrap();
        let bound = b["bound"]["rms_rad"][k].as_f64().unwrap();
        let eff = s["efficiency"][k].as_f64().unwrap();
        assert!((eff - rms / bound).abs() < 1e-12);
        assert!(
            bound > 0.0 && bound < 0.17,
            "one sample's σ bounds it above: {bound}"
        );
    }
    let text = tern(&["sim", "--scenario", p.to_str().unwrap()]);
    let t = String::from_utf8_lossy(&text.stdout);
    assert!(
        t.contains("Bound (CRLB)") && t.contains("Tern / bound"),
        "{t}"
    );
}

/// Every file argument is read with a bound: an endless file is refused with exit 2 and a
/// message, not read until memory runs out.
#[test]
fn endless_files_are_refused_with_exit_2() {
    for args in [
        &["sim", "--scenario", "/dev/zero"][..],
        &["bound", "--scenario", "/dev/zero"],
        &["report", "/dev/zero"],
        &["step", "--steps", "/dev/zero"],
        &["compare", "merge", "/dev/zero"],
    ] {
        let out = tern(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains("larger than"), "{args:?}: {err}");
    }
}

/// `tern step` refuses a schedule it could not fly as written, before it connects to
/// anything (exit 2, the reason named).
#[test]
fn step_refuses_bad_schedules_before_connecting() {
    let dir = scratch("step");
    let file = |name: &str, body: &str| {
        let p = dir.join(name);
        std::fs::write(&p, body).unwrap();
        p.display().to_string()
    };
    let nan = file("nan.toml", "[[step]]\nt_s = nan\nroll_deg = 10\n");
    let back = file(
        "back.toml",
        "[[step]]\nt_s = 2\nroll_deg = 10\n[[step]]\nt_s = 1\nroll_deg = 5\n",
    );
    let neg = file("neg.toml", "[[step]]\nt_s = -1\nroll_deg = 10\n");
    let inf = file("inf.toml", "[[step]]\nt_s = 1\nroll_deg = inf\n");
    // A port nothing listens on: a refusal must come before any attempt to reach it.
    let connect = "udpout:127.0.0.1:9";
    for (args, why) in [
        (vec!["--steps", &nan], "step time"),
        (vec!["--steps", &back], "increase"),
        (vec!["--steps", &neg], "step time"),
        (vec!["--steps", &inf], "roll"),
        (vec!["--at", "1:roll=10", "--duration", "nan"], "--duration"),
        (vec!["--at", "3:roll=10", "--duration", "2"], "--duration"),
        (vec!["--at", "1:roll=10", "--rate-hz", "1"], "--rate-hz"),
        (vec!["--at", "2:roll=10", "--at", "1:roll=5"], "increase"),
    ] {
        let mut a = vec!["step", "--connect", connect];
        a.extend(args.iter().copied());
        let out = tern(&a);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{a:?}: {err}");
        assert!(err.contains(why), "{a:?}: {err}");
    }
    // clap refuses an out-of-range --at itself (exit 2).
    let out = tern(&["step", "--connect", connect, "--at", "1:roll=1e6"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("roll must be in"));
}

/// Smaller refusals that must name what is wrong: a table without its `family`, a flight
/// too short to hold two samples (its value written as given, not as 300 zeros).
#[test]
fn refusals_name_the_table_and_field() {
    let dir = scratch("names");
    type Edit = fn(String) -> String;
    let cases: [(&str, Edit, &str); 2] = [
        (
            "family",
            |t| {
                t.replace(
                    "[noise.external]\nfamily = \"gaussian\"\n",
                    "[noise.external]\n",
                )
            },
            "noise.external.family",
        ),
        (
            "duration",
            |t| t.replace("duration_s = 2.0", "duration_s = 1e-300"),
            "duration_s",
        ),
    ];
    for (what, edit, field) in cases {
        let p = short_scenario(&dir, edit);
        let out = tern(&["sim", "--scenario", p.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{what}: {err}");
        assert!(err.contains(&format!("field `{field}`")), "{what}: {err}");
        assert!(
            !err.contains("0.000000000"),
            "{what}: a number written out in full: {err}"
        );
    }
}

/// A log with non-finite angles: they are left out and said so, and no NaN reaches the
/// report.
#[test]
fn report_leaves_out_non_finite_samples() {
    use tern_link::{codec, convert, tlog::TlogWriter, PLANT_SYSID};
    let dir = scratch("non-finite");
    let scn = short_scenario(&dir, |t| t);
    let log = dir.join("f.tlog");
    let out = tern(&[
        "sim",
        "--scenario",
        scn.to_str().unwrap(),
        "--tlog",
        log.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let mut bytes = std::fs::read(&log).unwrap();
    let mut w = TlogWriter::new(&mut bytes);
    for k in 0..5u32 {
        let m = convert::attitude(3_000 + k * 100, [f64::NAN, 0.1, f64::INFINITY], [0.0; 3]);
        w.frame(u64::from(k), &codec::encode(PLANT_SYSID, 1, k as u8, &m))
            .unwrap();
    }
    std::fs::write(&log, &bytes).unwrap();
    let out = tern(&["report", log.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("5 messages with a non-finite angle left out"),
        "{stderr}"
    );
    assert!(!stdout.to_lowercase().contains("nan"), "{stdout}");
}

/// A log says what it is: `tern report` names the scenario, seed and sensor rate a log was
/// flown with (and scores it under that seed), the log's HEARTBEAT is the daemon's, and a
/// log that does not name its flight says so.
#[test]
fn report_names_the_flight_a_log_holds() {
    use tern_link::MavMessage;
    let dir = scratch("flight-info");
    let scn = short_scenario(&dir, |t| t);
    let log = dir.join("f.tlog");
    let out = tern(&[
        "sim",
        "--scenario",
        scn.to_str().unwrap(),
        "--seed",
        "7",
        "--tlog",
        log.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = tern(&[
        "report",
        log.to_str().unwrap(),
        "--scenario",
        scn.to_str().unwrap(),
        "--json",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("seed 7, sensors at 10 Hz"), "{stderr}");
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["seed"], 7, "{json}");
    let entries = tern_link::tlog::read(&std::fs::read(&log).unwrap());
    let hb = entries
        .iter()
        .find_map(|e| match &e.message {
            MavMessage::HEARTBEAT(h) => Some(h.clone()),
            _ => None,
        })
        .unwrap();
    assert_eq!(format!("{:?}", hb.autopilot), "MAV_AUTOPILOT_PX4");
    assert_eq!(
        hb.custom_mode,
        6 << 16,
        "OFFBOARD, as the daemon reports it"
    );
    assert_eq!(
        hb.base_mode.bits(),
        153,
        "the daemon's armed OFFBOARD base mode"
    );
    // The same log without its header: unknown, said so.
    let bytes = std::fs::read(&log).unwrap();
    let stripped = dir.join("stripped.tlog");
    let first = 8 + codec_len(&bytes[8..]);
    std::fs::write(&stripped, &bytes[first..]).unwrap();
    let out = tern(&["report", stripped.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("seed and sensor rate unknown"), "{stderr}");
}

/// The length of the MAVLink 2 frame at the start of `b` (signed or not).
fn codec_len(b: &[u8]) -> usize {
    assert_eq!(b[0], 0xFD);
    12 + usize::from(b[1]) + if b[2] & 1 == 1 { 13 } else { 0 }
}

/// Where stderr is not a terminal (a batch job's log), a long run says how far it is in
/// lines of its own (here every item: the interval set to 0), stdout stays the result alone,
/// and `--quiet` says nothing.
#[test]
fn a_run_in_a_log_reports_progress_in_lines_and_quiet_silences_it() {
    let dir = scratch("progress");
    let scn = short_scenario(&dir, |t| t);
    let run = |quiet: bool| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_tern"));
        c.args(["sim", "--scenario", scn.to_str().unwrap(), "--seeds", "4"])
            .env("TERN_PROGRESS_EVERY_S", "0");
        if quiet {
            c.arg("--quiet");
        }
        c.output().unwrap()
    };
    let loud = run(false);
    let quiet = run(true);
    assert!(loud.status.success() && quiet.status.success());
    let err = String::from_utf8_lossy(&loud.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| l.contains(" seeds, ")).collect();
    assert_eq!(lines.len(), 3, "one line per seed but the last: {err}");
    assert!(
        lines[0].starts_with("paper-1: 1/4 seeds, ") && lines[0].ends_with(" s left"),
        "{err}"
    );
    assert!(!String::from_utf8_lossy(&quiet.stderr).contains(" seeds, "));
    assert_eq!(loud.stdout, quiet.stdout, "stdout is the result alone");
}
