//! The paper's tables as text, the JSON summary and the CSV time series.

use crate::metrics::ErrorStats;
use crate::montecarlo::Summary;
use crate::run::RunRecord;
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::io::{self, Write};

fn stats_json(s: &ErrorStats) -> Value {
    json!({ "std_rad": s.std_rad, "snr_db": s.snr_db, "max_abs_rad": s.max_abs_rad, "rms_rad": s.rms_rad })
}

/// The summary as one JSON object (arrays are roll, pitch, yaw).
pub fn summary_json(s: &Summary) -> Value {
    json!({
        "scenario": s.scenario,
        "seed": s.seed,
        "seeds": s.seeds,
        "sensor_hz": s.sensor_hz,
        "rates": s.rates.as_str(),
        "estimator": s.estimator.as_str(),
        "controller": s.controller.as_str(),
        "particles": s.particles,
        "noise": stats_json(&s.mean.noise),
        "estimate": stats_json(&s.mean.estimate),
        "tracking": stats_json(&s.mean.tracking),
        "paper": s.paper.map(|p| json!({
            "noise": stats_json(&p.noise),
            "method": stats_json(&p.method),
        })),
        "steady_state_rad": s.mean.steady_state_rad,
        "steady_state_ci95_rad": s.steady_state_interval().map(|i| i.half_width),
        "bound": s.bound_rms_rad().map(|b| json!({ "rms_rad": b })),
        "efficiency": s.efficiency(),
    })
}

/// Tables 8.2, 8.3 and 8.4 in the paper's layout, Tern's numbers beside the paper's.
pub fn tables(s: &Summary) -> String {
    let mut out = String::new();
    let seeds = if s.seeds == 1 {
        format!("seed {}", s.seed)
    } else {
        format!("mean of seeds {}..{}", s.seed, s.seed + s.seeds as u64 - 1)
    };
    let est = match s.estimator {
        tern_autopilot::EstimatorKind::Pf => format!("PF, {} particles", s.particles),
        tern_autopilot::EstimatorKind::Raw => "raw (no filter)".to_string(),
        tern_autopilot::EstimatorKind::Ekf => "EKF".to_string(),
        tern_autopilot::EstimatorKind::EkfGated => "gated EKF".to_string(),
    };
    let est = if s.companion_leads {
        format!("{est}, flown on the torque-bias companion")
    } else {
        est
    };
    let est = if s.controller == tern_control::ControllerKind::FlLqr {
        est
    } else {
        format!("{est}; controller {}", s.controller.as_str())
    };
    let sensors = match s.rates {
        tern_model::RateSensor::Gyro => "angles and gyro",
        tern_model::RateSensor::None => "angles only",
    };
    let _ = writeln!(
        out,
        "Scenario {} ({seeds}; sensor {} Hz, {sensors}; {est})",
        s.scenario, s.sensor_hz
    );
    type Pick = fn(&ErrorStats) -> [f64; 3];
    let tables: [(&str, &str, Pick, usize); 3] = [
        (
            "Table 8.2",
            "standard deviation of the error [rad]",
            |e| e.std_rad,
            4,
        ),
        ("Table 8.3", "signal-to-noise ratio [dB]", |e| e.snr_db, 2),
        (
            "Table 8.4",
            "absolute (largest) error [rad]",
            |e| e.max_abs_rad,
            4,
        ),
    ];
    let many = s.seeds > 1;
    let ss: Vec<String> = s
        .steady_state_interval()
        .iter()
        .map(|i| {
            if many {
                format!(
                    "{:.3} ± {:.3}",
                    i.mean.to_degrees(),
                    i.half_width.to_degrees()
                )
            } else {
                format!("{:.3}", i.mean.to_degrees())
            }
        })
        .collect();
    let interval = if many {
        ", mean ± 95 % interval over seeds"
    } else {
        ""
    };
    let _ = writeln!(
        out,
        "Steady-state error x - x_ref over the last {} s [deg{interval}]: {}",
        crate::metrics::STEADY_STATE_S,
        ss.join(" / ")
    );
    for (name, what, pick, prec) in tables {
        let _ = writeln!(out, "\n{name}: {what}");
        let _ = writeln!(out, "  {:<30}{:>10}{:>10}{:>10}", "", "phi", "theta", "psi");
        let row = |out: &mut String, label: &str, v: [f64; 3], prec: usize| {
            let _ = writeln!(
                out,
                "  {label:<30}{:>10.prec$}{:>10.prec$}{:>10.prec$}",
                v[0], v[1], v[2]
            );
        };
        row(&mut out, "Noise          (Tern)", pick(&s.mean.noise), prec);
        if let Some(p) = &s.paper {
            row(&mut out, "Noise          (paper)", pick(&p.noise), prec);
        }
        row(
            &mut out,
            "Method: x^ - x (Tern)",
            pick(&s.mean.estimate),
            prec,
        );
        if let Some(p) = &s.paper {
            row(&mut out, "Method         (paper)", pick(&p.method), prec);
        }
        row(
            &mut out,
            "Tracking: x - x_ideal (Tern)",
            pick(&s.mean.tracking),
            prec,
        );
        if name == "Table 8.2" {
            // The bound is on the RMS (bias included), so the RMS goes beside it.
            let _ = writeln!(out, "  RMS of the error [rad]");
            row(
                &mut out,
                "Method: x^ - x (Tern)",
                s.mean.estimate.rms_rad,
                prec,
            );
            if let Some(b) = s.bound_rms_rad() {
                row(&mut out, "Bound (CRLB)", b, prec);
            }
            if let Some(e) = s.efficiency() {
                row(&mut out, "Tern / bound", e, 2);
            }
        }
    }
    out
}

/// Writes the time series of a run (recorded with rows) as CSV. Empty measurement cells
/// mean no sample was due at that step (or, for the rates, that no gyro measures them).
pub fn write_csv(rec: &RunRecord, w: &mut dyn Write) -> io::Result<()> {
    writeln!(
        w,
        "t_s,true_roll_rad,true_pitch_rad,true_yaw_rad,true_p_rad_s,true_q_rad_s,true_r_rad_s,\
meas_roll_rad,meas_pitch_rad,meas_yaw_rad,meas_p_rad_s,meas_q_rad_s,meas_r_rad_s,\
est_roll_rad,est_pitch_rad,est_yaw_rad,est_p_rad_s,est_q_rad_s,est_r_rad_s,\
ref_roll_rad,ref_pitch_rad,ref_yaw_rad,cmd_f1_n,cmd_f2_n,cmd_f3_n,cmd_f4_n,\
applied_f1_n,applied_f2_n,applied_f3_n,applied_f4_n,saturated"
    )?;
    // An empty cell: no sample at that step, or a quantity the sensor does not measure.
    let cells = |v: Option<[f64; 6]>| -> String {
        match v {
            Some(a) => a
                .map(|x| {
                    if x.is_nan() {
                        String::new()
                    } else {
                        format!("{x:.9}")
                    }
                })
                .join(","),
            None => ",,,,,".to_string(),
        }
    };
    for r in &rec.rows {
        let m = r.measurement.map(|m| {
            [m.euler_rad, m.wire_rates()]
                .concat()
                .try_into()
                .unwrap_or([0.0; 6])
        });
        writeln!(
            w,
            "{:.6},{},{},{},{},{},{},{}",
            r.t_s,
            cells(Some(r.truth.to_array())),
            cells(m),
            cells(r.estimate.map(|e| e.to_array())),
            r.reference_rad.map(|x| format!("{x:.9}")).join(","),
            r.motor_cmd_n.map(|x| format!("{x:.9}")).join(","),
            r.motor_applied_n.map(|x| format!("{x:.9}")).join(","),
            u8::from(r.saturation.any())
        )?;
    }
    Ok(())
}
