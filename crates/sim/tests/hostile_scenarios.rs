//! Arbitrary values in every field of a scenario file: each file is refused with the
//! field named, or flown to the end; never a panic, never a hang. The fields are found by
//! walking a complete scenario (every section written out), so a field added later is
//! covered without touching this test.

use proptest::prelude::*;
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Duration;
use tern_autopilot::EstimatorKind;
use tern_control::ControllerKind;
use tern_model::{NoiseSpec, RateSensor};
use tern_sim::{monte_carlo, Scenario};

/// Complete scenarios, every section and field written out, short and cheap to fly: the
/// paper's, and two that use every other noise family, observer, controller and sensor set.
fn bases() -> Vec<toml::Table> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../sitl/scenarios/paper-1.toml");
    let mut scn = Scenario::load(&p).unwrap();
    scn.duration_s = 0.3;
    scn.autopilot.pf.particles = 64;
    scn.autopilot.model = Some(scn.plant);
    scn.disturbance.torque_nm = [0.001, 0.0, 0.0];
    let mut a = scn.clone();
    a.noise.external = NoiseSpec::Uniform { variance: 0.02 };
    a.noise.internal = NoiseSpec::StudentT {
        variance: 0.01,
        dof: 4.0,
    };
    a.noise.gyro = NoiseSpec::Outliers {
        variance: 1e-4,
        probability: 0.1,
        half_width: 1.0,
    };
    a.autopilot.pf.angle_likelihood = NoiseSpec::StudentT {
        variance: 0.03,
        dof: 5.0,
    };
    a.autopilot.estimator = EstimatorKind::EkfGated;
    a.autopilot.controller = ControllerKind::Pid;
    a.autopilot.torque_bias.enabled = true;
    a.sensor.rates = RateSensor::Gyro;
    let mut b = scn.clone();
    b.noise.external = NoiseSpec::Outliers {
        variance: 0.02,
        probability: 0.2,
        half_width: 3.0,
    };
    b.autopilot.pf.angle_likelihood = NoiseSpec::Uniform { variance: 0.03 };
    b.autopilot.estimator = EstimatorKind::Ekf;
    b.autopilot.controller = ControllerKind::LqrHover;
    let mut c = scn.clone();
    c.autopilot.pf.angle_likelihood = NoiseSpec::gaussian(0.03);
    c.autopilot.estimator = EstimatorKind::Raw;
    [scn, a, b, c]
        .iter()
        .map(|s| toml::Table::try_from(s).unwrap())
        .collect()
}

/// Calls `visit` with the dotted path (array elements as `key[i]`) of every value in `v`,
/// containers before what they hold.
fn walk(v: &toml::Value, path: &str, visit: &mut dyn FnMut(&str, &toml::Value)) {
    visit(path, v);
    match v {
        toml::Value::Array(a) => {
            for (i, e) in a.iter().enumerate() {
                walk(e, &format!("{path}[{i}]"), visit);
            }
        }
        toml::Value::Table(t) => {
            for (k, e) in t {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                walk(e, &p, visit);
            }
        }
        _ => {}
    }
}

/// The dotted paths of every number in `v`.
fn numeric_leaves(v: &toml::Value, path: &str, out: &mut Vec<String>) {
    walk(v, path, &mut |p, e| {
        if e.is_integer() || e.is_float() {
            out.push(p.to_string());
        }
    });
}

/// The value at a path written by [`numeric_leaves`].
fn at<'a>(t: &'a mut toml::Table, path: &str) -> &'a mut toml::Value {
    let mut parts = path.split('.');
    let first = parts.next().unwrap();
    let mut v = index(t.get_mut(key(first)).unwrap(), first);
    for p in parts {
        v = index(v.as_table_mut().unwrap().get_mut(key(p)).unwrap(), p);
    }
    v
}

fn key(part: &str) -> &str {
    part.split('[').next().unwrap()
}

fn index<'a>(mut v: &'a mut toml::Value, part: &str) -> &'a mut toml::Value {
    for i in part.split('[').skip(1) {
        let i: usize = i.trim_end_matches(']').parse().unwrap();
        v = &mut v.as_array_mut().unwrap()[i];
    }
    v
}

/// Values a careless user or a hostile file could write into a numeric field.
fn hostile() -> impl Strategy<Value = toml::Value> {
    let floats = prop_oneof![
        Just(0.0),
        Just(-0.0),
        Just(-1.0),
        Just(1e-300),
        Just(1e-12),
        Just(5e-324),
        Just(1e308),
        Just(-1e308),
        Just(f64::MAX),
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(0.5),
        Just(3.5),
        Just(1e6),
        any::<f64>(),
        (-10.0..10.0f64),
    ];
    prop_oneof![
        floats.prop_map(toml::Value::Float),
        prop_oneof![
            Just(0i64),
            Just(-1),
            Just(1),
            Just(3),
            Just(i64::MAX),
            Just(u32::MAX as i64),
            Just(1_000_001),
            any::<i64>(),
        ]
        .prop_map(toml::Value::Integer),
    ]
}

/// Flies `text` as `tern sim` would (the run, the designed response and the bound),
/// `Ok(true)` if refused, `Ok(false)` if flown, `Err` on a panic or a hang.
fn refuse_or_fly(text: String) -> Result<bool, String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let outcome = std::panic::catch_unwind(|| match Scenario::parse(&text, "<fuzz>") {
            Err(e) => {
                assert!(e.field.is_some() || !e.message.is_empty());
                true
            }
            Ok(scn) => monte_carlo(&scn, 0, 1, &|| {}).is_err_and(|e| {
                assert!(!e.field.is_empty(), "an error names its field: {e}");
                true
            }),
        });
        let _ = tx.send(outcome.map_err(|p| {
            p.downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default()
        }));
    });
    match rx.recv_timeout(Duration::from_secs(20)) {
        Ok(Ok(refused)) => Ok(refused),
        Ok(Err(panic)) => Err(format!("panicked: {panic}")),
        Err(_) => Err("still running after 20 s".into()),
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// One to three fields at once set to hostile values.
    #[test]
    fn any_numeric_field_is_refused_or_flown(
        which in 0usize..4,
        picks in proptest::collection::vec((any::<proptest::sample::Index>(), hostile()), 1..=3)
    ) {
        let mut t = bases().swap_remove(which);
        let mut leaves = vec![];
        numeric_leaves(&toml::Value::Table(t.clone()), "", &mut leaves);
        let mut what = vec![];
        for (i, v) in picks {
            let path = &leaves[i.index(leaves.len())];
            *at(&mut t, path) = v.clone();
            what.push(format!("{path} = {v}"));
        }
        let text = toml::to_string(&t).unwrap();
        if let Err(e) = refuse_or_fly(text) {
            prop_assert!(false, "{}: {e}", what.join(", "));
        }
    }
}

/// The walk finds the fields of every section (a broken walk would make the property
/// above vacuous).
#[test]
fn the_walk_reaches_every_section() {
    let mut leaves = vec![];
    numeric_leaves(&toml::Value::Table(bases().swap_remove(1)), "", &mut leaves);
    for needle in [
        "duration_s",
        "plant.inertia_kg_m2[2]",
        "plant.motor.max_force_n",
        "noise.external.variance",
        "disturbance.torque_nm[0]",
        "autopilot.pf.max_step_s",
        "autopilot.ekf.max_step_s",
        "autopilot.lqr.q_angle",
        "autopilot.model.arm_length_m",
        "noise.gyro.half_width",
        "noise.internal.dof",
        "reference[0].euler_rad[1]",
    ] {
        assert!(
            leaves.iter().any(|l| l == needle),
            "{needle} not in {leaves:?}"
        );
    }
    assert!(leaves.len() > 40, "{} fields", leaves.len());
}

/// Every field, one at a time, through a fixed list of extremes.
#[test]
fn every_field_through_every_extreme() {
    let (mut refused, mut flown, mut failures) = (0, 0, vec![]);
    for t0 in bases() {
        let mut leaves = vec![];
        numeric_leaves(&toml::Value::Table(t0.clone()), "", &mut leaves);
        every_extreme(&t0, &leaves, &mut refused, &mut flown, &mut failures);
    }
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
    assert!(refused > 0 && flown > 0, "refused {refused}, flown {flown}");
}

fn every_extreme(
    t0: &toml::Table,
    leaves: &[String],
    refused: &mut usize,
    flown: &mut usize,
    failures: &mut Vec<String>,
) {
    let extremes: Vec<toml::Value> = [
        0.0,
        -1.0,
        1e-300,
        1e-12,
        1e308,
        -1e308,
        f64::NAN,
        f64::INFINITY,
        1e6,
    ]
    .into_iter()
    .map(toml::Value::Float)
    .chain(
        [0i64, -1, 1, i64::MAX, u32::MAX as i64, 1_000_001]
            .into_iter()
            .map(toml::Value::Integer),
    )
    .collect();
    for path in leaves {
        for v in &extremes {
            let mut t = t0.clone();
            *at(&mut t, path) = v.clone();
            match refuse_or_fly(toml::to_string(&t).unwrap()) {
                Ok(true) => *refused += 1,
                Ok(false) => *flown += 1,
                Err(e) => failures.push(format!("{path} = {v}: {e}")),
            }
        }
    }
}

/// The paths of every array of numbers in `v`.
fn numeric_arrays(v: &toml::Value, path: &str, out: &mut Vec<String>) {
    walk(v, path, &mut |p, e| {
        if let toml::Value::Array(a) = e {
            if a.iter().all(|x| x.is_integer() || x.is_float()) {
                out.push(p.to_string());
            }
        }
    });
}

/// An array of numbers one element longer or shorter than its field is refused, the
/// field named (not silently cut to length).
#[test]
fn every_array_of_the_wrong_length_is_refused() {
    let mut checked = 0;
    for t0 in bases() {
        let mut arrays = vec![];
        numeric_arrays(&toml::Value::Table(t0.clone()), "", &mut arrays);
        for path in &arrays {
            for longer in [true, false] {
                let mut t = t0.clone();
                let a = at(&mut t, path).as_array_mut().unwrap();
                if longer {
                    a.push(toml::Value::Float(99.0));
                } else {
                    a.pop();
                }
                let e = Scenario::parse(&toml::to_string(&t).unwrap(), "<test>")
                    .expect_err(&format!("{path} with a wrong length was accepted"));
                let leaf = path.rsplit('.').next().unwrap();
                assert!(
                    e.field.as_deref().is_some_and(|f| f.ends_with(leaf)),
                    "{path}: {e}"
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 4 * 2 * 5, "{checked} arrays");
}

/// The scenario fuzz target's corpus (`fuzz/corpus/scenario`, the shipped scenarios and
/// hostile edits of them), replayed through its entry point.
#[test]
fn scenario_corpus_replays_clean() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus/scenario");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        tern_sim::fuzz::scenario_input(&std::fs::read(&p).unwrap());
        n += 1;
    }
    assert!(n >= 14, "{n} inputs");
}
