//! The pass-through (no filter) baseline.

use crate::{Observer, ObserverHealth};
use tern_model::{torques_from_forces, wrap_pi, Dynamics, Measurement, State, VehicleParams};

/// Takes every measurement as the state; predicts between samples with the model.
#[derive(Debug, Clone)]
pub struct PassThrough {
    model: VehicleParams,
    dynamics: Dynamics,
    state: Option<State>,
    health: ObserverHealth,
    max_step_s: f64,
}

impl PassThrough {
    /// A pass-through observer using the model `model` between samples.
    pub fn new(model: VehicleParams) -> Self {
        Self {
            model,
            dynamics: Dynamics::new(&model),
            state: None,
            health: ObserverHealth {
                ess_fraction: 1.0,
                ..Default::default()
            },
            max_step_s: 0.005,
        }
    }
}

impl Observer for PassThrough {
    fn name(&self) -> &'static str {
        "raw"
    }

    fn predict(&mut self, forces_n: [f64; 4], dt_s: f64) {
        let Some(s) = self.state.as_mut() else {
            return;
        };
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let torque = torques_from_forces(&self.model, forces_n);
        let n = (dt_s / self.max_step_s).ceil().max(1.0) as usize;
        let h = dt_s / n as f64;
        for _ in 0..n {
            *s = self.dynamics.rk4_step(s, torque, h);
        }
    }

    fn update(&mut self, m: &Measurement) {
        if !m.is_valid() {
            return;
        }
        if let Some(s) = self.state {
            self.health.innovation_rad =
                std::array::from_fn(|i| wrap_pi(m.euler_rad[i] - s.euler_rad[i]));
        }
        // Without measured rates, the rates the model predicted (zero at the start).
        let rates = self.state.map_or([0.0; 3], |s| s.rates_rad_s);
        self.state = Some(m.as_state_or(rates));
        self.health.updates += 1;
    }

    fn estimate(&self) -> Option<State> {
        self.state
    }

    fn health(&self) -> ObserverHealth {
        self.health
    }

    fn reset(&mut self) {
        self.state = None;
    }
}
