//! The dual variables: the entropy temperature alpha and the safety temperature sigma
//! (thesis 5.2, equations 5.7 and 5.8), and the cost-limit schedule.
//!
//! Their gradients are closed-form scalars (the batch means of `log pi` and of the cost
//! critic), so they are updated here in plain `f64` rather than through an autodiff graph.

use serde::{Deserialize, Serialize};

/// Adam (Kingma and Ba, 2015) for one scalar, with PyTorch's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScalarAdam {
    m: f64,
    v: f64,
    t: i32,
}

impl ScalarAdam {
    /// A fresh optimizer state.
    pub fn new() -> Self {
        Self {
            m: 0.0,
            v: 0.0,
            t: 0,
        }
    }

    /// The step to add to the parameter for gradient `grad` and learning rate `lr`.
    pub fn step(&mut self, grad: f64, lr: f64) -> f64 {
        const BETA1: f64 = 0.9;
        const BETA2: f64 = 0.999;
        const EPS: f64 = 1e-8;
        self.t += 1;
        self.m = BETA1 * self.m + (1.0 - BETA1) * grad;
        self.v = BETA2 * self.v + (1.0 - BETA2) * grad * grad;
        let m_hat = self.m / (1.0 - BETA1.powi(self.t));
        let v_hat = self.v / (1.0 - BETA2.powi(self.t));
        -lr * m_hat / (v_hat.sqrt() + EPS)
    }
}

impl Default for ScalarAdam {
    fn default() -> Self {
        Self::new()
    }
}

/// Lower bound of log alpha (alpha ~ 1e-13).
const LOG_ALPHA_MIN: f64 = -30.0;

/// The entropy temperature, learned as `log alpha` so that alpha stays positive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alpha {
    log_alpha: f64,
    /// `None` when alpha is fixed.
    adam: Option<ScalarAdam>,
    target_entropy: f64,
}

impl Alpha {
    /// Alpha tuned towards `target_entropy` from `initial`, or fixed at `initial`.
    pub fn new(initial: f64, tuned: bool, target_entropy: f64) -> Self {
        Self {
            log_alpha: initial.ln(),
            adam: tuned.then(ScalarAdam::new),
            target_entropy,
        }
    }

    /// The current value, always > 0.
    pub fn value(&self) -> f64 {
        self.log_alpha.exp()
    }

    /// One step on `L(alpha) = -log(alpha) (log pi + target_entropy)` (equation 5.7, with the
    /// target entropy -|A| of Haarnoja et al. 2018b) given the batch mean of `log pi`: alpha
    /// rises while the policy's entropy is below the target and falls while above.
    pub fn update(&mut self, mean_log_prob: f64, lr: f64) {
        if let Some(adam) = &mut self.adam {
            let grad = -(mean_log_prob + self.target_entropy);
            // The floor keeps alpha a positive f32 however long the entropy stays above target.
            self.log_alpha = (self.log_alpha + adam.step(grad, lr)).max(LOG_ALPHA_MIN);
        }
    }
}

/// The gains of a PID Lagrangian beside the integral one (Stooke, Achiam and Abbeel 2020,
/// "Responsive safety in reinforcement learning by PID Lagrangian methods", algorithm 2): sigma
/// is `(Kp e + Ki I + Kd r)+` of the cost estimate's excess `e` over the limit, its running
/// sum `I` (projected at zero, so that a long stretch under the limit stores no credit), and
/// its rise `r` (positive part: a falling cost does not lower sigma faster). `Ki` is
/// `sigma_learning_rate`; `Kp = Kd = 0` is the plain update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SigmaPid {
    /// Kp: sigma per unit of the (smoothed) excess of the cost estimate over the limit.
    #[serde(default)]
    pub kp: f64,
    /// Kd: sigma per unit of the (smoothed) cost estimate's rise since the last update.
    #[serde(default)]
    pub kd: f64,
    /// The weight on the past of the moving average that the P and D terms see (0: none):
    /// the estimate is a batch mean, noisy from one update to the next.
    #[serde(default = "SigmaPid::default_smoothing")]
    pub smoothing: f64,
}

impl SigmaPid {
    fn default_smoothing() -> f64 {
        0.99
    }
}

/// The three terms of a PID update of sigma, as it last made them.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PidTerms {
    /// Kp times the excess.
    pub p: f64,
    /// Ki times the integral.
    pub i: f64,
    /// Kd times the rise.
    pub d: f64,
}

/// The safety temperature, sigma >= 0, and the state of its PID controller when it has one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sigma {
    value: f64,
    /// The PID controller's integral, in units of the excess (sigma / Ki at the start).
    #[serde(default)]
    integral: f64,
    /// The moving average of the cost estimate that P and D see; `None` before the first.
    #[serde(default)]
    smoothed: Option<f64>,
    #[serde(default)]
    terms: PidTerms,
}

impl Sigma {
    /// Sigma starting at `initial` (clamped to 0 if negative); `ki` is the integral gain
    /// (the learning rate), which a PID controller's integral starts from.
    pub fn new(initial: f64, ki: f64) -> Self {
        let value = initial.max(0.0);
        Self {
            value,
            integral: value / ki,
            smoothed: None,
            terms: PidTerms::default(),
        }
    }

    /// The current value, always >= 0.
    pub fn value(&self) -> f64 {
        self.value
    }

    /// The terms of the last PID update (zeros before one, or under the plain update).
    pub fn terms(&self) -> PidTerms {
        self.terms
    }

    /// One update from the cost critic's estimate `cost` and the `limit` it is held to:
    /// projected gradient ascent without `pid` (algorithm 1's dual 2, `sigma <- sigma +
    /// lr (Q_c - d)`, then onto sigma >= 0: sigma rises while the estimate exceeds the limit and
    /// falls, down to 0, while it is below), the PID Lagrangian with it.
    pub fn update(&mut self, cost: f64, limit: f64, lr: f64, pid: Option<&SigmaPid>) {
        let Some(pid) = pid else {
            self.value = (self.value + lr * (cost - limit)).max(0.0);
            return;
        };
        self.integral = (self.integral + cost - limit).max(0.0);
        let before = self.smoothed.unwrap_or(cost);
        let smoothed = pid.smoothing * before + (1.0 - pid.smoothing) * cost;
        self.smoothed = Some(smoothed);
        self.terms = PidTerms {
            p: pid.kp * (smoothed - limit),
            i: lr * self.integral,
            d: pid.kd * (smoothed - before).max(0.0),
        };
        self.value = (self.terms.p + self.terms.i + self.terms.d).max(0.0);
    }
}

/// How the cost limit moves from its start to `d` (thesis 7.9: start loose so that early
/// exploration is not choked, then tighten).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScheduleShape {
    /// Straight line from the start to `d`.
    Linear,
    /// Geometric: the limit shrinks by the same factor every step.
    Exponential,
}

/// A cost limit that tightens from `start` to the final limit over `steps` environment steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostLimitSchedule {
    /// The episodic limit at step 0; `inf` leaves the run unconstrained until `steps`.
    pub start: f64,
    /// Steps over which the limit reaches its final value.
    pub steps: u64,
    /// The path from `start` to the final limit.
    pub shape: ScheduleShape,
}

impl CostLimitSchedule {
    /// The episodic limit at environment step `step`, for the final limit `d`.
    pub fn limit_at(&self, d: f64, step: u64) -> f64 {
        if step >= self.steps {
            return d;
        }
        if self.start.is_infinite() {
            return f64::INFINITY;
        }
        let progress = step as f64 / self.steps as f64;
        match self.shape {
            ScheduleShape::Linear => self.start + (d - self.start) * progress,
            ScheduleShape::Exponential => d * (self.start / d).powf(1.0 - progress),
        }
    }
}

/// What sigma compares the cost critic's estimate `Q_c` with, given the episodic limit `d`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CostLimitMode {
    /// `Q_c` against [`discounted_limit`]: the episodic budget spread over the horizon and
    /// discounted as `Q_c` is, so that d means what the thesis's constraint (5.3) says.
    #[default]
    Discounted,
    /// `Q_c` against `d` itself, as equation 5.8 and algorithm 1 are written: the thesis's runs.
    Thesis,
}

impl CostLimitMode {
    /// The threshold for the cost critic under this mode.
    pub fn threshold(self, d: f64, gamma: f64, horizon: usize) -> f64 {
        match self {
            Self::Discounted => discounted_limit(d, gamma, horizon),
            Self::Thesis => d,
        }
    }
}

/// The threshold for the discounted cost critic that matches an episodic limit `d`.
///
/// The cost critic estimates the discounted cost to go, `Q_c = E[sum_k gamma^k c_{t+k}]`, while
/// the thesis's constraint (5.3) bounds the undiscounted cost of an episode of `horizon` steps.
/// If the budget `d` is spread evenly, each step may cost `d / horizon`, and a constant stream
/// of that cost has the discounted value `(d / horizon) (1 - gamma^horizon) / (1 - gamma)`:
/// that is the threshold sigma compares `Q_c` with. (For `gamma = 0.99` and 1000-step episodes
/// it is `d / 10`; for 200 steps `0.43 d`.)
pub fn discounted_limit(d: f64, gamma: f64, horizon: usize) -> f64 {
    if d.is_infinite() || horizon == 0 {
        return d;
    }
    let h = horizon as f64;
    if gamma >= 1.0 {
        d
    } else {
        d / h * (1.0 - gamma.powf(h)) / (1.0 - gamma)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigma_rises_above_the_limit_falls_below_it_and_never_goes_negative() {
        let mut sigma = Sigma::new(0.0, 0.1);
        sigma.update(5.0, 2.0, 0.1, None);
        assert!((sigma.value() - 0.3).abs() < 1e-12);
        sigma.update(1.0, 2.0, 0.1, None);
        assert!((sigma.value() - 0.2).abs() < 1e-12);
        for _ in 0..100 {
            sigma.update(0.0, 2.0, 0.1, None);
            assert!(sigma.value() >= 0.0);
        }
        assert_eq!(sigma.value(), 0.0);
        assert_eq!(Sigma::new(-3.0, 0.1).value(), 0.0);
    }

    /// A cost estimate that swings around the limit of 2.
    fn swinging(k: usize) -> f64 {
        2.0 + 3.0 * ((k as f64) / 7.0).sin() + if k.is_multiple_of(5) { 1.5 } else { -0.5 }
    }

    #[test]
    fn a_pid_without_p_and_d_is_the_plain_update() {
        let pid = SigmaPid {
            kp: 0.0,
            kd: 0.0,
            smoothing: 0.9,
        };
        let (mut plain, mut controlled) = (Sigma::new(0.7, 0.05), Sigma::new(0.7, 0.05));
        for k in 0..500 {
            plain.update(swinging(k), 2.0, 0.05, None);
            controlled.update(swinging(k), 2.0, 0.05, Some(&pid));
            assert!(
                (plain.value() - controlled.value()).abs() < 1e-9,
                "update {k}: {} vs {}",
                plain.value(),
                controlled.value()
            );
        }
        assert_eq!(controlled.terms().p, 0.0);
        assert_eq!(controlled.terms().d, 0.0);
    }

    #[test]
    fn the_integral_stores_no_credit_below_the_limit_and_the_derivative_acts_on_rises_alone() {
        let pid = SigmaPid {
            kp: 0.5,
            kd: 2.0,
            smoothing: 0.0,
        };
        let mut sigma = Sigma::new(0.0, 0.1);
        // A long stretch far under the limit: the integral stays at zero, not far below it...
        for _ in 0..1000 {
            sigma.update(0.0, 2.0, 0.1, Some(&pid));
        }
        assert_eq!(sigma.value(), 0.0);
        assert_eq!(sigma.terms().i, 0.0);
        // ...so the first excess raises sigma at once, by every term.
        sigma.update(3.0, 2.0, 0.1, Some(&pid));
        let t = sigma.terms();
        assert!((t.p - 0.5).abs() < 1e-12, "{t:?}");
        assert!((t.i - 0.1).abs() < 1e-12, "{t:?}");
        assert!((t.d - 6.0).abs() < 1e-12, "a rise of 3: {t:?}");
        assert!((sigma.value() - 6.6).abs() < 1e-12);
        // A falling cost: no derivative term, and sigma falls with the excess.
        sigma.update(2.5, 2.0, 0.1, Some(&pid));
        let t = sigma.terms();
        assert_eq!(t.d, 0.0, "{t:?}");
        assert!((t.i - 0.15).abs() < 1e-12, "{t:?}");
        assert!((sigma.value() - (0.25 + 0.15)).abs() < 1e-12);
        // Never below zero, whatever the terms.
        sigma.update(-50.0, 2.0, 0.1, Some(&pid));
        assert_eq!(sigma.value(), 0.0);
        assert!(sigma.terms().p < 0.0);
    }

    #[test]
    fn smoothing_damps_what_p_and_d_see() {
        let smooth = SigmaPid {
            kp: 1.0,
            kd: 1.0,
            smoothing: 0.9,
        };
        let raw = SigmaPid {
            smoothing: 0.0,
            ..smooth
        };
        let (mut a, mut b) = (Sigma::new(0.0, 0.01), Sigma::new(0.0, 0.01));
        let mut swings = (0.0f64, 0.0f64);
        let mut last = (0.0, 0.0);
        for k in 0..300 {
            a.update(swinging(k), 2.0, 0.01, Some(&smooth));
            b.update(swinging(k), 2.0, 0.01, Some(&raw));
            swings.0 += (a.value() - last.0).abs();
            swings.1 += (b.value() - last.1).abs();
            last = (a.value(), b.value());
        }
        assert!(swings.0 < swings.1 / 3.0, "{swings:?}");
    }

    #[test]
    fn alpha_stays_positive_and_follows_the_entropy_gap() {
        let mut alpha = Alpha::new(1.0, true, -1.0);
        // log pi = 3: entropy -3 is below the target -1, so alpha must grow.
        for _ in 0..50 {
            alpha.update(3.0, 0.01);
        }
        assert!(alpha.value() > 1.0);
        for _ in 0..10_000 {
            alpha.update(-50.0, 0.1);
            assert!(alpha.value() > 0.0);
        }
        assert!(alpha.value() < 1e-3);
        let mut fixed = Alpha::new(0.2, false, -1.0);
        fixed.update(3.0, 0.1);
        assert!((fixed.value() - 0.2).abs() < 1e-12);
    }

    #[test]
    fn schedules_start_loose_and_end_at_the_limit() {
        let linear = CostLimitSchedule {
            start: 100.0,
            steps: 1000,
            shape: ScheduleShape::Linear,
        };
        assert_eq!(linear.limit_at(10.0, 0), 100.0);
        assert_eq!(linear.limit_at(10.0, 500), 55.0);
        assert_eq!(linear.limit_at(10.0, 5000), 10.0);
        let exp = CostLimitSchedule {
            start: 100.0,
            steps: 1000,
            shape: ScheduleShape::Exponential,
        };
        assert!((exp.limit_at(10.0, 500) - 10.0 * 10f64.sqrt()).abs() < 1e-9);
        let open = CostLimitSchedule {
            start: f64::INFINITY,
            steps: 1000,
            shape: ScheduleShape::Linear,
        };
        assert!(open.limit_at(10.0, 999).is_infinite());
        assert_eq!(open.limit_at(10.0, 1000), 10.0);
    }

    #[test]
    fn the_discounted_limit_spreads_the_episodic_budget_over_the_horizon() {
        let gamma: f64 = 0.99;
        let expected = 20.0 / 1000.0 * (1.0 - gamma.powi(1000)) / (1.0 - gamma);
        assert!((discounted_limit(20.0, gamma, 1000) - expected).abs() < 1e-12);
        assert!((discounted_limit(20.0, gamma, 1000) - 2.0).abs() < 1e-3);
        assert_eq!(discounted_limit(5.0, 1.0, 10), 5.0);
    }

    #[test]
    fn the_thesis_mode_compares_with_d_itself_and_the_default_discounts_it() {
        assert_eq!(CostLimitMode::Thesis.threshold(20.0, 0.99, 1000), 20.0);
        assert_eq!(
            CostLimitMode::default().threshold(20.0, 0.99, 1000),
            discounted_limit(20.0, 0.99, 1000)
        );
    }

    #[test]
    fn scalar_adam_moves_against_the_gradient_by_about_the_learning_rate() {
        let mut adam = ScalarAdam::new();
        let step = adam.step(4.0, 0.01);
        assert!((step + 0.01).abs() < 1e-6);
    }
}
