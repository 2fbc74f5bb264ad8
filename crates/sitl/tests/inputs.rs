//! The daemons' file arguments as a careless user gives them: refused at start with exit
//! code 2 (what the user gave is wrong) and a message, never read without bound.

use std::process::Command;

fn autopilot(extra: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_tern-autopilot"))
        .args(["--plant", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0"])
        .args(extra)
        .output()
        .expect("run tern-autopilot");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn endless_or_malformed_files_exit_2() {
    let dir = std::env::temp_dir().join(format!("tern-inputs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad_params = dir.join("bad.params");
    std::fs::write(&bad_params, "garbage = [").unwrap();
    let bad_state = dir.join("bad.state");
    std::fs::write(&bad_state, "{ not json").unwrap();
    let bad_params = bad_params.display().to_string();
    let bad_state = bad_state.display().to_string();
    for (args, why) in [
        (vec!["--params", "/dev/zero"], "larger than"),
        (vec!["--signing-key", "/dev/zero"], "larger than"),
        (
            vec!["--signing-passphrase", "x", "--signing-state", "/dev/zero"],
            "larger than",
        ),
        (vec!["--scenario", "/dev/zero"], "larger than"),
        (vec!["--params", &bad_params], "bad.params"),
        (
            vec!["--signing-passphrase", "x", "--signing-state", &bad_state],
            "bad.state",
        ),
    ] {
        let (code, err) = autopilot(&args);
        assert_eq!(code, Some(2), "{args:?}: {err}");
        assert!(err.contains(why), "{args:?}: {err}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_tern-plant"))
        .args(["--scenario", "/dev/zero"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("larger than"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn fleet_and_speed_arguments_out_of_range_exit_2_naming_the_argument() {
    for bin in [
        env!("CARGO_BIN_EXE_tern-autopilot"),
        env!("CARGO_BIN_EXE_tern-plant"),
    ] {
        for (args, named) in [
            (vec!["--instance", "249"], "--instance"),
            (vec!["--instance=-1"], "--instance"),
            (vec!["--sysid", "0"], "--sysid"),
            (vec!["--sysid", "255"], "--sysid"),
            (vec!["--speed", "0"], "--speed"),
            (vec!["--speed", "nan"], "--speed"),
            (vec!["--speed=-2"], "--speed"),
            (vec!["--speed", "1e3"], "--speed"),
        ] {
            let out = Command::new(bin).args(&args).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{bin} {args:?}: {err}");
            assert!(err.contains(named), "{bin} {args:?}: {err}");
            assert!(out.stdout.is_empty(), "{bin} {args:?} started");
        }
    }
}
