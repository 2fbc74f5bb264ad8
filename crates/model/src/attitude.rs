//! Euler angles and quaternions, as MAVLink carries attitude.
//!
//! Quaternions are `(w, x, y, z)` and rotate NED (earth) into FRD (body), MAVLink's
//! convention; Euler angles are ZYX (yaw ψ, then pitch θ, then roll φ), rad.

/// The quaternion `(w, x, y, z)` of ZYX Euler angles `[φ, θ, ψ]` (rad).
pub fn euler_to_quat(euler_rad: [f64; 3]) -> [f64; 4] {
    let (sr, cr) = (0.5 * euler_rad[0]).sin_cos();
    let (sp, cp) = (0.5 * euler_rad[1]).sin_cos();
    let (sy, cy) = (0.5 * euler_rad[2]).sin_cos();
    [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]
}

/// ZYX Euler angles `[φ, θ, ψ]` (rad) of a unit quaternion `(w, x, y, z)`. The pitch is
/// computed with its sine clamped to [−1, 1], so it is finite at gimbal lock.
pub fn quat_to_euler(q: [f64; 4]) -> [f64; 3] {
    let [w, x, y, z] = q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

/// Why a quaternion from the outside world was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QuatError {
    /// A component is NaN or infinite.
    NotFinite,
    /// Its norm is off 1 by more than the tolerance.
    NotUnit,
}

/// Tolerance on |‖q‖ − 1| for a quaternion received from the network.
pub const UNIT_QUAT_TOLERANCE: f64 = 1e-3;

/// The Euler angles of a single-precision quaternion as a ground station sends it
/// (SET_ATTITUDE_TARGET): finite, unit within [`UNIT_QUAT_TOLERANCE`], renormalised.
/// The one conversion both the MAVLink path and the in-process simulation use, so the two
/// see the same reference to the last bit.
pub fn euler_from_wire_quat(q: [f32; 4]) -> Result<[f64; 3], QuatError> {
    let q = q.map(f64::from);
    if !q.iter().all(|v| v.is_finite()) {
        return Err(QuatError::NotFinite);
    }
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (n - 1.0).abs() > UNIT_QUAT_TOLERANCE {
        return Err(QuatError::NotUnit);
    }
    Ok(quat_to_euler(q.map(|v| v / n)))
}

/// The single-precision quaternion a ground station would send for `euler_rad`.
pub fn wire_quat_from_euler(euler_rad: [f64; 3]) -> [f32; 4] {
    euler_to_quat(euler_rad).map(|v| v as f32)
}

/// Rounds to single precision, as a MAVLink field carries a value.
pub fn to_wire_f32(v: f64) -> f64 {
    v as f32 as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn known_rotations() {
        // 90° yaw: q = (cos 45°, 0, 0, sin 45°)
        let q = euler_to_quat([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        for (a, b) in q.iter().zip([h, 0.0, 0.0, h]) {
            assert!((a - b).abs() < 1e-15);
        }
        assert_eq!(
            euler_from_wire_quat([2.0, 0.0, 0.0, 0.0]),
            Err(QuatError::NotUnit)
        );
        assert_eq!(
            euler_from_wire_quat([f32::NAN, 0.0, 0.0, 0.0]),
            Err(QuatError::NotFinite)
        );
    }

    proptest! {
        #[test]
        fn euler_quat_round_trip(r in -3.1f64..3.1, p in -1.5f64..1.5, y in -3.1f64..3.1) {
            let e = quat_to_euler(euler_to_quat([r, p, y]));
            prop_assert!((e[0] - r).abs() < 1e-9 && (e[1] - p).abs() < 1e-9 && (e[2] - y).abs() < 1e-9);
            // q and −q are the same attitude.
            let q = euler_to_quat([r, p, y]).map(|v| -v);
            let e2 = quat_to_euler(q);
            prop_assert!((e2[0] - r).abs() < 1e-9 && (e2[1] - p).abs() < 1e-9 && (e2[2] - y).abs() < 1e-9);
            // The wire path loses at most single precision.
            let w = euler_from_wire_quat(wire_quat_from_euler([r, p, y])).unwrap();
            prop_assert!((w[0] - r).abs() < 1e-5 && (w[1] - p).abs() < 1e-3 && (w[2] - y).abs() < 1e-5);
        }
    }
}
