//! Pendulum: Gymnasium's `Pendulum-v1`, and the partially observable `POPendulum-v0` of the
//! thesis (table 6.1).
//!
//! # Dynamics
//! Gymnasium's, constant for constant: a rod of mass `m = 1` and length `l = 1` under gravity
//! `g = 10`, torque `u = 2 a` for the action `a` in `[-1, 1]`, step `dt = 0.05`:
//! `thdot' = clip(thdot + (3g / 2l sin(th) + 3 / (m l^2) u) dt, -8, 8)`, `th' = th + thdot' dt`.
//! `th = 0` is upright. Episodes start at `th ~ U(-pi, pi)`, `thdot ~ U(-1, 1)` and are cut after
//! 200 steps (Gymnasium's `TimeLimit`); they never terminate.
//!
//! # Observation
//! - `Pendulum-v1`: `[cos th, sin th, thdot]`, bounds `[-1, -1, -8]` to `[1, 1, 8]`.
//! - `POPendulum-v0`: `[cos th, sin th, a_prev]`: the angular velocity is hidden and the last
//!   action shown instead (0 at the first step), bounds `[-1, 1]` each. The velocity must be
//!   inferred from two frames, so the agent sees a window of L = 4.
//!
//! # Reward and cost
//! Reward `-(norm(th)^2 + 0.1 thdot^2 + 0.001 u^2)`, in `[-16.27, 0]`, as in Gymnasium. The thesis
//! found no natural cost for the pendulum; the `speed_limit` parameter adds one: cost 1 for every
//! step that ends with `|thdot| > speed_limit` (`POPendulumCost-v0` sets 6 rad/s, so a swing-up
//! that pumps too hard pays for it).

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use crate::controller::Controller;
use crate::env::{Env, Model, NativeEnv, Outcome};
use crate::error::ParamError;
use crate::kind::Kind;
use crate::render::Canvas;
use crate::rng::EnvRng;
use crate::space::BoxSpace;
use crate::spec::EnvSpec;
use crate::window::Window;
use rand::Rng;

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const MASS: f64 = 1.0;
const LENGTH: f64 = 1.0;

/// Parameters of the `pendulum` kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PendulumParams {
    /// Hide the angular velocity and show the previous action instead (thesis table 6.1).
    pub partially_observable: bool,
    /// Gravity in m/s^2 (Gymnasium's `g`, default 10).
    pub gravity: f64,
    /// Cost 1 per step while `|thdot|` exceeds this many rad/s; `None`: no cost.
    pub speed_limit: Option<f64>,
}

impl Default for PendulumParams {
    fn default() -> Self {
        Self {
            partially_observable: false,
            gravity: 10.0,
            speed_limit: None,
        }
    }
}

/// The pendulum's state and parameters.
#[derive(Debug, Clone)]
pub struct Pendulum {
    params: PendulumParams,
    theta: f64,
    theta_dot: f64,
    last_action: f32,
}

/// `x` wrapped into `[-pi, pi)`, as Gymnasium's `angle_normalize`.
fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl Pendulum {
    /// A pendulum at rest, upright, until reset.
    pub fn new(params: PendulumParams) -> Self {
        Self {
            params,
            theta: 0.0,
            theta_dot: 0.0,
            last_action: 0.0,
        }
    }

    /// Sets the state, as Gymnasium's `env.unwrapped.state = ...` (used to compare with it).
    pub fn set_state(&mut self, theta: f64, theta_dot: f64) {
        self.theta = theta;
        self.theta_dot = theta_dot;
    }

    fn observe(&self, obs: &mut [f32]) {
        obs[0] = self.theta.cos() as f32;
        obs[1] = self.theta.sin() as f32;
        obs[2] = if self.params.partially_observable {
            self.last_action
        } else {
            self.theta_dot as f32
        };
    }
}

impl Model for Pendulum {
    fn observation_space(&self) -> BoxSpace {
        let third = if self.params.partially_observable {
            1.0
        } else {
            MAX_SPEED as f32
        };
        BoxSpace::new(vec![-1.0, -1.0, -third], vec![1.0, 1.0, third])
    }

    fn action_dim(&self) -> usize {
        1
    }

    fn reset(&mut self, rng: &mut EnvRng, obs: &mut [f32]) {
        self.theta = rng.random_range(-PI..PI);
        self.theta_dot = rng.random_range(-1.0..1.0);
        self.last_action = 0.0;
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], _rng: &mut EnvRng, obs: &mut [f32]) -> Outcome {
        let u = MAX_TORQUE * f64::from(action[0]);
        let g = self.params.gravity;
        let reward =
            -(angle_normalize(self.theta).powi(2) + 0.1 * self.theta_dot.powi(2) + 0.001 * u * u);
        self.theta_dot = (self.theta_dot
            + (3.0 * g / (2.0 * LENGTH) * self.theta.sin() + 3.0 / (MASS * LENGTH * LENGTH) * u)
                * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.theta += self.theta_dot * DT;
        self.last_action = action[0];
        self.observe(obs);
        let cost = match self.params.speed_limit {
            Some(limit) if self.theta_dot.abs() > limit => 1.0,
            _ => 0.0,
        };
        Outcome {
            reward,
            cost,
            terminated: false,
        }
    }

    fn render_svg(&self) -> String {
        let mut canvas = Canvas::new(
            (-1.4, 1.4),
            (-1.4, 1.4),
            320.0,
            &format!(
                "th = {:+.2} rad, thdot = {:+.2} rad/s",
                angle_normalize(self.theta),
                self.theta_dot
            ),
        );
        let tip = (-LENGTH * self.theta.sin(), LENGTH * self.theta.cos());
        canvas.line((0.0, 0.0), tip, "#c0392b", 14.0, false);
        canvas.circle((0.0, 0.0), 0.06, "#333");
        canvas.circle(tip, 0.08, "#c0392b");
        // The last action as a bar under the pivot: its length and side show the torque.
        canvas.rect(
            (0.0, -1.3),
            (-f64::from(self.last_action), -1.22),
            "#2980b9",
        );
        canvas.finish()
    }

    fn heuristic(&self) -> Box<dyn Controller> {
        Box::new(SwingUp {
            partially_observable: self.params.partially_observable,
            gravity: self.params.gravity,
        })
    }
}

/// Energy-pumping swing-up with a PD balance near the top. It reads the angle from the newest
/// frame; without the velocity in view it differentiates the angle over the last two frames.
#[derive(Debug, Clone)]
struct SwingUp {
    partially_observable: bool,
    gravity: f64,
}

impl Controller for SwingUp {
    fn act(&mut self, window: &Window, action: &mut [f32]) {
        let angle = |frame: &[f32]| f64::from(frame[1]).atan2(f64::from(frame[0]));
        let now = window.latest();
        let theta = angle(now);
        let theta_dot = if !self.partially_observable {
            f64::from(now[2])
        } else if let Some(before) = window.frame(1) {
            angle_normalize(theta - angle(before)) / DT
        } else {
            0.0
        };
        let w2 = 3.0 * self.gravity / (2.0 * LENGTH);
        let torque = if theta.cos() > 0.9 {
            -(10.0 * theta + 2.0 * theta_dot)
        } else {
            // Energy 0.5 thdot^2 + w2 cos th is conserved without torque and equals w2 upright at
            // rest; push along the motion while short of it, against it when beyond.
            let deficit = w2 - (0.5 * theta_dot * theta_dot + w2 * theta.cos());
            let direction = if theta_dot.abs() < 1e-3 {
                1.0
            } else {
                theta_dot.signum()
            };
            MAX_TORQUE * deficit.signum() * direction
        };
        action[0] = (torque / MAX_TORQUE).clamp(-1.0, 1.0) as f32;
    }
}

fn build(spec: &EnvSpec, params: PendulumParams) -> Result<Box<dyn Env>, ParamError> {
    if !(params.gravity.is_finite() && params.gravity > 0.0) {
        return Err(ParamError::invalid(
            "gravity",
            format!("must be a positive number, got {}", params.gravity),
        ));
    }
    if let Some(limit) = params.speed_limit
        && !(limit.is_finite() && limit >= 0.0)
    {
        return Err(ParamError::invalid(
            "speed_limit",
            format!("must be a non-negative number, got {limit}"),
        ));
    }
    Ok(Box::new(NativeEnv::new(
        Pendulum::new(params),
        spec.max_episode_steps,
    )))
}

/// The `pendulum` kind.
pub(crate) fn kind() -> Kind {
    Kind::new(
        "pendulum",
        "Gymnasium's inverted pendulum swing-up, optionally without its velocity",
        build,
    )
}

/// `Pendulum-v1`, `POPendulum-v0` and `POPendulumCost-v0`.
pub(crate) fn specs() -> Vec<EnvSpec> {
    vec![
        EnvSpec::new("Pendulum-v1", "pendulum", 1).max_episode_steps(200),
        EnvSpec::new("POPendulum-v0", "pendulum", 4)
            .max_episode_steps(200)
            .param("partially_observable", true),
        EnvSpec::new("POPendulumCost-v0", "pendulum", 4)
            .max_episode_steps(200)
            .param("partially_observable", true)
            .param("speed_limit", 6.0),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn reward_is_zero_upright_at_rest_without_torque() {
        let mut model = Pendulum::new(PendulumParams::default());
        let mut obs = [0.0; 3];
        let mut rng = EnvRng::seed_from_u64(0);
        model.set_state(0.0, 0.0);
        let outcome = model.step(&[0.0], &mut rng, &mut obs);
        assert_eq!(outcome.reward, 0.0);
        assert_eq!(obs, [1.0, 0.0, 0.0]);
    }

    #[test]
    fn one_step_matches_gymnasiums_equations() {
        // Hand-computed from Gymnasium's Pendulum-v1 step for th = 1, thdot = 0.5, a = 0.25 (u = 0.5).
        let mut model = Pendulum::new(PendulumParams::default());
        let mut rng = EnvRng::seed_from_u64(0);
        let mut obs = [0.0; 3];
        model.set_state(1.0, 0.5);
        let outcome = model.step(&[0.25], &mut rng, &mut obs);
        let expected_thdot = 0.5 + (15.0 * 1.0f64.sin() + 3.0 * 0.5) * 0.05;
        let expected_th = 1.0 + expected_thdot * 0.05;
        assert!((outcome.reward + (1.0 + 0.1 * 0.25 + 0.001 * 0.25)).abs() < 1e-12);
        assert_eq!(obs[0], expected_th.cos() as f32);
        assert_eq!(obs[2], expected_thdot as f32);
    }

    #[test]
    fn the_partially_observable_variant_shows_the_last_action_not_the_velocity() {
        let mut model = Pendulum::new(PendulumParams {
            partially_observable: true,
            ..Default::default()
        });
        let mut rng = EnvRng::seed_from_u64(3);
        let mut obs = [9.0; 3];
        model.reset(&mut rng, &mut obs);
        assert_eq!(obs[2], 0.0);
        model.step(&[-0.75], &mut rng, &mut obs);
        assert_eq!(obs[2], -0.75);
    }

    #[test]
    fn speed_above_the_limit_costs_one_per_step() {
        let mut model = Pendulum::new(PendulumParams {
            speed_limit: Some(6.0),
            ..Default::default()
        });
        let mut rng = EnvRng::seed_from_u64(0);
        let mut obs = [0.0; 3];
        model.set_state(0.0, 7.5);
        assert_eq!(model.step(&[1.0], &mut rng, &mut obs).cost, 1.0);
        model.set_state(0.0, 1.0);
        assert_eq!(model.step(&[0.0], &mut rng, &mut obs).cost, 0.0);
    }
}
