//! MAVLink messages ↔ core types. Every field that arrives is validated here or in the
//! core; nothing unchecked reaches the autopilot.

use mavlink::dialects::common::*;
use tern_model::{euler_from_wire_quat, Measurement, QuatError};

/// ATTITUDE for angles `[φ, θ, ψ]` (rad) and body rates (rad/s) at `time_boot_ms`, in
/// single precision: what the plant sends for a sample and the vehicle for its estimate.
pub fn attitude(time_boot_ms: u32, euler_rad: [f64; 3], rates_rad_s: [f64; 3]) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms,
        roll: euler_rad[0] as f32,
        pitch: euler_rad[1] as f32,
        yaw: euler_rad[2] as f32,
        rollspeed: rates_rad_s[0] as f32,
        pitchspeed: rates_rad_s[1] as f32,
        yawspeed: rates_rad_s[2] as f32,
    })
}

/// ATTITUDE_TARGET for the active reference `[φ, θ, ψ]` (rad) at `time_boot_ms`.
pub fn attitude_target(time_boot_ms: u32, reference_rad: [f64; 3]) -> MavMessage {
    MavMessage::ATTITUDE_TARGET(ATTITUDE_TARGET_DATA {
        time_boot_ms,
        q: tern_model::euler_to_quat(reference_rad).map(|x| x as f32),
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust: 0.5,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
    })
}

/// SIM_STATE with a simulator's ground truth: attitude (quaternion and Euler angles,
/// rad) and body rates (rad/s); position fields zero (Tern simulates attitude only). It
/// goes into logs for scoring, never to the autopilot.
pub fn sim_state(truth: &tern_model::State) -> MavMessage {
    let q = tern_model::euler_to_quat(truth.euler_rad).map(|x| x as f32);
    MavMessage::SIM_STATE(SIM_STATE_DATA {
        q1: q[0],
        q2: q[1],
        q3: q[2],
        q4: q[3],
        roll: truth.euler_rad[0] as f32,
        pitch: truth.euler_rad[1] as f32,
        yaw: truth.euler_rad[2] as f32,
        xgyro: truth.rates_rad_s[0] as f32,
        ygyro: truth.rates_rad_s[1] as f32,
        zgyro: truth.rates_rad_s[2] as f32,
        ..Default::default()
    })
}

/// The ground truth a SIM_STATE carries.
pub fn state_from_sim_state(s: &SIM_STATE_DATA) -> tern_model::State {
    tern_model::State::new(
        [s.roll, s.pitch, s.yaw].map(f64::from),
        [s.xgyro, s.ygyro, s.zgyro].map(f64::from),
    )
}

/// The attitude sample of a measurement, as the plant sends it: angles and body rates in
/// single precision, `time_boot_ms` the sample's simulation time.
pub fn attitude_from_measurement(m: &Measurement) -> MavMessage {
    attitude((m.time_us / 1000) as u32, m.euler_rad, m.wire_rates())
}

/// The measurement an ATTITUDE message carries (µs from its `time_boot_ms`): rates that are
/// all NaN are unmeasured (a sensor without a gyro). Values are passed as received; the
/// autopilot core rejects and counts malformed ones.
pub fn measurement_from_attitude(a: &ATTITUDE_DATA) -> Measurement {
    Measurement::from_wire(
        u64::from(a.time_boot_ms) * 1000,
        [a.roll, a.pitch, a.yaw].map(f64::from),
        [a.rollspeed, a.pitchspeed, a.yawspeed].map(f64::from),
    )
}

/// The lockstep tick: SYSTEM_TIME whose `time_unix_usec` carries simulation time, µs
/// since the start of the run (on the plant link only; it is not the Unix epoch).
pub fn tick(sim_time_us: u64) -> MavMessage {
    MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
        time_unix_usec: sim_time_us,
        time_boot_ms: (sim_time_us / 1000) as u32,
    })
}

/// HIL_ACTUATOR_CONTROLS for the plant: `controls[i]` is motor i+1 as a fraction (0..1)
/// of its maximum force; `time_usec` echoes the simulation time of the step it answers.
pub fn actuator_controls(
    sim_time_us: u64,
    controls: [f32; 4],
    armed: bool,
    lockstep: bool,
) -> MavMessage {
    let mut c = [0f32; 16];
    c[..4].copy_from_slice(&controls);
    MavMessage::HIL_ACTUATOR_CONTROLS(HIL_ACTUATOR_CONTROLS_DATA {
        time_usec: sim_time_us,
        flags: if lockstep {
            HilActuatorControlsFlags::HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
        } else {
            HilActuatorControlsFlags::empty()
        },
        controls: c,
        mode: if armed {
            MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        } else {
            MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        },
    })
}

/// The four motor controls of HIL_ACTUATOR_CONTROLS, each made finite and clamped to
/// [0, 1] (NaN → 0: motor off).
pub fn controls_from_actuators(h: &HIL_ACTUATOR_CONTROLS_DATA) -> [f32; 4] {
    std::array::from_fn(|i| {
        let c = h.controls[i];
        if c.is_finite() {
            c.clamp(0.0, 1.0)
        } else {
            0.0
        }
    })
}

/// Why a SET_ATTITUDE_TARGET was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetpointReject {
    /// Addressed to another system or component.
    WrongTarget,
    /// `type_mask` ignores the attitude and every body rate: nothing to fly.
    NothingSet,
    /// The quaternion (or a body rate used) has NaN or infinity.
    NotFinite,
    /// The quaternion is not unit within 1e-3.
    NotUnit,
}

/// What a SET_ATTITUDE_TARGET asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// An attitude `[φ, θ, ψ]`, rad (body rates, if given too, are not used: the outer
    /// loop regulates attitude with zero rate feedforward).
    Attitude([f64; 3]),
    /// Body rates `[p, q, r]`, rad/s, FRD (`type_mask` ATTITUDE_IGNORE, as MAVSDK's
    /// `set_attitude_rate` sends); a rate whose IGNORE bit is set is 0.
    BodyRates([f64; 3]),
}

/// The setpoint of a SET_ATTITUDE_TARGET addressed to `(sysid, compid)`. `q` is (w, x, y,
/// z), NED to FRD. Thrust is not used: Tern holds the collective thrust at m g.
pub fn setpoint_from_target(
    t: &SET_ATTITUDE_TARGET_DATA,
    sysid: u8,
    compid: u8,
) -> Result<Setpoint, SetpointReject> {
    use AttitudeTargetTypemask as M;
    if t.target_system != sysid || (t.target_component != compid && t.target_component != 0) {
        return Err(SetpointReject::WrongTarget);
    }
    if !t
        .type_mask
        .contains(M::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
    {
        return euler_from_wire_quat(t.q)
            .map(Setpoint::Attitude)
            .map_err(|e| match e {
                QuatError::NotFinite => SetpointReject::NotFinite,
                QuatError::NotUnit => SetpointReject::NotUnit,
            });
    }
    let rates = [
        (
            M::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
            t.body_roll_rate,
        ),
        (
            M::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
            t.body_pitch_rate,
        ),
        (
            M::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
            t.body_yaw_rate,
        ),
    ];
    if rates.iter().all(|(bit, _)| t.type_mask.contains(*bit)) {
        return Err(SetpointReject::NothingSet);
    }
    let used = rates.map(|(bit, w)| {
        if t.type_mask.contains(bit) {
            0.0
        } else {
            f64::from(w)
        }
    });
    if !used.iter().all(|w| w.is_finite()) {
        return Err(SetpointReject::NotFinite);
    }
    Ok(Setpoint::BodyRates(used))
}

/// A SET_ATTITUDE_TARGET for `euler_rad`, as a ground station (or `tern sitl`) sends it.
pub fn set_attitude_target(
    time_boot_ms: u32,
    euler_rad: [f64; 3],
    sysid: u8,
    compid: u8,
) -> MavMessage {
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms,
        q: tern_model::wire_quat_from_euler(euler_rad),
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust: 0.5,
        target_system: sysid,
        target_component: compid,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE,
        thrust_body: [0.0; 3],
    })
}

/// A COMMAND_LONG to the vehicle's autopilot (`VEHICLE_SYSID`, `AUTOPILOT_COMPID`) with its
/// first two parameters, as a ground station sends one.
pub fn command_long(cmd: MavCmd, param1: f32, param2: f32) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1,
        param2,
        command: cmd,
        target_system: crate::VEHICLE_SYSID,
        target_component: crate::AUTOPILOT_COMPID,
        ..Default::default()
    })
}

/// A ground station's HEARTBEAT (type GCS), as `tern sitl`, `tern step` and the health
/// check send it.
pub fn gcs_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measurement_round_trip_is_exact_for_single_precision_values() {
        let m = Measurement {
            time_us: 1_200_000,
            euler_rad: [0.5f32 as f64, -0.25, 3.0f32 as f64],
            rates_rad_s: Some([0.125, -1.0, 0.0]),
        };
        let MavMessage::ATTITUDE(a) = attitude_from_measurement(&m) else {
            unreachable!()
        };
        assert_eq!(measurement_from_attitude(&a), m);
    }

    #[test]
    fn setpoints_are_checked() {
        let MavMessage::SET_ATTITUDE_TARGET(mut t) = set_attitude_target(0, [0.3, -0.2, 1.0], 1, 1)
        else {
            unreachable!()
        };
        let Setpoint::Attitude(e) = setpoint_from_target(&t, 1, 1).unwrap() else {
            panic!("an attitude")
        };
        assert!(
            (e[0] - 0.3).abs() < 1e-6 && (e[1] + 0.2).abs() < 1e-6 && (e[2] - 1.0).abs() < 1e-6
        );
        assert_eq!(
            setpoint_from_target(&t, 2, 1),
            Err(SetpointReject::WrongTarget)
        );
        t.target_component = 0;
        assert!(
            setpoint_from_target(&t, 1, 1).is_ok(),
            "component 0 is broadcast"
        );
        t.q = [f32::NAN, 0.0, 0.0, 0.0];
        assert_eq!(
            setpoint_from_target(&t, 1, 1),
            Err(SetpointReject::NotFinite)
        );
        t.q = [0.9, 0.0, 0.0, 0.0];
        assert_eq!(setpoint_from_target(&t, 1, 1), Err(SetpointReject::NotUnit));
        t.q = [1.0, 0.0, 0.0, 0.0];
        // Attitude and every rate ignored: nothing to fly.
        t.type_mask |= AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE;
        assert_eq!(
            setpoint_from_target(&t, 1, 1),
            Err(SetpointReject::NothingSet)
        );
    }

    /// MAVSDK's `set_attitude_rate`: ATTITUDE_IGNORE with the three rates; a rate whose
    /// IGNORE bit is set counts as 0, a non-finite rate used is refused.
    #[test]
    fn rate_setpoints_are_read_and_checked() {
        use AttitudeTargetTypemask as M;
        let MavMessage::SET_ATTITUDE_TARGET(mut t) = set_attitude_target(0, [0.0; 3], 1, 1) else {
            unreachable!()
        };
        t.type_mask = M::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE;
        t.body_roll_rate = 0.5;
        t.body_pitch_rate = -0.25;
        t.body_yaw_rate = 1.0;
        assert_eq!(
            setpoint_from_target(&t, 1, 1),
            Ok(Setpoint::BodyRates([0.5, -0.25, 1.0]))
        );
        t.type_mask |= M::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE;
        t.q = [f32::NAN; 4]; // unused
        assert_eq!(
            setpoint_from_target(&t, 1, 1),
            Ok(Setpoint::BodyRates([0.5, -0.25, 0.0]))
        );
        t.body_roll_rate = f32::INFINITY;
        assert_eq!(
            setpoint_from_target(&t, 1, 1),
            Err(SetpointReject::NotFinite)
        );
    }

    #[test]
    fn actuator_controls_are_clamped_and_finite() {
        let MavMessage::HIL_ACTUATOR_CONTROLS(mut h) =
            actuator_controls(5, [0.2, 0.3, 0.4, 0.5], true, true)
        else {
            unreachable!()
        };
        assert_eq!(controls_from_actuators(&h), [0.2, 0.3, 0.4, 0.5]);
        h.controls[0] = f32::NAN;
        h.controls[1] = 7.0;
        h.controls[2] = -1.0;
        h.controls[3] = f32::INFINITY;
        assert_eq!(controls_from_actuators(&h), [0.0, 1.0, 0.0, 0.0]);
    }
}
