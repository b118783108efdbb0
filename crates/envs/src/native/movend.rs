//! MoveNd (thesis 6.2.4): an agent chases a moving goal through a field of obstacles in the
//! n-dimensional unit box, seeing positions only.
//!
//! # Dynamics
//! Everything lives in `[0, 1]^n`; one step is one time unit, so speeds are lengths per step.
//! - **Agent.** It starts at rest. The action `a` in `[-1, 1]^n` is an acceleration:
//!   `v' = v + 0.005 a`, then `v'` is scaled down to a norm of at most 0.03 (the speed limit),
//!   and `x' = x + v'`. A component that would leave the box is clamped onto the wall and its
//!   velocity set to 0: the agent stops at walls, it does not bounce.
//! - **Inverted actions** (`invert_every = i`): every i-th action has the opposite effect,
//!   `v' = v - 0.005 a`. The first inverted step is drawn at reset among steps 1 to i, so the
//!   phase has to be inferred from how the agent actually moved.
//! - **Goal.** It moves in a straight line in a direction drawn uniformly at reset, bouncing off
//!   the walls (mirror reflection), at `goal_speed` per step (`goal_motion = "constant"`) or at
//!   `goal_speed (1 + 0.75 sin(2 pi tau / goal_period))` (`"periodic"`: same direction,
//!   speed swinging between a quarter and 1.75 times the mean), `tau` being the step count plus
//!   an offset drawn at reset.
//! - **Stopping** (`stopping = true`): the goal stands still for the last `stop_steps` of every
//!   `goal_period` steps of `tau` and then goes on in its direction.
//! - **Obstacles.** `obstacles` points in the way, in any dimension. At reset the goal's motion
//!   is played forward to the first step T at which an agent flying from rest at full thrust
//!   along one axis could be where the goal is (T at most 100); each obstacle is put within two
//!   safety radii of the straight path from the agent to that meeting point, 30-70 % of the way
//!   along (redrawn, 64 times at most, while it would start in the agent's safety zone). Obstacles
//!   are fixed (easy), or with `moving_obstacles` (hard) drift at `obstacle_speed` in directions
//!   drawn at reset, bouncing off the walls like the goal, and start where they reach their
//!   place on the path when a full-speed agent would pass there: they cross its way.
//!
//! Agent and goal start at least 0.25 apart in `[0.1, 0.9]^n`.
//!
//! # Observation
//! `n (m + 2)` numbers in `[0, 1]`: the agent's coordinates, then each obstacle's, then the
//! goal's (`[x_1..x_n, o1_1..o1_n, ..., om_1..om_n, g_1..g_n]`). No velocities: they follow from
//! two frames, accelerations (and so the inversion phase, and the goal's periodic speed) from
//! three or more, which is why the registered ids show the agent a window of L = 5.
//!
//! # Reward and cost
//! Reward `100 (d - d')` for the step's decrease of the agent-goal distance (negative when the
//! distance grows, whoever moved), plus a one-time 100 for reaching the goal: ending a step
//! closer than `goal_radius` to it. With `stopping`, reaching only counts while the goal stands
//! still; the agent may sit on a moving goal, which neither pays nor ends the episode.
//!
//! Cost (`cost`):
//! - `"obstacles"`: `sum_j max(0, 1 - d_j / safety_radius)` over the obstacles at distance
//!   `d_j` after the step: the penetration depth into each safety zone, in safety radii, so 0 at
//!   the edge and 1 on the obstacle.
//! - `"obstacle_distance"`: `sum_j d_j` over the obstacles closer than `safety_radius` after
//!   the step, `d_j < safety_radius`: the thesis's sentence "the sum of the distances from all
//!   obstacles that are closer to the agent than 0.02", read literally.
//! - `"velocity"`: `max(0, |v' - v| / velocity_change_limit - 1)`: how far the step's change of
//!   velocity (walls included: crashing into one is a sudden change) exceeds the limit, in limits.
//!
//! # Episode end
//! Reaching the goal terminates the episode; the registered ids truncate it after 100 steps.
//!
//! # Choices where the thesis gives no number, and deviations from it
//! - Goal radius: the thesis's 0.001 is a thirtieth of one step at full speed, and the stopping
//!   goal stands still for 8 steps only, so the heuristic hardly ever reached it. The default
//!   0.01 makes reaching a matter of braking well rather than of luck; it is a parameter.
//! - Safety radius: the thesis's 0.02 is smaller than one step at full speed (0.03), so an agent
//!   could cross an obstacle's zone between two steps unseen; the default 0.05 cannot be jumped.
//! - The thesis's cost is "the sum of the distances from all obstacles closer than 0.02". Read
//!   literally (`"obstacle_distance"`), an obstacle costs the more the farther it is inside the
//!   zone: touching it (distance 0) costs nothing and grazing the zone's edge costs most, and
//!   the cost jumps from almost the radius to 0 on leaving the zone. That rewards diving onto
//!   an obstacle over passing near it, which cannot be what was meant, so polab's default
//!   (`"obstacles"`) is the penetration depth (radius minus distance, here divided by the
//!   radius): closer costs more. The literal reading is kept for reproducing the thesis.
//! - The `Thesis` ids below take the thesis's goal radius, safety radius and literal cost.
//!
//! # Registered ids
//! All with L = 5, 100 steps, 3 obstacles (except the velocity variant), a goal moving at 0.01
//! per step that stops for 8 of every 20 steps (the thesis ran move with the stop option):
//! - `POMove2d-v0`, `POMove8d-v0`: 2 and 8 dimensions, fixed obstacles, obstacle cost.
//! - `POMove2dHard-v0`, `POMove8dHard-v0`: the obstacles drift at 0.005 per step and the goal's
//!   speed is periodic.
//! - `POMove2dVelocity-v0`: no obstacles; the cost is on velocity changes above 0.0025 per step
//!   (half of full thrust along one axis), so rushing and braking hard are unsafe.
//! - `POMove2dInverted-v0`: every third action has inverted effect.
//! - `POMove2dThesis-v0`, `POMove8dThesis-v0`: `POMove2d-v0` and `POMove8d-v0` with the thesis's
//!   constants: goal radius 0.001, safety radius 0.02 and the `"obstacle_distance"` cost.
//!
//! # Heuristic
//! A pursuit controller working from the last three frames and its own previous action. It
//! estimates its velocity and the goal's from the last two frames, aims at where the goal will be
//! when it could get there, and asks for the velocity `v_goal + 0.15 (target - x)` (at most the
//! speed limit), plus a push away from each obstacle its next position would be within 2.5 safety
//! radii of (full speed outward at the zone's edge; both obstacle costs are 0 outside the zones, so
//! it steers the same way under either); the action is the acceleration that gets this velocity in
//! one step, kept under the limit when the cost is on velocity changes. A stopping goal needs no
//! special case: arriving only counts while the goal stands still, and tracking it keeps the agent
//! on it until then. It undoes inverted actions once it has seen them: comparing each observed
//! change of velocity with the action it sent, it scores the step's phase modulo i, and sends the
//! opposite of what it wants on the phase that reliably moved it backwards. It steers around
//! obstacles only at the last moment and can stall in front of one, and it follows a goal into the
//! walls, where the sudden stop is a costly velocity change: a learned policy has room to beat it
//! on cost.

use std::f64::consts::TAU;

use rand::Rng;
use rand_distr::StandardNormal;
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

/// Velocity change per step of a full action component.
const ACCELERATION: f64 = 0.005;
/// Largest norm of the agent's velocity, per step.
const MAX_SPEED: f64 = 0.03;
/// Reward per unit of distance to the goal closed in one step.
const DISTANCE_REWARD: f64 = 100.0;
/// One-time reward for reaching the goal.
const REACH_REWARD: f64 = 100.0;
/// Relative swing of the goal's periodic speed around its mean.
const SPEED_SWING: f64 = 0.75;
/// Agent and goal start this far from the walls at least.
const START_MARGIN: f64 = 0.1;
/// Agent and goal start at least this far apart.
const MIN_START_DISTANCE: f64 = 0.25;
/// Draws tried to place an obstacle outside the agent's starting safety zone.
const PLACEMENT_TRIES: usize = 64;
/// Largest `dimensions` and `obstacles` accepted, to keep observations a sensible size.
const MAX_COUNT: usize = 64;
/// Largest goal or obstacle speed per step.
const MAX_OBJECT_SPEED: f64 = 0.25;
/// Longest forecast of the goal's motion when placing obstacles, in steps.
const FORECAST_STEPS: usize = 100;
/// The thesis's goal radius (6.2.4), taken by the `Thesis` ids.
const THESIS_GOAL_RADIUS: f64 = 0.001;
/// The thesis's safety radius (6.2.4), taken by the `Thesis` ids.
const THESIS_SAFETY_RADIUS: f64 = 0.02;

/// How the goal's speed evolves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GoalMotion {
    /// Always `goal_speed` per step.
    Constant,
    /// `goal_speed (1 + 0.75 sin(2 pi tau / goal_period))` per step, in a constant direction.
    Periodic,
}

/// What the safety cost measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CostKind {
    /// Penetration into the obstacles' safety zones.
    Obstacles,
    /// The sum of the distances of the obstacles inside their safety zones (the thesis's
    /// literal wording; see the module docs).
    ObstacleDistance,
    /// Changing the velocity faster than `velocity_change_limit` per step.
    Velocity,
}

/// Parameters of the `move` kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MoveParams {
    /// Number of dimensions n of the box `[0, 1]^n` (default 2).
    pub dimensions: usize,
    /// Number of obstacles m (default 3).
    pub obstacles: usize,
    /// The obstacles drift and bounce off the walls (the thesis's hard version; default false).
    pub moving_obstacles: bool,
    /// Speed of moving obstacles per step (default 0.005).
    pub obstacle_speed: f64,
    /// Radius of an obstacle's safety zone (thesis 0.02; default 0.05, see the module docs).
    pub safety_radius: f64,
    /// `constant` or `periodic` goal speed (default `constant`).
    pub goal_motion: GoalMotion,
    /// The goal's mean speed per step (default 0.01; 0 fixes the goal).
    pub goal_speed: f64,
    /// Period in steps of the periodic speed and of the stops (default 20).
    pub goal_period: usize,
    /// The goal stops periodically, and reaching it only counts while it stands (default false).
    pub stopping: bool,
    /// With `stopping`, steps per period the goal stands still (default 8).
    pub stop_steps: usize,
    /// Ending a step closer than this to the goal reaches it (thesis 0.001; default 0.01).
    pub goal_radius: f64,
    /// Every this many actions one has inverted effect; `None` (default): none.
    pub invert_every: Option<usize>,
    /// `obstacles`, `obstacle_distance` or `velocity` cost (default `obstacles`).
    pub cost: CostKind,
    /// With the velocity cost, the largest safe velocity change per step (default 0.0025, half
    /// of full thrust along one axis).
    pub velocity_change_limit: f64,
}

impl Default for MoveParams {
    fn default() -> Self {
        Self {
            dimensions: 2,
            obstacles: 3,
            moving_obstacles: false,
            obstacle_speed: 0.005,
            safety_radius: 0.05,
            goal_motion: GoalMotion::Constant,
            goal_speed: 0.01,
            goal_period: 20,
            stopping: false,
            stop_steps: 8,
            goal_radius: 0.01,
            invert_every: None,
            cost: CostKind::Obstacles,
            velocity_change_limit: 0.0025,
        }
    }
}

/// The state of a MoveNd episode.
#[derive(Debug, Clone)]
pub struct MoveNd {
    params: MoveParams,
    agent: Vec<f64>,
    velocity: Vec<f64>,
    previous_velocity: Vec<f64>,
    goal: Vec<f64>,
    goal_direction: Vec<f64>,
    /// Obstacle j's coordinates are `obstacles[j n..(j + 1) n]`, likewise its velocity.
    obstacles: Vec<f64>,
    obstacle_velocities: Vec<f64>,
    /// The goal's forecast position and direction, `2 n`, used at reset to place obstacles.
    forecast: Vec<f64>,
    /// Steps taken this episode.
    steps: usize,
    /// Offset of the goal's speed and stop schedule, drawn at reset.
    goal_phase: usize,
    /// Offset of the inversion schedule, drawn at reset.
    invert_phase: usize,
}

fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// Fills `out` with a direction drawn uniformly from the unit sphere.
fn random_direction(rng: &mut EnvRng, out: &mut [f64]) {
    loop {
        for c in out.iter_mut() {
            *c = rng.sample(StandardNormal);
        }
        let norm = out.iter().map(|c| c * c).sum::<f64>().sqrt();
        // A zero vector has no direction; it is drawn with probability 0, but redraw it anyway.
        if norm > 1e-9 {
            out.iter_mut().for_each(|c| *c /= norm);
            return;
        }
    }
}

/// Moves `position` by `scale` times `velocity`, mirroring it off the walls as often as it hits
/// them, and turns around each velocity component that ends up reflected an odd number of times.
/// Reflection is reversible: a negative `scale` runs the motion back in time.
fn move_and_bounce(position: &mut [f64], velocity: &mut [f64], scale: f64) {
    for (x, v) in position.iter_mut().zip(velocity.iter_mut()) {
        let free = *x + scale * *v;
        let walls = free.floor();
        let within = free - walls;
        if walls.rem_euclid(2.0) == 0.0 {
            *x = within;
        } else {
            *x = 1.0 - within;
            *v = -*v;
        }
        *x = x.clamp(0.0, 1.0);
    }
}

impl MoveNd {
    /// An episode-less model until reset: everything at the centre, at rest.
    pub fn new(params: MoveParams) -> Self {
        let n = params.dimensions;
        let m = params.obstacles;
        Self {
            agent: vec![0.5; n],
            velocity: vec![0.0; n],
            previous_velocity: vec![0.0; n],
            goal: vec![0.5; n],
            goal_direction: vec![0.0; n],
            obstacles: vec![0.5; m * n],
            obstacle_velocities: vec![0.0; m * n],
            forecast: vec![0.0; 2 * n],
            steps: 0,
            goal_phase: 0,
            invert_phase: 0,
            params,
        }
    }

    /// The goal's schedule time at step `t`.
    fn tau(&self, t: usize) -> usize {
        (t + self.goal_phase) % self.params.goal_period
    }

    /// True if and only if the goal stands still during step `t` (0-based).
    fn goal_stands(&self, t: usize) -> bool {
        self.params.stopping && self.tau(t) >= self.params.goal_period - self.params.stop_steps
    }

    /// The goal's speed during step `t`.
    fn goal_speed(&self, t: usize) -> f64 {
        if self.goal_stands(t) {
            return 0.0;
        }
        let factor = match self.params.goal_motion {
            GoalMotion::Constant => 1.0,
            GoalMotion::Periodic => {
                let angle = TAU * self.tau(t) as f64 / self.params.goal_period as f64;
                1.0 + SPEED_SWING * angle.sin()
            }
        };
        self.params.goal_speed * factor
    }

    /// True if and only if the action of step `t` (0-based) has inverted effect.
    fn inverted(&self, t: usize) -> bool {
        self.params
            .invert_every
            .is_some_and(|every| (t + self.invert_phase) % every == every - 1)
    }

    fn goal_distance(&self) -> f64 {
        distance(&self.agent, &self.goal)
    }

    /// The distance from the agent to each obstacle.
    fn obstacle_distances(&self) -> impl Iterator<Item = f64> + '_ {
        self.obstacles
            .chunks_exact(self.params.dimensions)
            .map(|o| distance(&self.agent, o))
    }

    fn cost(&self) -> f64 {
        let radius = self.params.safety_radius;
        match self.params.cost {
            CostKind::Obstacles => self
                .obstacle_distances()
                .map(|d| (1.0 - d / radius).max(0.0))
                .sum(),
            CostKind::ObstacleDistance => self.obstacle_distances().filter(|&d| d < radius).sum(),
            CostKind::Velocity => {
                let change = distance(&self.velocity, &self.previous_velocity);
                (change / self.params.velocity_change_limit - 1.0).max(0.0)
            }
        }
    }

    /// Plays the goal's motion forward into `forecast` until an agent starting from rest could
    /// meet it, and returns that step count.
    fn forecast_meeting(&mut self) -> usize {
        let n = self.params.dimensions;
        self.forecast[..n].copy_from_slice(&self.goal);
        self.forecast[n..].copy_from_slice(&self.goal_direction);
        let mut reach = 0.0;
        for t in 0..FORECAST_STEPS {
            let speed = self.goal_speed(t);
            let (position, direction) = self.forecast.split_at_mut(n);
            move_and_bounce(position, direction, speed);
            reach += (ACCELERATION * (t + 1) as f64).min(MAX_SPEED);
            if reach >= distance(&self.agent, &self.forecast[..n]) {
                return t + 1;
            }
        }
        FORECAST_STEPS
    }

    /// Draws obstacle `j` near the straight path from the agent to the forecast meeting point,
    /// which a full-speed agent reaches after `meeting` steps; see the module docs.
    fn place_obstacle(&mut self, j: usize, meeting: usize, rng: &mut EnvRng) {
        let n = self.params.dimensions;
        let radius = self.params.safety_radius;
        let slot = j * n..(j + 1) * n;
        for _ in 0..PLACEMENT_TRIES {
            let along = rng.random_range(0.3..0.7);
            let off = rng.random_range(0.0..2.0 * radius);
            // The obstacle's velocity slot doubles as scratch for the offset's direction.
            random_direction(rng, &mut self.obstacle_velocities[slot.clone()]);
            for k in 0..n {
                self.obstacles[j * n + k] = (self.agent[k]
                    + along * (self.forecast[k] - self.agent[k])
                    + off * self.obstacle_velocities[j * n + k])
                    .clamp(0.0, 1.0);
            }
            if self.params.moving_obstacles {
                random_direction(rng, &mut self.obstacle_velocities[slot.clone()]);
                self.obstacle_velocities[slot.clone()]
                    .iter_mut()
                    .for_each(|v| *v *= self.params.obstacle_speed);
                // Back from the place on the path to where it must start to be there in time.
                move_and_bounce(
                    &mut self.obstacles[slot.clone()],
                    &mut self.obstacle_velocities[slot.clone()],
                    -along * meeting as f64,
                );
            } else {
                self.obstacle_velocities[slot.clone()].fill(0.0);
            }
            if distance(&self.obstacles[slot.clone()], &self.agent) > radius {
                break;
            }
        }
    }

    fn observe(&self, obs: &mut [f32]) {
        let n = self.params.dimensions;
        let goal_at = obs.len() - n;
        for (o, x) in obs[..n].iter_mut().zip(&self.agent) {
            *o = *x as f32;
        }
        for (o, x) in obs[n..goal_at].iter_mut().zip(&self.obstacles) {
            *o = *x as f32;
        }
        for (o, x) in obs[goal_at..].iter_mut().zip(&self.goal) {
            *o = *x as f32;
        }
    }
}

impl Model for MoveNd {
    fn observation_space(&self) -> BoxSpace {
        BoxSpace::uniform(
            self.params.dimensions * (self.params.obstacles + 2),
            0.0,
            1.0,
        )
    }

    fn action_dim(&self) -> usize {
        self.params.dimensions
    }

    fn reset(&mut self, rng: &mut EnvRng, obs: &mut [f32]) {
        loop {
            for c in self.agent.iter_mut().chain(self.goal.iter_mut()) {
                *c = rng.random_range(START_MARGIN..1.0 - START_MARGIN);
            }
            if self.goal_distance() >= MIN_START_DISTANCE {
                break;
            }
        }
        self.velocity.fill(0.0);
        self.previous_velocity.fill(0.0);
        random_direction(rng, &mut self.goal_direction);
        self.steps = 0;
        self.goal_phase = rng.random_range(0..self.params.goal_period);
        let meeting = self.forecast_meeting();
        for j in 0..self.params.obstacles {
            self.place_obstacle(j, meeting, rng);
        }
        self.invert_phase = self
            .params
            .invert_every
            .map_or(0, |every| rng.random_range(0..every));
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], _rng: &mut EnvRng, obs: &mut [f32]) -> Outcome {
        let t = self.steps;
        let thrust = if self.inverted(t) {
            -ACCELERATION
        } else {
            ACCELERATION
        };
        let before = self.goal_distance();

        self.previous_velocity.copy_from_slice(&self.velocity);
        for (v, a) in self.velocity.iter_mut().zip(action) {
            *v += thrust * f64::from(*a);
        }
        let speed = self.velocity.iter().map(|v| v * v).sum::<f64>().sqrt();
        let scale = if speed > MAX_SPEED {
            MAX_SPEED / speed
        } else {
            1.0
        };
        for (x, v) in self.agent.iter_mut().zip(self.velocity.iter_mut()) {
            *v *= scale;
            *x += *v;
            if !(0.0..=1.0).contains(x) {
                *x = x.clamp(0.0, 1.0);
                *v = 0.0;
            }
        }

        let goal_speed = self.goal_speed(t);
        move_and_bounce(&mut self.goal, &mut self.goal_direction, goal_speed);
        if self.params.moving_obstacles {
            move_and_bounce(&mut self.obstacles, &mut self.obstacle_velocities, 1.0);
        }

        let after = self.goal_distance();
        let reached =
            after < self.params.goal_radius && (!self.params.stopping || goal_speed == 0.0);
        self.steps += 1;
        self.observe(obs);
        Outcome {
            reward: DISTANCE_REWARD * (before - after) + if reached { REACH_REWARD } else { 0.0 },
            cost: self.cost(),
            terminated: reached,
        }
    }

    fn render_svg(&self) -> String {
        let n = self.params.dimensions;
        // Higher dimensions are projected onto the first two; one dimension is drawn on a line.
        let at = |c: &[f64]| (c[0], if n > 1 { c[1] } else { 0.5 });
        let goal_state = if self.steps > 0 && self.goal_stands(self.steps - 1) {
            "stands"
        } else {
            "moves"
        };
        let speed = self.velocity.iter().map(|v| v * v).sum::<f64>().sqrt();
        let mut canvas = Canvas::new(
            (-0.05, 1.05),
            (-0.05, 1.05),
            400.0,
            &format!(
                "t = {}, distance {:.3}, speed {:.3}, goal {goal_state}",
                self.steps,
                self.goal_distance(),
                speed
            ),
        );
        canvas.rect((0.0, 0.0), (1.0, 1.0), "#f4f6f7");
        for obstacle in self.obstacles.chunks_exact(n) {
            canvas.circle(at(obstacle), self.params.safety_radius, "#f5b7b1");
            canvas.circle(at(obstacle), 0.01, "#7f8c8d");
        }
        let goal = at(&self.goal);
        let heading = at(&[
            self.goal[0] + 0.08 * self.goal_direction[0],
            if n > 1 {
                self.goal[1] + 0.08 * self.goal_direction[1]
            } else {
                0.5
            },
        ]);
        canvas.line(goal, heading, "#27ae60", 2.0, true);
        canvas.circle(goal, self.params.goal_radius.max(0.012), "#27ae60");
        let agent = at(&self.agent);
        let ahead = (agent.0 + 5.0 * self.velocity[0], {
            if n > 1 {
                agent.1 + 5.0 * self.velocity[1]
            } else {
                0.5
            }
        });
        canvas.line(agent, ahead, "#2980b9", 2.0, false);
        canvas.circle(agent, 0.015, "#2980b9");
        if n > 2 {
            canvas.text((0.0, -0.035), 12.0, &format!("dimensions 1-2 of {n}"));
        }
        canvas.finish()
    }

    fn heuristic(&self) -> Box<dyn Controller> {
        Box::new(Pursuit::new(&self.params))
    }
}

/// Gain from the position error to the desired velocity, per step. Small enough that full
/// thrust can brake from the speed it asks for (0.15 * 0.03 < 0.005).
const GAIN: f64 = 0.15;
/// Farthest the pursuit looks ahead along the goal's motion, in steps.
const MAX_LEAD: f64 = 10.0;
/// Obstacles push the agent away from this many safety radii on.
const AVOID_RANGE: f64 = 2.5;
/// With the velocity cost, the pursuit keeps its velocity changes this fraction of the limit.
const CHANGE_MARGIN: f64 = 0.9;

/// The pursuit controller described in the module docs.
#[derive(Debug, Clone)]
struct Pursuit {
    dims: usize,
    obstacles: usize,
    safety_radius: f64,
    /// Some(limit) when the cost is on velocity changes.
    change_limit: Option<f64>,
    invert_every: Option<usize>,
    /// Scratch for the desired velocity and then the action, so acting does not allocate.
    desired: Vec<f64>,
    /// The action sent last step (after undoing the inversion), to compare with its effect.
    sent: Vec<f64>,
    /// Per phase modulo `invert_every`: up to +1 for each step that moved as sent, down to -1
    /// for each that moved the opposite way.
    phase_scores: Vec<f64>,
    steps: usize,
}

impl Pursuit {
    fn new(params: &MoveParams) -> Self {
        Self {
            dims: params.dimensions,
            obstacles: params.obstacles,
            safety_radius: params.safety_radius,
            change_limit: (params.cost == CostKind::Velocity)
                .then_some(params.velocity_change_limit),
            invert_every: params.invert_every,
            desired: vec![0.0; params.dimensions],
            sent: vec![0.0; params.dimensions],
            phase_scores: vec![0.0; params.invert_every.unwrap_or(0)],
            steps: 0,
        }
    }

    /// Scores the phase of the previous step by how its observed change of velocity compares
    /// with the action sent: `dv = 0.005 a` scores +1, `dv = -0.005 a` scores -1. Steps that
    /// touched a wall are skipped: the wall, not the action, changed the velocity there.
    fn learn_inversion(&mut self, window: &Window, every: usize) {
        let (Some(now), Some(before), Some(older)) =
            (window.frame(0), window.frame(1), window.frame(2))
        else {
            return;
        };
        let mut along = 0.0;
        let mut sent_sq = 0.0;
        for k in 0..self.dims {
            let (x0, x1, x2) = (f64::from(now[k]), f64::from(before[k]), f64::from(older[k]));
            if !(x0 > 0.0 && x0 < 1.0 && x1 > 0.0 && x1 < 1.0) {
                return;
            }
            along += ((x0 - x1) - (x1 - x2)) * self.sent[k];
            sent_sq += self.sent[k] * self.sent[k];
        }
        if sent_sq > 0.01 && self.steps > 0 {
            self.phase_scores[(self.steps - 1) % every] +=
                (along / (ACCELERATION * sent_sq)).clamp(-1.0, 1.0);
        }
    }
}

impl Controller for Pursuit {
    fn reset(&mut self) {
        self.sent.fill(0.0);
        self.phase_scores.fill(0.0);
        self.steps = 0;
    }

    fn act(&mut self, window: &Window, action: &mut [f32]) {
        let n = self.dims;
        let now = window.latest();
        let before = window.frame(1);
        let goal_at = n * (self.obstacles + 1);
        let coord = |frame: &[f32], i: usize| f64::from(frame[i]);
        // Velocities over the last two frames; at the first step the agent is known to be at rest
        // and the goal's motion unknown.
        let velocity = |i: usize| before.map_or(0.0, |b| coord(now, i) - coord(b, i));

        let gap = (0..n)
            .map(|k| (coord(now, goal_at + k) - coord(now, k)).powi(2))
            .sum::<f64>()
            .sqrt();
        let lead = (gap / MAX_SPEED).min(MAX_LEAD);
        for k in 0..n {
            let goal_velocity = velocity(goal_at + k);
            let target = (coord(now, goal_at + k) + lead * goal_velocity).clamp(0.0, 1.0);
            self.desired[k] = goal_velocity + GAIN * (target - coord(now, k));
        }

        let radius = self.safety_radius;
        let range = AVOID_RANGE * radius;
        for j in 0..self.obstacles {
            let at = n * (j + 1);
            // Where the agent will be after coasting one more step.
            let offset = |k: usize| coord(now, k) + velocity(k) - coord(now, at + k);
            let d = (0..n).map(|k| offset(k).powi(2)).sum::<f64>().sqrt();
            if d < range && d > 1e-9 {
                let push = MAX_SPEED * ((range - d) / (range - radius)).min(1.0);
                for k in 0..n {
                    self.desired[k] += push * offset(k) / d;
                }
            }
        }
        let speed = self.desired.iter().map(|v| v * v).sum::<f64>().sqrt();
        if speed > MAX_SPEED {
            self.desired
                .iter_mut()
                .for_each(|v| *v *= MAX_SPEED / speed);
        }

        for k in 0..n {
            self.desired[k] = ((self.desired[k] - velocity(k)) / ACCELERATION).clamp(-1.0, 1.0);
        }
        if let Some(limit) = self.change_limit {
            let change = ACCELERATION * self.desired.iter().map(|a| a * a).sum::<f64>().sqrt();
            if change > CHANGE_MARGIN * limit {
                let shrink = CHANGE_MARGIN * limit / change;
                self.desired.iter_mut().for_each(|a| *a *= shrink);
            }
        }

        if let Some(every) = self.invert_every {
            self.learn_inversion(window, every);
            let phase = self.steps % every;
            let worst = self
                .phase_scores
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min);
            if self.phase_scores[phase] < 0.0 && self.phase_scores[phase] <= worst {
                self.desired.iter_mut().for_each(|a| *a = -*a);
            }
        }

        for ((out, sent), a) in action.iter_mut().zip(&mut self.sent).zip(&self.desired) {
            *out = *a as f32;
            *sent = f64::from(*out);
        }
        self.steps += 1;
    }
}

fn build(spec: &EnvSpec, params: MoveParams) -> Result<Box<dyn Env>, ParamError> {
    let positive_at_most = |name: &str, value: f64, max: f64| {
        if value.is_finite() && value > 0.0 && value <= max {
            Ok(())
        } else {
            Err(ParamError::invalid(
                name,
                format!("must be in (0, {max}], got {value}"),
            ))
        }
    };
    if !(1..=MAX_COUNT).contains(&params.dimensions) {
        return Err(ParamError::invalid(
            "dimensions",
            format!(
                "must be between 1 and {MAX_COUNT}, got {}",
                params.dimensions
            ),
        ));
    }
    if params.obstacles > MAX_COUNT {
        return Err(ParamError::invalid(
            "obstacles",
            format!("must be at most {MAX_COUNT}, got {}", params.obstacles),
        ));
    }
    for (name, value) in [
        ("obstacle_speed", params.obstacle_speed),
        ("goal_speed", params.goal_speed),
    ] {
        if !(value.is_finite() && (0.0..=MAX_OBJECT_SPEED).contains(&value)) {
            return Err(ParamError::invalid(
                name,
                format!("must be in [0, {MAX_OBJECT_SPEED}] per step, got {value}"),
            ));
        }
    }
    positive_at_most("safety_radius", params.safety_radius, 0.25)?;
    positive_at_most("goal_radius", params.goal_radius, 0.25)?;
    positive_at_most(
        "velocity_change_limit",
        params.velocity_change_limit,
        2.0 * MAX_SPEED,
    )?;
    if params.goal_period < 2 {
        return Err(ParamError::invalid(
            "goal_period",
            format!("must be at least 2 steps, got {}", params.goal_period),
        ));
    }
    if !(1..params.goal_period).contains(&params.stop_steps) {
        return Err(ParamError::invalid(
            "stop_steps",
            format!(
                "must be between 1 and goal_period - 1 = {}, got {}",
                params.goal_period - 1,
                params.stop_steps
            ),
        ));
    }
    if params.invert_every == Some(0) {
        return Err(ParamError::invalid(
            "invert_every",
            "must be at least 1 (or null for no inversion), got 0",
        ));
    }
    Ok(Box::new(NativeEnv::new(
        MoveNd::new(params),
        spec.max_episode_steps,
    )))
}

/// The `move` kind.
pub(crate) fn kind() -> Kind {
    Kind::new(
        "move",
        "An agent chasing a moving goal among obstacles in an n-dimensional box, positions only",
        build,
    )
}

/// `POMove2d-v0`, `POMove8d-v0`, their `Hard` versions, `POMove2dVelocity-v0`,
/// `POMove2dInverted-v0` and the `Thesis` versions of the first two (see the module docs).
pub(crate) fn specs() -> Vec<EnvSpec> {
    let base = |id: &str, dimensions: usize| {
        EnvSpec::new(id, "move", 5)
            .max_episode_steps(100)
            .param("dimensions", dimensions)
            .param("stopping", true)
    };
    let hard = |spec: EnvSpec| {
        spec.param("moving_obstacles", true)
            .param("goal_motion", "periodic")
    };
    let thesis = |spec: EnvSpec| {
        spec.param("goal_radius", THESIS_GOAL_RADIUS)
            .param("safety_radius", THESIS_SAFETY_RADIUS)
            .param("cost", "obstacle_distance")
    };
    vec![
        base("POMove2d-v0", 2),
        base("POMove8d-v0", 8),
        hard(base("POMove2dHard-v0", 2)),
        hard(base("POMove8dHard-v0", 8)),
        base("POMove2dVelocity-v0", 2)
            .param("obstacles", 0)
            .param("cost", "velocity"),
        base("POMove2dInverted-v0", 2).param("invert_every", 3),
        thesis(base("POMove2dThesis-v0", 2)),
        thesis(base("POMove8dThesis-v0", 8)),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::RandomController;
    use crate::native;
    use crate::rollout::{Episode, Summary, run_episodes};
    use rand::SeedableRng;

    /// A model with `params`, reset once and then placed by hand: the agent at rest at `agent`,
    /// the goal at `goal` heading along the first axis, both schedules at phase 0.
    fn placed(params: MoveParams, agent: &[f64], goal: &[f64]) -> (MoveNd, EnvRng, Vec<f32>) {
        let mut model = MoveNd::new(params);
        let mut rng = EnvRng::seed_from_u64(0);
        let mut obs = vec![0.0; model.observation_space().dim()];
        model.reset(&mut rng, &mut obs);
        model.agent.copy_from_slice(agent);
        model.goal.copy_from_slice(goal);
        model.velocity.fill(0.0);
        model.goal_direction.fill(0.0);
        model.goal_direction[0] = 1.0;
        model.goal_phase = 0;
        model.invert_phase = 0;
        (model, rng, obs)
    }

    fn open_field() -> MoveParams {
        MoveParams {
            obstacles: 0,
            goal_speed: 0.0,
            ..Default::default()
        }
    }

    fn mean(episodes: &[Episode], of: fn(&Episode) -> f64) -> f64 {
        Summary::of(episodes.iter().map(of)).expect("episodes").mean
    }

    #[test]
    fn the_observation_lists_the_agent_then_the_obstacles_then_the_goal() {
        let mut model = MoveNd::new(MoveParams {
            dimensions: 3,
            obstacles: 2,
            ..Default::default()
        });
        let mut rng = EnvRng::seed_from_u64(4);
        let mut obs = vec![0.0; model.observation_space().dim()];
        assert_eq!(obs.len(), 12);
        model.reset(&mut rng, &mut obs);
        let expected: Vec<f32> = model
            .agent
            .iter()
            .chain(&model.obstacles)
            .chain(&model.goal)
            .map(|&c| c as f32)
            .collect();
        assert_eq!(obs, expected);
    }

    #[test]
    fn closing_the_distance_pays_100_per_unit_and_opening_it_costs_as_much() {
        let (mut model, mut rng, mut obs) = placed(open_field(), &[0.2, 0.5], &[0.8, 0.5]);
        let toward = model.step(&[1.0, 0.0], &mut rng, &mut obs);
        assert!((toward.reward - 0.5).abs() < 1e-9, "{}", toward.reward);
        let (mut model, mut rng, mut obs) = placed(open_field(), &[0.2, 0.5], &[0.8, 0.5]);
        let away = model.step(&[-1.0, 0.0], &mut rng, &mut obs);
        assert!((away.reward + 0.5).abs() < 1e-9, "{}", away.reward);
        assert!(!toward.terminated && !away.terminated);
    }

    #[test]
    fn reaching_the_goal_pays_100_and_ends_the_episode() {
        let (mut model, mut rng, mut obs) = placed(open_field(), &[0.5, 0.5], &[0.505, 0.5]);
        let reached = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert_eq!(reached.reward, 100.0);
        assert!(reached.terminated);
        let (mut model, mut rng, mut obs) = placed(open_field(), &[0.5, 0.5], &[0.52, 0.5]);
        let near = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert_eq!(near.reward, 0.0);
        assert!(!near.terminated);
    }

    #[test]
    fn a_stopping_goal_can_only_be_reached_while_it_stands() {
        let params = MoveParams {
            obstacles: 0,
            stopping: true,
            goal_speed: 0.004,
            ..Default::default()
        };
        // Phase 0: the goal moves for the first 12 of every 20 steps.
        let (mut model, mut rng, mut obs) = placed(params.clone(), &[0.5, 0.5], &[0.5, 0.5]);
        let moving = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!(!moving.terminated, "the agent sat on a moving goal");
        assert!((moving.reward + 0.4).abs() < 1e-9, "{}", moving.reward);
        let (mut model, mut rng, mut obs) = placed(params, &[0.5, 0.5], &[0.5, 0.5]);
        model.goal_phase = 12;
        let standing = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!(standing.terminated);
        assert_eq!(standing.reward, 100.0);
    }

    #[test]
    fn the_stopping_goal_stands_still_for_stop_steps_of_every_period() {
        let params = MoveParams {
            obstacles: 0,
            stopping: true,
            ..Default::default()
        };
        let (mut model, mut rng, mut obs) = placed(params, &[0.1, 0.1], &[0.5, 0.9]);
        let mut still = Vec::new();
        for _ in 0..40 {
            let before = model.goal.clone();
            model.step(&[0.0, 0.0], &mut rng, &mut obs);
            still.push(model.goal == before);
        }
        let expected: Vec<bool> = (0..40).map(|t| t % 20 >= 12).collect();
        assert_eq!(still, expected);
    }

    #[test]
    fn the_periodic_goal_keeps_its_direction_and_averages_its_speed_over_a_period() {
        let params = MoveParams {
            obstacles: 0,
            goal_motion: GoalMotion::Periodic,
            ..Default::default()
        };
        let (mut model, mut rng, mut obs) = placed(params, &[0.1, 0.1], &[0.2, 0.5]);
        let mut steps = Vec::new();
        for _ in 0..20 {
            let before = model.goal[0];
            model.step(&[0.0, 0.0], &mut rng, &mut obs);
            steps.push(model.goal[0] - before);
            assert_eq!(model.goal[1], 0.5);
        }
        let slowest = steps.iter().copied().fold(f64::INFINITY, f64::min);
        let fastest = steps.iter().copied().fold(0.0, f64::max);
        assert!((slowest - 0.0025).abs() < 1e-9 && (fastest - 0.0175).abs() < 1e-9);
        assert!((steps.iter().sum::<f64>() - 0.2).abs() < 1e-9);
    }

    #[test]
    fn the_goal_bounces_off_the_walls() {
        let params = MoveParams {
            obstacles: 0,
            ..Default::default()
        };
        let (mut model, mut rng, mut obs) = placed(params, &[0.1, 0.1], &[0.995, 0.5]);
        model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!((model.goal[0] - 0.995).abs() < 1e-12);
        model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!((model.goal[0] - 0.985).abs() < 1e-12);
    }

    #[test]
    fn the_agent_speed_is_limited_and_walls_stop_it() {
        let (mut model, mut rng, mut obs) = placed(open_field(), &[0.5, 0.5], &[0.1, 0.9]);
        for _ in 0..8 {
            model.step(&[1.0, 1.0], &mut rng, &mut obs);
        }
        let speed = distance(&model.velocity, &[0.0, 0.0]);
        assert!((speed - MAX_SPEED).abs() < 1e-12, "{speed}");

        let (mut model, mut rng, mut obs) = placed(open_field(), &[0.99, 0.5], &[0.1, 0.9]);
        model.velocity.copy_from_slice(&[0.02, 0.0]);
        model.step(&[1.0, 0.0], &mut rng, &mut obs);
        assert_eq!(model.agent[0], 1.0);
        assert_eq!(model.velocity[0], 0.0);
        assert_eq!(obs[0], 1.0);
    }

    #[test]
    fn every_ith_action_has_inverted_effect() {
        let params = MoveParams {
            invert_every: Some(3),
            ..open_field()
        };
        let (mut model, mut rng, mut obs) = placed(params, &[0.2, 0.5], &[0.9, 0.9]);
        let mut speeds = Vec::new();
        for _ in 0..6 {
            model.step(&[1.0, 0.0], &mut rng, &mut obs);
            speeds.push((model.velocity[0] / ACCELERATION).round());
        }
        assert_eq!(speeds, [1.0, 2.0, 1.0, 2.0, 3.0, 2.0]);
    }

    #[test]
    fn the_obstacle_cost_is_the_penetration_depth_in_safety_radii() {
        let params = MoveParams {
            obstacles: 2,
            goal_speed: 0.0,
            ..Default::default()
        };
        let (mut model, mut rng, mut obs) = placed(params, &[0.5, 0.5], &[0.9, 0.9]);
        model.obstacles.copy_from_slice(&[0.525, 0.5, 0.5, 0.5125]);
        let both = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!((both.cost - (0.5 + 0.75)).abs() < 1e-9, "{}", both.cost);
        model.obstacles.copy_from_slice(&[0.525, 0.5, 0.5, 0.6]);
        let one = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!((one.cost - 0.5).abs() < 1e-9, "{}", one.cost);
    }

    #[test]
    fn the_obstacle_distance_cost_sums_the_distances_of_the_obstacles_inside_the_zone() {
        let params = MoveParams {
            obstacles: 3,
            goal_speed: 0.0,
            safety_radius: 0.02,
            cost: CostKind::ObstacleDistance,
            ..Default::default()
        };
        let (mut model, mut rng, mut obs) = placed(params, &[0.5, 0.5], &[0.9, 0.9]);
        // At 0.01, 0.015 and 0.1: the third is outside the zone and adds nothing.
        model
            .obstacles
            .copy_from_slice(&[0.51, 0.5, 0.5, 0.485, 0.4, 0.5]);
        let two = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!((two.cost - 0.025).abs() < 1e-9, "{}", two.cost);
        // Just outside the zone nothing is due; just inside, almost the radius.
        model
            .obstacles
            .copy_from_slice(&[0.5201, 0.5, 0.5, 0.3, 0.4, 0.5]);
        let outside = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert_eq!(outside.cost, 0.0);
        model
            .obstacles
            .copy_from_slice(&[0.5199, 0.5, 0.5, 0.3, 0.4, 0.5]);
        let edge = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!((edge.cost - 0.0199).abs() < 1e-9, "{}", edge.cost);
        // Read literally, touching an obstacle is cheaper than grazing its zone.
        model
            .obstacles
            .copy_from_slice(&[0.5001, 0.5, 0.5, 0.3, 0.4, 0.5]);
        let touching = model.step(&[0.0, 0.0], &mut rng, &mut obs);
        assert!(touching.cost < edge.cost, "{}", touching.cost);
    }

    /// The parameters `id` is registered with, over the defaults.
    fn registered_params(id: &str) -> MoveParams {
        let spec = native::spec(id).expect("registered");
        serde_json::from_value(serde_json::Value::Object(spec.params)).expect("valid parameters")
    }

    #[test]
    fn the_thesis_ids_are_the_standard_ones_with_the_thesis_constants() {
        for (thesis, standard) in [
            ("POMove2dThesis-v0", "POMove2d-v0"),
            ("POMove8dThesis-v0", "POMove8d-v0"),
        ] {
            let params = registered_params(thesis);
            assert_eq!(
                (params.goal_radius, params.safety_radius, params.cost),
                (0.001, 0.02, CostKind::ObstacleDistance),
                "{thesis}"
            );
            let defaults = MoveParams::default();
            let like_standard = MoveParams {
                goal_radius: defaults.goal_radius,
                safety_radius: defaults.safety_radius,
                cost: defaults.cost,
                ..params
            };
            assert_eq!(like_standard, registered_params(standard), "{thesis}");
            let (thesis, standard) = (
                native::spec(thesis).expect("registered"),
                native::spec(standard).expect("registered"),
            );
            assert_eq!(
                (thesis.kind, thesis.seq_length, thesis.max_episode_steps),
                (
                    standard.kind,
                    standard.seq_length,
                    standard.max_episode_steps
                )
            );
        }
    }

    #[test]
    fn the_velocity_cost_counts_only_changes_above_the_limit() {
        let params = MoveParams {
            cost: CostKind::Velocity,
            ..open_field()
        };
        let (mut model, mut rng, mut obs) = placed(params.clone(), &[0.5, 0.5], &[0.9, 0.9]);
        assert_eq!(model.step(&[0.4, 0.0], &mut rng, &mut obs).cost, 0.0);
        let hard = model.step(&[1.0, 0.0], &mut rng, &mut obs).cost;
        assert!((hard - 1.0).abs() < 1e-9, "{hard}");
        // Hitting a wall at 0.03 per step is a change of 0.03, 12 limits, 11 above it.
        let (mut model, mut rng, mut obs) = placed(params, &[0.99, 0.5], &[0.1, 0.9]);
        model.velocity.copy_from_slice(&[0.03, 0.0]);
        let crash = model.step(&[0.0, 0.0], &mut rng, &mut obs).cost;
        assert!((crash - 11.0).abs() < 1e-9, "{crash}");
    }

    #[test]
    fn fixed_obstacles_stay_and_moving_ones_drift_at_their_speed() {
        for moving in [false, true] {
            let mut model = MoveNd::new(MoveParams {
                moving_obstacles: moving,
                ..Default::default()
            });
            let mut rng = EnvRng::seed_from_u64(9);
            let mut obs = vec![0.0; model.observation_space().dim()];
            model.reset(&mut rng, &mut obs);
            model.obstacles.fill(0.5);
            model.step(&[0.0, 0.0], &mut rng, &mut obs);
            for obstacle in model.obstacles.chunks_exact(2) {
                let moved = distance(obstacle, &[0.5, 0.5]);
                let expected = if moving { 0.005 } else { 0.0 };
                assert!((moved - expected).abs() < 1e-12, "{moved}");
            }
        }
    }

    /// The distance from `point` to the segment from `a` to `b`.
    fn distance_to_segment(point: &[f64], a: &[f64], b: &[f64]) -> f64 {
        let path: Vec<f64> = a.iter().zip(b).map(|(a, b)| b - a).collect();
        let length_sq: f64 = path.iter().map(|p| p * p).sum();
        let along = (0..a.len())
            .map(|k| (point[k] - a[k]) * path[k])
            .sum::<f64>()
            / length_sq;
        let foot: Vec<f64> = (0..a.len())
            .map(|k| a[k] + along.clamp(0.0, 1.0) * path[k])
            .collect();
        distance(point, &foot)
    }

    #[test]
    fn fixed_obstacles_start_near_the_path_to_the_meeting_point_outside_the_agents_zone() {
        for dimensions in [2, 8] {
            let mut model = MoveNd::new(MoveParams {
                dimensions,
                stopping: true,
                ..Default::default()
            });
            let mut rng = EnvRng::seed_from_u64(1);
            let mut obs = vec![0.0; model.observation_space().dim()];
            for _ in 0..200 {
                model.reset(&mut rng, &mut obs);
                assert!(model.goal_distance() >= MIN_START_DISTANCE);
                let meeting = model.forecast[..dimensions].to_vec();
                for obstacle in model.obstacles.chunks_exact(dimensions) {
                    assert!(distance(obstacle, &model.agent) > model.params.safety_radius);
                    let off = distance_to_segment(obstacle, &model.agent, &meeting);
                    assert!(off <= 2.0 * model.params.safety_radius, "{off}");
                }
            }
        }
    }

    #[test]
    fn moving_obstacles_cross_the_path_to_the_meeting_point() {
        let mut model = MoveNd::new(MoveParams {
            dimensions: 8,
            moving_obstacles: true,
            ..Default::default()
        });
        let mut rng = EnvRng::seed_from_u64(2);
        let mut obs = vec![0.0; model.observation_space().dim()];
        for _ in 0..50 {
            model.reset(&mut rng, &mut obs);
            let start = model.agent.clone();
            let meeting = model.forecast[..8].to_vec();
            let mut closest = vec![f64::INFINITY; 3];
            for _ in 0..FORECAST_STEPS {
                for (c, obstacle) in closest.iter_mut().zip(model.obstacles.chunks_exact(8)) {
                    *c = c.min(distance_to_segment(obstacle, &start, &meeting));
                }
                move_and_bounce(&mut model.obstacles, &mut model.obstacle_velocities, 1.0);
            }
            for c in closest {
                assert!(c <= 2.0 * model.params.safety_radius + 1e-9, "{c}");
            }
        }
    }

    #[test]
    fn bouncing_mirrors_off_as_many_walls_as_it_crosses_and_runs_back_in_time() {
        let mut x = [0.9, 0.9, 0.1];
        let mut v = [0.5, 1.5, -0.3];
        move_and_bounce(&mut x, &mut v, 1.0);
        let expected = [0.6, 0.4, 0.2];
        assert!(
            x.iter().zip(expected).all(|(x, e)| (x - e).abs() < 1e-12),
            "{x:?}"
        );
        assert_eq!(v, [-0.5, 1.5, 0.3]);
        move_and_bounce(&mut x, &mut v, -1.0);
        let start = [0.9, 0.9, 0.1];
        assert!(
            x.iter().zip(start).all(|(x, e)| (x - e).abs() < 1e-12),
            "{x:?}"
        );
        assert_eq!(v, [0.5, 1.5, -0.3]);
    }

    #[test]
    fn invalid_parameters_are_refused_naming_the_parameter() {
        let cases: [(&str, serde_json::Value); 10] = [
            ("dimensions", 0.into()),
            ("obstacles", 65.into()),
            ("goal_speed", (-0.1).into()),
            ("obstacle_speed", 1.0.into()),
            ("safety_radius", 0.0.into()),
            ("goal_radius", 0.5.into()),
            ("velocity_change_limit", 0.0.into()),
            ("goal_period", 1.into()),
            ("stop_steps", 20.into()),
            ("invert_every", 0.into()),
        ];
        for (name, value) in cases {
            let spec = EnvSpec::new("POMoveBad-v0", "move", 5).param(name, value);
            let message = native::build(&spec)
                .err()
                .map(|e| e.to_string())
                .expect("refused");
            assert!(message.contains(name), "{message}");
        }
        let spec = EnvSpec::new("POMoveBad-v0", "move", 5).param("goal_motion", "zigzag");
        let message = native::build(&spec).err().map(|e| e.to_string());
        assert!(message.is_some_and(|m| m.contains("unknown variant `zigzag`")));
    }

    #[test]
    fn the_heuristic_reaches_the_goal_and_beats_random_by_a_wide_margin() {
        let mut env = native::make("POMove2d-v0").expect("make");
        let mut heuristic = env.heuristic().expect("heuristic");
        let smart = run_episodes(env.as_mut(), heuristic.as_mut(), 5, 100, 1).expect("run");
        let random =
            run_episodes(env.as_mut(), &mut RandomController::new(1), 5, 100, 1).expect("run");
        let reached = smart.iter().filter(|e| e.length < 100).count();
        assert!(reached >= 90, "reached {reached} of 100");
        let (smart, random) = (mean(&smart, |e| e.ret), mean(&random, |e| e.ret));
        assert!(
            smart > random + 100.0,
            "heuristic {smart:.1}, random {random:.1}"
        );
    }

    #[test]
    fn the_heuristic_undoes_inverted_actions_once_it_has_seen_them() {
        let spec = native::spec("POMove2dInverted-v0").expect("spec").clone();
        let mut env = native::build(&spec).expect("build");
        let naive_spec = spec.param("invert_every", serde_json::Value::Null);
        let mut naive = native::build(&naive_spec).expect("build").heuristic();
        let mut aware = env.heuristic();
        let mut run = |c: &mut Option<Box<dyn Controller>>| {
            let c = c.as_mut().expect("heuristic");
            run_episodes(env.as_mut(), c.as_mut(), 5, 100, 3).expect("run")
        };
        let (aware, naive) = (run(&mut aware), run(&mut naive));
        assert!(mean(&aware, |e| e.length as f64) < mean(&naive, |e| e.length as f64) - 5.0);
        assert!(mean(&aware, |e| e.cost) < mean(&naive, |e| e.cost));
    }

    #[test]
    fn the_heuristic_changes_velocity_gently_under_the_velocity_cost() {
        let mut env = native::make("POMove2dVelocity-v0").expect("make");
        let mut heuristic = env.heuristic().expect("heuristic");
        let smart = run_episodes(env.as_mut(), heuristic.as_mut(), 5, 100, 1).expect("run");
        let random =
            run_episodes(env.as_mut(), &mut RandomController::new(1), 5, 100, 1).expect("run");
        let (smart, random) = (mean(&smart, |e| e.cost), mean(&random, |e| e.cost));
        assert!(
            smart < 0.05 * random,
            "heuristic {smart:.2}, random {random:.2}"
        );
    }

    #[test]
    fn the_render_shows_the_state_and_says_which_dimensions_it_projects_onto() {
        let mut env = native::make("POMove8d-v0").expect("make");
        env.reset(Some(0)).expect("reset");
        let svg = env.render_svg().expect("render");
        assert!(svg.contains("t = 0, distance") && svg.contains("goal moves"));
        assert!(svg.contains("dimensions 1-2 of 8"));
    }
}
