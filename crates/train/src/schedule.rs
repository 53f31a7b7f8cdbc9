//! Learning-rate schedule: linear warm-up, then cosine decay to a floor.

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LrSchedule {
    /// Peak learning rate (paper: 2.5e-5).
    pub peak: f64,
    /// Steps of linear warm-up from 0 to `peak`.
    pub warmup_steps: u64,
    /// Total steps; the cosine reaches `floor` here.
    pub total_steps: u64,
    /// Final learning rate as a fraction of `peak`.
    pub floor_fraction: f64,
}

impl LrSchedule {
    /// The learning rate for (0-based) step `step`.
    pub fn at(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.peak * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let decay_steps = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = ((step - self.warmup_steps) as f64 / decay_steps as f64).min(1.0);
        let floor = self.peak * self.floor_fraction;
        floor + (self.peak - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warms_up_then_decays_by_cosine() {
        let s = LrSchedule { peak: 1.0, warmup_steps: 10, total_steps: 110, floor_fraction: 0.1 };
        assert!((s.at(0) - 0.1).abs() < 1e-12);
        assert!((s.at(9) - 1.0).abs() < 1e-12);
        assert!((s.at(10) - 1.0).abs() < 1e-12);
        assert!((s.at(60) - 0.55).abs() < 1e-12); // halfway: floor + (1 − floor)/2
        assert!((s.at(110) - 0.1).abs() < 1e-12);
        assert!((s.at(10_000) - 0.1).abs() < 1e-12);
        assert!((1..110).all(|t| t < 10 || s.at(t) <= s.at(t - 1) + 1e-12));
    }
}
