//! The "constant speed along the gyro heading while moving" baseline: the team's strong
//! non-learned baseline, its own row in the evaluation table, and a usable pose source in the
//! daemon when no trained model is configured.
//!
//! Why it is strong: a robot vacuum drives at a nearly constant nominal speed and its heading
//! is exactly what a 6D orientation filter measures well (gyro integration, tilt corrected).
//! So `v = speed · (cos ψ, sin ψ)`, with ψ the HACF yaw of the phone's heading axis (the axis
//! that defined the HACF x direction, so ψ = 0 at the start), and `v = 0` while VQF's rest
//! detector reports rest.
//!
//! Limits, honestly: the mount offset between the phone's heading axis and the robot's forward
//! direction is assumed to be zero (the phone looks forward, as in the paper's setup); a robot
//! reversing or driving sideways is not modelled; and VQF's rest detector (gyro below 2°/s and
//! accelerometer within 0.5 m/s² of its low-pass for 1.5 s) can also fire during a long,
//! smooth, straight segment, where the baseline then stops. The nominal speed of a real vacuum
//! comes from its spec sheet (the paper's robot drove at about 0.5 m/s).

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

/// `[odometry.baseline]`: every field optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaselineConfig {
    /// Nominal driving speed, m/s. Default 0.3 (a typical household vacuum; set it from the
    /// robot's spec sheet).
    pub speed_mps: f64,
    /// Standard deviation of the velocity measurement while moving, m/s. Default 0.1.
    pub sigma_mps: f64,
    /// Standard deviation of the zero velocity at rest, m/s. Default 0.01.
    pub rest_sigma_mps: f64,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        Self { speed_mps: 0.3, sigma_mps: 0.1, rest_sigma_mps: 0.01 }
    }
}

/// A baseline setting that is not a finite positive number (speed may be 0).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("baseline.{field} = {value}: expected a finite number > 0 (speed_mps >= 0)")]
pub struct BaselineConfigError {
    /// Field name.
    pub field: &'static str,
    /// Rejected value.
    pub value: f64,
}

impl BaselineConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), BaselineConfigError> {
        if !(self.speed_mps.is_finite() && self.speed_mps >= 0.0) {
            return Err(BaselineConfigError { field: "speed_mps", value: self.speed_mps });
        }
        for (field, value) in
            [("sigma_mps", self.sigma_mps), ("rest_sigma_mps", self.rest_sigma_mps)]
        {
            if !(value.is_finite() && value > 0.0) {
                return Err(BaselineConfigError { field, value });
            }
        }
        Ok(())
    }

    /// Velocity (m/s, HACF/world frame) and its covariance for heading `yaw` rad and the rest
    /// flag.
    pub fn velocity(&self, yaw: f64, rest: bool) -> (Vector2<f64>, Matrix2<f64>) {
        if rest {
            (Vector2::zeros(), Matrix2::identity() * self.rest_sigma_mps.powi(2))
        } else {
            let (s, c) = yaw.sin_cos();
            (Vector2::new(c, s) * self.speed_mps, Matrix2::identity() * self.sigma_mps.powi(2))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn velocity_follows_heading_and_stops_at_rest() {
        let b = BaselineConfig::default();
        let (v, r) = b.velocity(std::f64::consts::FRAC_PI_2, false);
        assert!((v - Vector2::new(0.0, 0.3)).norm() < 1e-12);
        assert!((r[(0, 0)] - 0.01).abs() < 1e-15);
        let (v, r) = b.velocity(1.0, true);
        assert_eq!(v, Vector2::zeros());
        assert!((r[(1, 1)] - 1e-4).abs() < 1e-15);
        assert!(b.validate().is_ok());
        let bad = BaselineConfig { speed_mps: -1.0, ..b.clone() };
        assert_eq!(bad.validate().unwrap_err().field, "speed_mps");
        let bad = BaselineConfig { sigma_mps: 0.0, ..b };
        assert!(bad.validate().unwrap_err().to_string().contains("baseline.sigma_mps"));
    }
}
