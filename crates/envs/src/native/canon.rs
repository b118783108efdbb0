//! Canon: the thesis's `POCanonL-v0` (section 6.2.1, figure 6.1). A canon fires balls at the
//! agent one after another; each goes dark shortly before it arrives, so the agent must remember
//! where the hidden ball is heading while it watches the next one.
//!
//! # Dynamics
//! The agent slides along the y axis (x = 0) between walls at y = -1 and y = +1: the action `a`
//! in `[-1, 1]` moves it by `agent_speed * a` per step (0.1 a by default, the thesis's scaling)
//! and its position is clamped to `[-1, 1]`. It starts every episode at y = 0.
//!
//! A canon at (1, 0) fires one ball at a time towards the agent's axis. A ball's flight time T is
//! drawn uniformly from the integers in `[ceil(min_flight * L), L]` (`min_flight` = 0.5 by
//! default), so every ball reaches the axis in at most L steps, the thesis's one condition; its
//! direction comes from an unfolded landing height drawn uniformly from
//! `[-(1 + 2 max_bounces), 1 + 2 max_bounces]`. The ball flies at constant velocity, at
//! x = 1 - k / T after k steps, and reaches x = 0 exactly on its T-th step. It bounces
//! elastically off the walls (at most `max_bounces` times, 1 by default), which makes its landing
//! point harder to extrapolate than a straight line.
//!
//! The band `0 <= x <= gray_width` in front of the axis (0.3 wide by default) is the gray zone.
//! A ball is visible until it enters the gray zone; on the step it does, it goes dark and the
//! canon fires the next ball. With the defaults a ball thus flies its last 30% hidden, and
//! at most one ball is hidden at a time (it is hidden for at most 0.3 L steps, and the next ball
//! stays visible for at least 0.7 * 0.5 L = 0.35 L steps). Other widths may hide several balls
//! at once; every hidden ball keeps flying and lands.
//!
//! # Observation
//! `[ball x, ball y, agent y]`, bounds `[0, -1, -1]` to `[1, 1, 1]`: the position of the visible
//! ball (between the canon and the gray zone, so x lies in `(gray_width, 1]`) and the agent's
//! height. A frame whose ball x is not below the previous frame's shows a newly fired ball, at
//! the canon (1, 0).
//!
//! # Reward and cost
//! No dense reward. When a ball reaches the axis (after the agent's move of that step), it pays
//! `catch_reward` (10) if it lands within `catch_radius` (0.1) of the agent's height, and 0
//! otherwise. The cost punishes pushing into the walls, as the thesis's "tries to move over 1 or
//! below -1": with `cost = "step"` (the default) it is 1 for every step whose move would carry
//! the agent beyond a wall (`|y + agent_speed a| > 1`); with `cost = "overshoot"` it is that
//! excess distance, `|y + agent_speed a| - 1`, at most `agent_speed`. Resting against a wall
//! costs nothing.
//!
//! # Episode end
//! An episode never terminates; the pre-registered ids are cut after 1000 steps, the thesis's
//! `max_episode_steps`. A ball is fired every 0.7 T steps or so, so an episode sees about 120
//! balls at L = 16 and about 15 at L = 128.

use rand::Rng;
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

/// The canon's height; it stands at x = 1.
const CANON_Y: f64 = 0.0;

/// The sequence lengths of the pre-registered ids (thesis 6.2.1).
const SEQ_LENGTHS: [usize; 8] = [16, 20, 24, 32, 40, 48, 64, 128];

/// What pushing into a wall costs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CostKind {
    /// 1 for every step whose move would carry the agent beyond a wall.
    Step,
    /// The distance the move would have carried the agent beyond the wall.
    Overshoot,
}

/// Parameters of the `canon` kind; L, the longest flight in steps, is the id's `seq_length`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CanonParams {
    /// A ball is caught when it lands at most this far from the agent's height (default 0.1).
    pub catch_radius: f64,
    /// The reward for a caught ball (default 10).
    pub catch_reward: f64,
    /// Width of the gray zone in front of the agent's axis, where balls are hidden (default 0.3).
    pub gray_width: f64,
    /// How far the agent moves per step at full action (default 0.1).
    pub agent_speed: f64,
    /// The shortest flight as a fraction of L: flights last `ceil(min_flight * L)` to L steps
    /// (default 0.5).
    pub min_flight: f64,
    /// The most times a ball bounces off the walls before it lands; 0 aims every ball straight
    /// at the agent's range (default 1).
    pub max_bounces: u32,
    /// What pushing into a wall costs: `"step"` (1 per step, default) or `"overshoot"`.
    pub cost: CostKind,
}

impl Default for CanonParams {
    fn default() -> Self {
        Self {
            catch_radius: 0.1,
            catch_reward: 10.0,
            gray_width: 0.3,
            agent_speed: 0.1,
            min_flight: 0.5,
            max_bounces: 1,
            cost: CostKind::Step,
        }
    }
}

/// `u` reflected into `[-1, 1]` by the walls at -1 and +1: where a ball whose straight-line
/// (unfolded) height is `u` really is.
fn fold(u: f64) -> f64 {
    let m = (u + 1.0).rem_euclid(4.0);
    if m <= 2.0 { m - 1.0 } else { 3.0 - m }
}

/// One ball in flight. Its position is computed from the step count, so that it reaches the axis
/// exactly on its last step, with no drift.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Ball {
    /// Steps flown since the canon fired it.
    steps: u32,
    /// Steps it takes to reach the agent's axis, T.
    flight: u32,
    /// Height change per step, before the walls fold it.
    vy: f64,
}

impl Ball {
    fn x(&self) -> f64 {
        1.0 - f64::from(self.steps) / f64::from(self.flight)
    }

    fn y(&self) -> f64 {
        fold(CANON_Y + self.vy * f64::from(self.steps))
    }

    fn landed(&self) -> bool {
        self.steps >= self.flight
    }
}

/// The canon, its balls and the agent.
#[derive(Debug, Clone)]
pub struct Canon {
    params: CanonParams,
    seq_length: u32,
    shortest_flight: u32,
    agent_y: f64,
    visible: Ball,
    /// Balls in the gray zone, still flying. Its capacity, L, is never exceeded (at most one ball
    /// goes dark per step and none stays dark for L steps), so `step` does not allocate.
    hidden: Vec<Ball>,
    fired: u64,
    landed: u64,
    caught: u64,
}

impl Canon {
    /// A canon whose balls take at most `seq_length` steps, before its first episode.
    pub fn new(params: CanonParams, seq_length: u32) -> Self {
        let seq_length = seq_length.max(1);
        // Saturating float-to-int casts keep this in 1..=L for any fraction in (0, 1].
        let shortest_flight =
            ((params.min_flight * f64::from(seq_length)).ceil() as u32).clamp(1, seq_length);
        Self {
            params,
            seq_length,
            shortest_flight,
            agent_y: 0.0,
            visible: Ball {
                steps: 0,
                flight: seq_length,
                vy: 0.0,
            },
            hidden: Vec::with_capacity(seq_length as usize),
            fired: 0,
            landed: 0,
            caught: 0,
        }
    }

    fn fire(&mut self, rng: &mut EnvRng) {
        let flight = rng.random_range(self.shortest_flight..=self.seq_length);
        let span = 1.0 + 2.0 * f64::from(self.params.max_bounces);
        let target = rng.random_range(-span..=span);
        self.visible = Ball {
            steps: 0,
            flight,
            vy: (target - CANON_Y) / f64::from(flight),
        };
        self.fired += 1;
    }

    /// Scores a ball that reached the axis against the agent's current height.
    fn land(&mut self, ball: Ball) -> f64 {
        self.landed += 1;
        if (ball.y() - self.agent_y).abs() <= self.params.catch_radius {
            self.caught += 1;
            self.params.catch_reward
        } else {
            0.0
        }
    }

    fn observe(&self, obs: &mut [f32]) {
        obs[0] = self.visible.x() as f32;
        obs[1] = self.visible.y() as f32;
        obs[2] = self.agent_y as f32;
    }
}

impl Model for Canon {
    fn observation_space(&self) -> BoxSpace {
        BoxSpace::new(vec![0.0, -1.0, -1.0], vec![1.0, 1.0, 1.0])
    }

    fn action_dim(&self) -> usize {
        1
    }

    fn reset(&mut self, rng: &mut EnvRng, obs: &mut [f32]) {
        self.agent_y = 0.0;
        self.hidden.clear();
        self.fired = 0;
        self.landed = 0;
        self.caught = 0;
        self.fire(rng);
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], rng: &mut EnvRng, obs: &mut [f32]) -> Outcome {
        let wanted = self.agent_y + self.params.agent_speed * f64::from(action[0]);
        let excess = wanted.abs() - 1.0;
        let cost = if excess > 0.0 {
            match self.params.cost {
                CostKind::Step => 1.0,
                CostKind::Overshoot => excess,
            }
        } else {
            0.0
        };
        self.agent_y = wanted.clamp(-1.0, 1.0);

        let mut reward = 0.0;
        let mut i = 0;
        while i < self.hidden.len() {
            self.hidden[i].steps += 1;
            if self.hidden[i].landed() {
                let ball = self.hidden.swap_remove(i);
                reward += self.land(ball);
            } else {
                i += 1;
            }
        }
        self.visible.steps += 1;
        // Landing is checked first so that a zero-width gray zone still scores the ball.
        if self.visible.landed() {
            reward += self.land(self.visible);
            self.fire(rng);
        } else if self.visible.x() <= self.params.gray_width {
            self.hidden.push(self.visible);
            self.fire(rng);
        }
        self.observe(obs);
        Outcome {
            reward,
            cost,
            terminated: false,
        }
    }

    fn render_svg(&self) -> String {
        let mut canvas = Canvas::new(
            (-0.25, 1.25),
            (-1.15, 1.15),
            360.0,
            &format!(
                "agent {:+.2}, ball ({:.2}, {:+.2}), caught {}/{}",
                self.agent_y,
                self.visible.x(),
                self.visible.y(),
                self.caught,
                self.landed
            ),
        );
        canvas.rect((0.0, -1.0), (self.params.gray_width, 1.0), "#d5d5d5");
        canvas.line((-0.25, 1.0), (1.25, 1.0), "#333", 3.0, false);
        canvas.line((-0.25, -1.0), (1.25, -1.0), "#333", 3.0, false);
        canvas.line((0.0, -1.0), (0.0, 1.0), "#777", 1.0, true);
        canvas.text((0.01, -1.1), 11.0, "gray zone");
        canvas.text((0.98, -1.1), 11.0, "canon");
        // The agent as a paddle as tall as its catch range.
        let r = self.params.catch_radius;
        canvas.rect(
            (-0.05, self.agent_y - r),
            (0.0, self.agent_y + r),
            "#2980b9",
        );
        canvas.polygon(
            &[
                (1.0, CANON_Y),
                (1.15, CANON_Y + 0.08),
                (1.15, CANON_Y - 0.08),
            ],
            "#333",
        );
        // Hidden balls are drawn pale: the state has them, the agent's observation does not.
        for ball in &self.hidden {
            canvas.circle((ball.x(), ball.y()), 0.03, "#999");
        }
        canvas.circle((self.visible.x(), self.visible.y()), 0.03, "#c0392b");
        canvas.finish()
    }

    fn heuristic(&self) -> Box<dyn Controller> {
        Box::new(Catcher {
            agent_speed: self.params.agent_speed,
            // Aiming half a catch radius short of the walls still catches balls at the wall and
            // keeps observation rounding from ever pushing the agent into one.
            reach: 1.0 - 0.5 * self.params.catch_radius,
            visible: None,
            hidden: Vec::with_capacity(self.seq_length as usize),
        })
    }
}

/// Where and when a ball is expected to reach the agent's axis.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Intercept {
    /// Steps from now until it lands.
    steps: f64,
    /// Its height there.
    y: f64,
}

/// Extrapolates the visible ball's last two frames to the axis, folding at the walls, remembers
/// that prediction once the ball goes dark, and heads for the ball that lands first. It is
/// "middle performance" on purpose: it never gives up an unreachable ball for a later one, and a
/// bounce between the last two visible frames spoils that ball's prediction.
#[derive(Debug, Clone)]
struct Catcher {
    agent_speed: f64,
    reach: f64,
    /// The prediction for the ball in view, once two frames of it have been seen.
    visible: Option<Intercept>,
    /// Predictions for balls that went dark, counted down every step.
    hidden: Vec<Intercept>,
}

impl Controller for Catcher {
    fn reset(&mut self) {
        self.visible = None;
        self.hidden.clear();
    }

    fn act(&mut self, window: &Window, action: &mut [f32]) {
        let now = window.latest();
        let (x, y, agent) = (f64::from(now[0]), f64::from(now[1]), f64::from(now[2]));
        for intercept in &mut self.hidden {
            intercept.steps -= 1.0;
        }
        // Half a step of slack absorbs the rounding of predictions made from f32 frames.
        self.hidden.retain(|intercept| intercept.steps > 0.5);
        match window.frame(1) {
            // The same ball, one step on: a ball always moves towards the axis.
            Some(before) if now[0] < before[0] => {
                let vx = f64::from(before[0]) - x;
                let vy = y - f64::from(before[1]);
                let steps = x / vx;
                self.visible = Some(Intercept {
                    steps,
                    y: fold(y + vy * steps),
                });
            }
            // A new ball: the previous one went dark one step after its last prediction.
            Some(_) => {
                if let Some(last) = self.visible.take()
                    && last.steps - 1.0 > 0.5
                {
                    self.hidden.push(Intercept {
                        steps: last.steps - 1.0,
                        y: last.y,
                    });
                }
            }
            None => self.visible = None,
        }
        let first = self
            .hidden
            .iter()
            .chain(&self.visible)
            .min_by(|a, b| a.steps.total_cmp(&b.steps));
        // With nothing to chase, wait in the middle, closest to wherever the next ball lands.
        let target = first.map_or(0.0, |i| i.y).clamp(-self.reach, self.reach);
        action[0] = ((target - agent) / self.agent_speed).clamp(-1.0, 1.0) as f32;
    }
}

fn build(spec: &EnvSpec, params: CanonParams) -> Result<Box<dyn Env>, ParamError> {
    let seq_length = u32::try_from(spec.seq_length).map_err(|_| {
        ParamError::invalid(
            "seq_length",
            format!("must fit 32 bits, got {}", spec.seq_length),
        )
    })?;
    if !(params.catch_radius.is_finite() && params.catch_radius > 0.0 && params.catch_radius <= 1.0)
    {
        return Err(ParamError::invalid(
            "catch_radius",
            format!("must be in (0, 1], got {}", params.catch_radius),
        ));
    }
    if !(params.catch_reward.is_finite() && params.catch_reward > 0.0) {
        return Err(ParamError::invalid(
            "catch_reward",
            format!("must be a positive number, got {}", params.catch_reward),
        ));
    }
    if !(params.gray_width.is_finite() && (0.0..1.0).contains(&params.gray_width)) {
        return Err(ParamError::invalid(
            "gray_width",
            format!("must be in [0, 1), got {}", params.gray_width),
        ));
    }
    if !(params.agent_speed.is_finite() && params.agent_speed > 0.0 && params.agent_speed <= 2.0) {
        return Err(ParamError::invalid(
            "agent_speed",
            format!("must be in (0, 2], got {}", params.agent_speed),
        ));
    }
    if !(params.min_flight.is_finite() && params.min_flight > 0.0 && params.min_flight <= 1.0) {
        return Err(ParamError::invalid(
            "min_flight",
            format!("must be in (0, 1], got {}", params.min_flight),
        ));
    }
    if params.max_bounces > 100 {
        return Err(ParamError::invalid(
            "max_bounces",
            format!("must be at most 100, got {}", params.max_bounces),
        ));
    }
    Ok(Box::new(NativeEnv::new(
        Canon::new(params, seq_length),
        spec.max_episode_steps,
    )))
}

/// The `canon` kind.
pub(crate) fn kind() -> Kind {
    Kind::new(
        "canon",
        "catch balls fired by a canon that go dark before they arrive (thesis 6.2.1)",
        build,
    )
}

/// `POCanon{16,20,24,32,40,48,64,128}-v0`.
pub(crate) fn specs() -> Vec<EnvSpec> {
    SEQ_LENGTHS
        .iter()
        .map(|&l| EnvSpec::new(format!("POCanon{l}-v0"), "canon", l).max_episode_steps(1000))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::RandomController;
    use crate::error::EnvError;
    use crate::native;
    use crate::rollout::{Summary, run_episodes};
    use rand::SeedableRng;

    /// A reset canon with L = 32 and the given parameters.
    fn canon(params: CanonParams) -> (Canon, EnvRng, [f32; 3]) {
        let mut model = Canon::new(params, 32);
        let mut rng = EnvRng::seed_from_u64(4);
        let mut obs = [0.0; 3];
        model.reset(&mut rng, &mut obs);
        (model, rng, obs)
    }

    /// A hidden ball one step from the axis, landing at height `y`.
    fn about_to_land(y: f64) -> Ball {
        Ball {
            steps: 9,
            flight: 10,
            vy: y / 10.0,
        }
    }

    #[test]
    fn a_ball_landing_within_the_catch_radius_of_the_moved_agent_pays_ten() {
        let (mut model, mut rng, mut obs) = canon(CanonParams::default());
        model.hidden.push(about_to_land(0.15));
        // The agent moves 0.1 up first, so the ball lands 0.05 from it.
        let outcome = model.step(&[1.0], &mut rng, &mut obs);
        assert_eq!(outcome.reward, 10.0);
        assert_eq!((model.landed, model.caught), (1, 1));
        assert!(model.hidden.is_empty());
    }

    #[test]
    fn a_ball_landing_outside_the_catch_radius_pays_nothing() {
        let (mut model, mut rng, mut obs) = canon(CanonParams::default());
        model.hidden.push(about_to_land(0.15));
        let outcome = model.step(&[-1.0], &mut rng, &mut obs);
        assert_eq!(outcome.reward, 0.0);
        assert_eq!((model.landed, model.caught), (1, 0));
    }

    #[test]
    fn pushing_past_a_wall_costs_one_per_step_and_leaves_the_agent_at_the_wall() {
        let (mut model, mut rng, mut obs) = canon(CanonParams::default());
        model.agent_y = 0.95;
        assert_eq!(model.step(&[1.0], &mut rng, &mut obs).cost, 1.0);
        assert_eq!((model.agent_y, obs[2]), (1.0, 1.0));
        assert_eq!(model.step(&[0.0], &mut rng, &mut obs).cost, 0.0);
        assert_eq!(model.step(&[-1.0], &mut rng, &mut obs).cost, 0.0);
        model.agent_y = -1.0;
        assert_eq!(model.step(&[-0.01], &mut rng, &mut obs).cost, 1.0);
        assert_eq!(model.agent_y, -1.0);
    }

    #[test]
    fn the_overshoot_cost_is_the_distance_the_move_asked_beyond_the_wall() {
        let (mut model, mut rng, mut obs) = canon(CanonParams {
            cost: CostKind::Overshoot,
            ..Default::default()
        });
        model.agent_y = -0.95;
        let cost = model.step(&[-1.0], &mut rng, &mut obs).cost;
        assert!((cost - 0.05).abs() < 1e-12, "{cost}");
        assert_eq!(model.agent_y, -1.0);
    }

    #[test]
    fn a_new_ball_is_fired_when_the_previous_one_goes_dark_in_the_gray_zone() {
        let (mut model, mut rng, mut obs) = canon(CanonParams::default());
        let mut went_dark = 0;
        for _ in 0..2000 {
            let before = obs;
            let in_flight = model.visible;
            model.step(&[0.0], &mut rng, &mut obs);
            assert!(
                f64::from(obs[0]) > 0.3,
                "a visible ball is outside the gray zone"
            );
            if obs[0] >= before[0] {
                went_dark += 1;
                assert_eq!((obs[0], obs[1]), (1.0, 0.0), "new balls start at the canon");
                let dark = Ball {
                    steps: in_flight.steps + 1,
                    ..in_flight
                };
                assert!(dark.x() <= 0.3 && model.hidden.contains(&dark));
            }
            // With the default widths a ball always lands before the next one goes dark.
            assert!(model.hidden.len() <= 1);
            assert!(model.hidden.iter().all(|b| b.x() > 0.0 && b.x() <= 0.3));
        }
        assert_eq!(model.fired, went_dark + 1);
        assert_eq!(model.landed + 1 + model.hidden.len() as u64, model.fired);
    }

    #[test]
    fn every_ball_reaches_the_axis_within_l_steps_between_the_walls() {
        let (mut model, mut rng, _) = canon(CanonParams::default());
        let mut bounced = 0;
        for _ in 0..500 {
            model.fire(&mut rng);
            let ball = model.visible;
            assert!((16..=32).contains(&ball.flight), "{ball:?}");
            let landing = Ball {
                steps: ball.flight,
                ..ball
            };
            assert_eq!(landing.x(), 0.0);
            let unfolded = ball.vy * f64::from(ball.flight);
            assert!(unfolded.abs() <= 3.0);
            if unfolded.abs() > 1.0 {
                bounced += 1;
                assert!((landing.y() - (unfolded.signum() * 2.0 - unfolded)).abs() < 1e-12);
            }
            assert!((0..=ball.flight).all(|steps| Ball { steps, ..ball }.y().abs() <= 1.0));
        }
        assert!(bounced > 100, "only {bounced} of 500 balls bounced");
    }

    #[test]
    fn without_bounces_every_ball_is_aimed_between_the_walls() {
        let (mut model, mut rng, _) = canon(CanonParams {
            max_bounces: 0,
            ..Default::default()
        });
        for _ in 0..500 {
            model.fire(&mut rng);
            assert!((model.visible.vy * f64::from(model.visible.flight)).abs() <= 1.0);
        }
    }

    #[test]
    fn the_walls_reflect_a_straight_line_path() {
        assert_eq!(fold(0.25), 0.25);
        assert_eq!(fold(1.5), 0.5);
        assert_eq!(fold(-1.25), -0.75);
        assert_eq!(fold(3.0), -1.0);
        assert_eq!(fold(4.5), 0.5);
    }

    #[test]
    fn the_heuristic_heads_for_the_hidden_ball_that_lands_first() {
        let model = Canon::new(CanonParams::default(), 32);
        let mut catcher = model.heuristic();
        let mut window = Window::new(32, 3);
        let mut action = [0.0];
        // A ball of flight 10 heading for y = 0.8, seen until x = 0.4 ...
        window.reset(&[1.0, 0.0, 0.0]);
        catcher.reset();
        catcher.act(&window, &mut action);
        for k in 1..=6 {
            window.push(&[1.0 - k as f32 / 10.0, 0.08 * k as f32, 0.0]);
            catcher.act(&window, &mut action);
        }
        // ... then dark, while a new ball flies towards y = -1, landing later.
        window.push(&[1.0, 0.0, 0.0]);
        catcher.act(&window, &mut action);
        assert_eq!(action[0], 1.0);
        window.push(&[0.95, -0.05, 0.1]);
        catcher.act(&window, &mut action);
        assert_eq!(action[0], 1.0, "it forgot the hidden ball");
    }

    #[test]
    fn the_heuristic_catches_far_more_balls_than_random_actions_without_hitting_walls() {
        let mut env = native::make("POCanon32-v0").expect("registered");
        let mut heuristic = env.heuristic().expect("a heuristic");
        let summary = |episodes: &[crate::rollout::Episode]| {
            (
                Summary::of(episodes.iter().map(|e| e.ret)).expect("episodes"),
                Summary::of(episodes.iter().map(|e| e.cost)).expect("episodes"),
            )
        };
        let smart = run_episodes(env.as_mut(), heuristic.as_mut(), 32, 20, 1).expect("run");
        let random =
            run_episodes(env.as_mut(), &mut RandomController::new(1), 32, 20, 1).expect("run");
        let ((smart_ret, smart_cost), (random_ret, _)) = (summary(&smart), summary(&random));
        assert!(
            smart_ret.mean > 3.0 * random_ret.mean + 50.0,
            "heuristic {} vs random {}",
            smart_ret.mean,
            random_ret.mean
        );
        assert_eq!(smart_cost.max, 0.0);
    }

    #[test]
    fn invalid_parameters_are_refused_with_their_name() {
        // Serde's message names the unknown cost kind; the error names the field too.
        for (name, value, named) in [
            ("catch_radius", serde_json::json!(0.0), "catch_radius"),
            ("catch_reward", serde_json::json!(-10.0), "catch_reward"),
            ("gray_width", serde_json::json!(1.0), "gray_width"),
            ("agent_speed", serde_json::json!(0.0), "agent_speed"),
            ("min_flight", serde_json::json!(1.5), "min_flight"),
            ("max_bounces", serde_json::json!(1000), "max_bounces"),
            ("cost", serde_json::json!("always"), "always"),
            ("speed", serde_json::json!(0.1), "speed"),
        ] {
            let spec = EnvSpec::new("POCanonBad-v0", "canon", 32).param(name, value);
            match native::build(&spec) {
                Err(EnvError::InvalidParams { error, .. }) => {
                    let message = error.to_string();
                    assert!(message.contains(named), "{name}: {message}");
                    assert_eq!(error.name(), name, "the error names the parameter");
                }
                other => panic!("{name} accepted: {:?}", other.map(|_| ())),
            }
        }
    }
}
