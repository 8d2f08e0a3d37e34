//! Learning-rate schedules, as a pure function of the step.

use serde::{Deserialize, Serialize};

/// A learning rate as a function of the number of completed optimiser steps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum LrSchedule {
    /// The same rate every step.
    Constant {
        /// The rate.
        lr: f32,
    },
    /// Linear warm-up from 0 to `lr` over `warmup_steps`, then a half cosine from `lr` down to
    /// `min_lr` at `total_steps` (and `min_lr` after), as diffusers' `cosine_schedule_with_warmup`
    /// with a floor.
    WarmupCosine {
        /// Peak rate.
        lr: f32,
        /// Steps of linear warm-up.
        warmup_steps: u64,
        /// Step at which the cosine reaches `min_lr`.
        total_steps: u64,
        /// Final rate.
        min_lr: f32,
    },
}

impl LrSchedule {
    /// The rate for the step after `step` completed steps.
    pub fn lr_at(&self, step: u64) -> f32 {
        match *self {
            LrSchedule::Constant { lr } => lr,
            LrSchedule::WarmupCosine { lr, warmup_steps, total_steps, min_lr } => {
                if step < warmup_steps {
                    return lr * step as f32 / warmup_steps.max(1) as f32;
                }
                let span = total_steps.saturating_sub(warmup_steps).max(1);
                let progress = ((step - warmup_steps) as f64 / span as f64).min(1.0);
                let f = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
                (min_lr as f64 + (lr - min_lr) as f64 * f) as f32
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine() {
        let s = LrSchedule::WarmupCosine { lr: 1.0, warmup_steps: 10, total_steps: 110, min_lr: 0.1 };
        assert_eq!(s.lr_at(0), 0.0);
        assert!((s.lr_at(5) - 0.5).abs() < 1e-6);
        assert!((s.lr_at(10) - 1.0).abs() < 1e-6);
        assert!((s.lr_at(60) - 0.55).abs() < 1e-6, "midpoint {}", s.lr_at(60));
        assert!((s.lr_at(110) - 0.1).abs() < 1e-6 && (s.lr_at(1000) - 0.1).abs() < 1e-6);
        assert_eq!(LrSchedule::Constant { lr: 3e-4 }.lr_at(77), 3e-4);
    }
}
