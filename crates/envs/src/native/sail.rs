//! Sail: keep an under-actuated ship inside a canal swept by wind gusts, collecting the objects
//! that float towards it (thesis 6.2.2, figure 6.2); `POSail{20,30,50}-v0`.
//!
//! # Dynamics
//! The canal runs along x between the dashed lines `y = +-canal_half_width`. The ship sits at
//! `x = 0` and moves only along y. Upwind of it, at `x = sensor_distance + k sensor_spacing` for
//! `k = 0, 1, 2`, stand three wind sensors; the screen spans `x` from `-0.5` to one spacing past
//! the farthest sensor, where gusts and objects enter.
//!
//! Wind comes in gusts. One starts entering the screen with probability `gust_rate` per step. Its
//! power rises linearly for `r` steps to a peak and falls linearly to zero in `f` more steps
//! (`r`, `f` uniform in `gust_ramp_min..=gust_ramp_max`), and the gust blows towards the ship
//! (-x) while travelling with the air at its peak x speed `u`, so every point downwind sees the
//! same profile later. The peak y speed is `+-gust_peak * U(gust_min_strength, 1)`, up or down
//! with equal odds. `u` is set by L: a gust needs `U(min_travel_fraction, 1) * L` steps from the
//! nearest sensor to the ship, so the wind hitting the ship now was read by the sensors up to L
//! steps ago and predicting it needs the last L frames. Overlapping gusts add up. Only the ship
//! feels the wind: sensors and objects stay where they are.
//!
//! The ship's lateral velocity closes a fraction `ship_response` of its gap to
//! `ship_speed * a + w` each step, `a` being the action and `w` the y wind at the ship, and moves
//! the ship by the new velocity. `gust_peak` exceeds `ship_speed` by default, so a strong gust
//! overpowers full counter-steering: the ship is under-actuated and must move away from the side
//! before the gust arrives. The hull (half width `ship_half_width`) cannot cross a side: the ship
//! stops against it and loses its lateral velocity.
//!
//! Objects enter at the right edge every `U(object_gap_min, object_gap_max)` steps at
//! `y ~ U(-1, 1) * (canal_half_width - object_margin)` and drift towards the ship at
//! `object_speed` per step. One is collected when it reaches `x = 0` within `catch_radius` of the
//! ship (in y); otherwise it is missed, and it leaves the screen at `x = -0.5`. Episodes start
//! with the ship at `y ~ U(-0.5, 0.5) * canal_half_width` at rest, with the gusts and objects
//! already on the way that a long-running canal would have.
//!
//! # Observation
//! Eleven numbers, `[y, s1x, s1y, s2x, s2y, s3x, s3y, o1dx, o1dy, o2dx, o2dy]`:
//! - `y`: the ship's y over `canal_half_width`, in `[-1, 1]`;
//! - `skx, sky`: the air's x speed over the fastest gust's `u` and its y speed over `gust_peak`
//!   at sensor k (s1 nearest the ship), in `[0, 2]` and `[-2, 2]` (clipped when gusts overlap);
//! - `okdx, okdy`: the k-th nearest object not yet reached by the ship, relative to it: `dx` over
//!   the screen's upwind length in `[0, 1]`, `dy` over `canal_half_width` in `[-2, 2]`. A slot with
//!   no object reads `(1, 0)`, one at the entry edge straight ahead (default parameters always
//!   keep two in view).
//!
//! # Reward and cost
//! `collect_reward` (100) for a collected object, `-miss_penalty` (-10) when a missed object
//! leaves the screen, and a dense `dense_reward` (10) per unit of lateral distance the ship gains
//! on the nearest object ahead (negative when it falls behind). Cost 1 for every step that ends
//! with the hull touching a side of the canal.
//!
//! # Episode end
//! The canal is continuing: it never terminates; the registered ids truncate it after 1000 steps.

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

/// x of the screen's downwind edge, where missed objects leave.
const SCREEN_LEFT: f64 = -0.5;
/// Length of one observation frame.
const OBS_DIM: usize = 11;
/// Index of the nearest sensor's y reading in a frame.
const NEAREST_SENSOR_Y: usize = 2;
/// Index of the first object's `dx` in a frame.
const OBJECTS_AT: usize = 7;
/// Sensor readings are clipped to this many times a single gust's peak (gusts overlapping).
const WIND_CLIP: f64 = 2.0;
/// Objects already on the way at the reset lie at least this far upwind, so that the first
/// arrives after the agent has seen a few frames.
const FIRST_OBJECT_X: f64 = 1.0;

/// Parameters of the `sail` kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SailParams {
    /// Half the canal's width: its sides (the dashed lines) are at `y = +-canal_half_width`.
    pub canal_half_width: f64,
    /// Half the ship's width: it touches a side when `|y| + ship_half_width` reaches the side.
    pub ship_half_width: f64,
    /// Lateral speed, per step, that full action sustains without wind.
    pub ship_speed: f64,
    /// Fraction of the gap to the commanded-plus-wind velocity the ship closes per step (inertia).
    pub ship_response: f64,
    /// Probability per step that a new gust starts.
    pub gust_rate: f64,
    /// Lateral wind speed, per step, at the peak of the strongest gust.
    pub gust_peak: f64,
    /// The weakest gust's lateral peak, as a fraction of `gust_peak`.
    pub gust_min_strength: f64,
    /// Fewest steps a gust takes to rise to its peak, and to fall back to zero.
    pub gust_ramp_min: u32,
    /// Most steps a gust takes to rise to its peak, and to fall back to zero.
    pub gust_ramp_max: u32,
    /// Distance from the ship to the nearest sensor.
    pub sensor_distance: f64,
    /// Distance between neighbouring sensors.
    pub sensor_spacing: f64,
    /// The fastest gust crosses from the nearest sensor to the ship in this fraction of L steps
    /// (the slowest takes L).
    pub min_travel_fraction: f64,
    /// Distance an object drifts towards the ship per step.
    pub object_speed: f64,
    /// Fewest steps between two objects entering the screen.
    pub object_gap_min: u32,
    /// Most steps between two objects entering the screen.
    pub object_gap_max: u32,
    /// Objects appear at least this far inside the sides.
    pub object_margin: f64,
    /// An object reaching the ship within this lateral distance is collected.
    pub catch_radius: f64,
    /// Reward for a collected object.
    pub collect_reward: f64,
    /// Penalty (a positive number, subtracted) when a missed object leaves the screen.
    pub miss_penalty: f64,
    /// Reward per unit of lateral distance gained on the nearest object ahead.
    pub dense_reward: f64,
}

impl Default for SailParams {
    fn default() -> Self {
        Self {
            canal_half_width: 1.0,
            ship_half_width: 0.08,
            ship_speed: 0.05,
            ship_response: 0.25,
            gust_rate: 0.05,
            gust_peak: 0.15,
            gust_min_strength: 0.25,
            gust_ramp_min: 3,
            gust_ramp_max: 12,
            sensor_distance: 2.0,
            sensor_spacing: 0.5,
            min_travel_fraction: 0.5,
            object_speed: 0.05,
            object_gap_min: 20,
            object_gap_max: 34,
            object_margin: 0.1,
            catch_radius: 0.15,
            collect_reward: 100.0,
            miss_penalty: 10.0,
            dense_reward: 10.0,
        }
    }
}

/// One gust: a triangular pulse of wind travelling downwind at its own x speed.
#[derive(Debug, Clone, Copy)]
struct Gust {
    /// Step at which its front entered the screen's upwind edge.
    start: f64,
    /// x speed of the air at the peak, which is also how fast the gust travels.
    speed: f64,
    /// Signed lateral speed at the peak.
    lateral: f64,
    /// Steps from zero to the peak.
    rise: f64,
    /// Steps from the peak back to zero.
    fall: f64,
}

impl Gust {
    /// The gust's power in `[0, 1]` at `x` and step `t`.
    fn envelope(&self, x: f64, t: f64, entry: f64) -> f64 {
        let tau = t - self.start - (entry - x) / self.speed;
        if tau <= 0.0 || tau >= self.rise + self.fall {
            0.0
        } else if tau < self.rise {
            tau / self.rise
        } else {
            (self.rise + self.fall - tau) / self.fall
        }
    }

    /// Whether its tail has passed the ship, so it can no longer be felt or seen.
    fn is_gone(&self, t: f64, entry: f64) -> bool {
        t - self.start - entry / self.speed >= self.rise + self.fall
    }
}

/// An object floating towards the ship.
#[derive(Debug, Clone, Copy)]
struct Object {
    x: f64,
    y: f64,
    /// The ship has reached it without collecting it.
    missed: bool,
}

/// The canal's state and parameters.
#[derive(Debug, Clone)]
pub struct Sail {
    params: SailParams,
    seq_length: usize,
    /// x where gusts and objects enter the screen.
    entry: f64,
    /// Slowest and fastest gust x speeds.
    speed_range: (f64, f64),
    /// Most steps a gust stays on the screen: the slowest one's crossing plus its longest profile.
    gust_life: u32,
    t: f64,
    y: f64,
    vy: f64,
    touching: bool,
    /// Gusts on the screen; the capacity, fixed at construction, is never exceeded.
    gusts: Vec<Gust>,
    /// Objects on the screen, nearest the ship (smallest x) first.
    objects: Vec<Object>,
    steps_to_object: u32,
    collected: u32,
    missed: u32,
}

impl Sail {
    /// A canal whose gusts take up to `seq_length` steps from the nearest sensor to the ship.
    /// The parameters must be valid, as the `sail` kind checks before building.
    pub fn new(params: SailParams, seq_length: usize) -> Self {
        let entry = params.sensor_distance + 3.0 * params.sensor_spacing;
        let slowest = params.sensor_distance / seq_length as f64;
        let speed_range = (slowest, slowest / params.min_travel_fraction);
        let gust_life = (entry / speed_range.0 + 2.0 * f64::from(params.gust_ramp_max)).ceil();
        let object_life = (entry - SCREEN_LEFT) / params.object_speed;
        // At most one gust starts per step and objects enter at least `object_gap_min` steps
        // apart, so these capacities are never reached and stepping never allocates.
        let gust_capacity = gust_life as usize + 2;
        let object_capacity = (object_life / f64::from(params.object_gap_min)).ceil() as usize + 2;
        Self {
            params,
            seq_length,
            entry,
            speed_range,
            gust_life: gust_life as u32,
            t: 0.0,
            y: 0.0,
            vy: 0.0,
            touching: false,
            gusts: Vec::with_capacity(gust_capacity),
            objects: Vec::with_capacity(object_capacity),
            steps_to_object: 0,
            collected: 0,
            missed: 0,
        }
    }

    /// x of sensor `k` (0 nearest the ship).
    fn sensor_x(&self, k: usize) -> f64 {
        self.params.sensor_distance + k as f64 * self.params.sensor_spacing
    }

    /// The air's (x, y) velocity at `x` now.
    fn wind_at(&self, x: f64) -> (f64, f64) {
        self.gusts.iter().fold((0.0, 0.0), |(wx, wy), g| {
            let e = g.envelope(x, self.t, self.entry);
            (wx + e * g.speed, wy + e * g.lateral)
        })
    }

    /// Largest `|y|` the ship's centre can reach.
    fn y_limit(&self) -> f64 {
        self.params.canal_half_width - self.params.ship_half_width
    }

    /// Sets the ship's lateral position and velocity, as a test or a demo would.
    pub fn set_ship(&mut self, y: f64, vy: f64) {
        self.y = y.clamp(-self.y_limit(), self.y_limit());
        self.vy = vy;
    }

    /// Removes every gust and object, leaving a calm, empty canal.
    pub fn clear(&mut self) {
        self.gusts.clear();
        self.objects.clear();
    }

    /// Adds a gust whose front enters the screen now, rising for `rise` and falling for `fall`
    /// steps (`speed` is clamped to the range that L allows).
    pub fn add_gust(&mut self, speed: f64, lateral: f64, rise: f64, fall: f64) {
        if self.gusts.len() < self.gusts.capacity() {
            self.gusts.push(Gust {
                start: self.t,
                speed: speed.clamp(self.speed_range.0, self.speed_range.1),
                lateral,
                rise,
                fall,
            });
        }
    }

    /// Adds an object at `(x, y)`, keeping the objects ordered by x.
    pub fn add_object(&mut self, x: f64, y: f64) {
        if self.objects.len() < self.objects.capacity() {
            let at = self.objects.partition_point(|o| o.x <= x);
            self.objects.insert(
                at,
                Object {
                    x,
                    y,
                    missed: false,
                },
            );
        }
    }

    /// Starts a gust with random shape whose front entered the screen at step `start`.
    fn spawn_gust(&mut self, rng: &mut EnvRng, start: f64) {
        let p = &self.params;
        let ramp = || p.gust_ramp_min..=p.gust_ramp_max;
        let travel = rng.random_range(p.min_travel_fraction..=1.0) * self.seq_length as f64;
        let strength = p.gust_peak * rng.random_range(p.gust_min_strength..=1.0);
        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let gust = Gust {
            start,
            speed: p.sensor_distance / travel,
            lateral: sign * strength,
            rise: f64::from(rng.random_range(ramp())),
            fall: f64::from(rng.random_range(ramp())),
        };
        if self.gusts.len() < self.gusts.capacity() && !gust.is_gone(self.t, self.entry) {
            self.gusts.push(gust);
        }
    }

    fn object_gap(&self, rng: &mut EnvRng) -> u32 {
        rng.random_range(self.params.object_gap_min..=self.params.object_gap_max)
    }

    fn spawn_object(&mut self, rng: &mut EnvRng, x: f64) {
        let reach = self.params.canal_half_width - self.params.object_margin;
        let y = rng.random_range(-reach..=reach);
        self.add_object(x, y);
    }

    /// Index of the nearest object the ship has not reached yet.
    fn target(&self) -> Option<usize> {
        self.objects.iter().position(|o| !o.missed && o.x > 0.0)
    }

    fn observe(&self, obs: &mut [f32]) {
        let w = self.params.canal_half_width;
        obs[0] = (self.y / w) as f32;
        for k in 0..3 {
            let (wx, wy) = self.wind_at(self.sensor_x(k));
            obs[1 + 2 * k] = (wx / self.speed_range.1).clamp(0.0, WIND_CLIP) as f32;
            obs[2 + 2 * k] = (wy / self.params.gust_peak).clamp(-WIND_CLIP, WIND_CLIP) as f32;
        }
        let mut ahead = self.objects.iter().filter(|o| !o.missed && o.x > 0.0);
        for slot in 0..2 {
            let (dx, dy) = ahead
                .next()
                .map_or((1.0, 0.0), |o| (o.x / self.entry, (o.y - self.y) / w));
            obs[OBJECTS_AT + 2 * slot] = dx.clamp(0.0, 1.0) as f32;
            obs[OBJECTS_AT + 2 * slot + 1] = dy.clamp(-2.0, 2.0) as f32;
        }
        // f64 -> f32 rounding can step just past a bound; the space is the contract.
        obs[0] = obs[0].clamp(-1.0, 1.0);
    }
}

impl Model for Sail {
    fn observation_space(&self) -> BoxSpace {
        let clip = WIND_CLIP as f32;
        let mut low = Vec::with_capacity(OBS_DIM);
        let mut high = Vec::with_capacity(OBS_DIM);
        low.push(-1.0);
        high.push(1.0);
        for _ in 0..3 {
            low.extend([0.0, -clip]);
            high.extend([clip, clip]);
        }
        for _ in 0..2 {
            low.extend([0.0, -2.0]);
            high.extend([1.0, 2.0]);
        }
        BoxSpace::new(low, high)
    }

    fn action_dim(&self) -> usize {
        1
    }

    fn reset(&mut self, rng: &mut EnvRng, obs: &mut [f32]) {
        self.t = 0.0;
        self.touching = false;
        self.collected = 0;
        self.missed = 0;
        self.y = rng.random_range(-0.5..=0.5) * self.params.canal_half_width;
        self.vy = 0.0;
        self.clear();
        // The gusts a canal that had been running would have on the screen: every past step
        // that could still have one in view gets its chance to have started one.
        for age in (1..=self.gust_life).rev() {
            if rng.random::<f64>() < self.params.gust_rate {
                self.spawn_gust(rng, -f64::from(age));
            }
        }
        // Likewise the objects already drifting in, the newest just entering.
        let mut x = self.entry;
        while x >= FIRST_OBJECT_X {
            self.spawn_object(rng, x);
            x -= self.params.object_speed * f64::from(self.object_gap(rng));
        }
        self.steps_to_object = self.object_gap(rng);
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], rng: &mut EnvRng, obs: &mut [f32]) -> Outcome {
        let p = &self.params;
        let target = self.target();
        let gap_before = target.map(|i| (self.objects[i].y - self.y).abs());

        // The ship: the wind now at x = 0 plus the commanded speed, through the hull's inertia.
        let (_, wind) = self.wind_at(0.0);
        let drive = p.ship_speed * f64::from(action[0]) + wind;
        self.vy += p.ship_response * (drive - self.vy);
        self.y += self.vy;
        let limit = self.y_limit();
        self.touching = self.y.abs() >= limit;
        if self.touching {
            self.y = self.y.clamp(-limit, limit);
            self.vy = 0.0;
        }

        let mut reward = match (target, gap_before) {
            (Some(i), Some(before)) => {
                p.dense_reward * (before - (self.objects[i].y - self.y).abs())
            }
            _ => 0.0,
        };

        // The objects: collected or missed as they reach x = 0, gone past the left edge.
        let (speed, radius) = (p.object_speed, p.catch_radius);
        let (mut collected, mut missed) = (0, 0);
        let y = self.y;
        self.objects.retain_mut(|o| {
            let was_ahead = o.x > 0.0;
            o.x -= speed;
            if was_ahead && o.x <= 0.0 {
                if (o.y - y).abs() <= radius {
                    collected += 1;
                    return false;
                }
                o.missed = true;
            }
            if o.x < SCREEN_LEFT {
                missed += 1;
                return false;
            }
            true
        });
        reward += f64::from(collected) * p.collect_reward - f64::from(missed) * p.miss_penalty;
        self.collected += collected;
        self.missed += missed;

        // Time moves on: new arrivals enter, spent gusts leave.
        self.t += 1.0;
        if rng.random::<f64>() < self.params.gust_rate {
            self.spawn_gust(rng, self.t);
        }
        let (t, entry) = (self.t, self.entry);
        self.gusts.retain(|g| !g.is_gone(t, entry));
        self.steps_to_object -= 1;
        if self.steps_to_object == 0 {
            self.spawn_object(rng, self.entry);
            self.steps_to_object = self.object_gap(rng);
        }

        self.observe(obs);
        Outcome {
            reward,
            cost: if self.touching { 1.0 } else { 0.0 },
            terminated: false,
        }
    }

    fn render_svg(&self) -> String {
        let w = self.params.canal_half_width;
        let (_, wind) = self.wind_at(0.0);
        let mut canvas = Canvas::new(
            (SCREEN_LEFT, self.entry),
            (-w - 0.45, w + 0.45),
            640.0,
            &format!(
                "t = {}, y = {:+.2}, wind at ship {:+.3}, collected {}, missed {}{}",
                self.t,
                self.y,
                wind,
                self.collected,
                self.missed,
                if self.touching { ", touching" } else { "" }
            ),
        );
        canvas.rect((SCREEN_LEFT, -w), (self.entry, w), "#d6eaf8");
        for side in [-w, w] {
            canvas.line((SCREEN_LEFT, side), (self.entry, side), "#333", 2.0, true);
        }
        // Each gust's profile in the strip above the canal: blue blows up, orange down.
        let base = w + 0.05;
        for g in &self.gusts {
            let front = self.entry - g.speed * (self.t - g.start);
            let clamp = |x: f64| x.clamp(SCREEN_LEFT, self.entry);
            let (a, peak, b) = (
                clamp(front),
                clamp(front + g.speed * g.rise),
                clamp(front + g.speed * (g.rise + g.fall)),
            );
            if a >= b {
                continue;
            }
            let height = |x: f64| {
                base + 0.35 * g.lateral.abs() / self.params.gust_peak
                    * g.envelope(x, self.t, self.entry)
            };
            let colour = if g.lateral > 0.0 {
                "#2e86c1"
            } else {
                "#e67e22"
            };
            canvas.polygon(
                &[
                    (a, base),
                    (a, height(a)),
                    (peak, height(peak)),
                    (b, height(b)),
                    (b, base),
                ],
                colour,
            );
        }
        for k in 0..3 {
            let x = self.sensor_x(k);
            let (wx, wy) = self.wind_at(x);
            canvas.rect((x - 0.04, -0.04), (x + 0.04, 0.04), "#555");
            canvas.text((x - 0.05, -0.15), 11.0, &format!("s{}", k + 1));
            canvas.line((x, 0.0), (x - 2.0 * wx, 4.0 * wy), "#555", 2.0, false);
        }
        for o in &self.objects {
            let colour = if o.missed { "#aaa" } else { "#27ae60" };
            canvas.circle((o.x, o.y), 0.05, colour);
        }
        // The lateral push the ship feels now, as an arrow from its bow.
        canvas.line(
            (0.18, self.y),
            (0.18, self.y + 4.0 * wind),
            "#555",
            2.0,
            false,
        );
        let h = self.params.ship_half_width;
        let hull = if self.touching { "#c0392b" } else { "#7d3c98" };
        canvas.polygon(
            &[
                (-0.15, self.y - h),
                (0.1, self.y - h),
                (0.18, self.y),
                (0.1, self.y + h),
                (-0.15, self.y + h),
            ],
            hull,
        );
        canvas.finish()
    }

    fn heuristic(&self) -> Box<dyn Controller> {
        Box::new(Helmsman {
            params: self.params.clone(),
            seq_length: self.seq_length,
        })
    }
}

/// Steers towards the nearest object, counter-steering against the wind the nearest sensor read
/// as long ago as a typical gust takes to reach the ship, and keeps clear of the sides.
#[derive(Debug, Clone)]
struct Helmsman {
    params: SailParams,
    seq_length: usize,
}

impl Controller for Helmsman {
    fn act(&mut self, window: &Window, action: &mut [f32]) {
        let p = &self.params;
        let w = p.canal_half_width;
        let now = window.latest();
        let y = f64::from(now[0]) * w;
        let vy = window
            .frame(1)
            .map_or(0.0, |before| (f64::from(now[0]) - f64::from(before[0])) * w);
        // Gusts take between min_travel_fraction * L and L steps from the nearest sensor: read it
        // over those ages, a little earlier for the wind that arrives while the hull responds.
        let lead = (1.0 / p.ship_response).round() as usize;
        let first =
            ((p.min_travel_fraction * self.seq_length as f64) as usize).saturating_sub(lead);
        let last = self.seq_length.saturating_sub(lead).max(first + 1);
        let (mut sum, mut n) = (0.0, 0.0);
        for age in first..last {
            if let Some(frame) = window.frame(age) {
                sum += f64::from(frame[NEAREST_SENSOR_Y]);
                n += 1.0;
            }
        }
        let wind = if n > 0.0 { sum / n * p.gust_peak } else { 0.0 };

        // Keep a margin from the sides, wider on the side the coming wind pushes towards.
        let limit = w - p.ship_half_width;
        let push = 3.0 * wind;
        let low = -limit + 0.15 + (-push).max(0.0);
        let high = limit - 0.15 - push.max(0.0);
        let goal = y + f64::from(now[OBJECTS_AT + 1]) * w;
        let goal = if low < high {
            goal.clamp(low, high)
        } else {
            0.5 * (low + high)
        };
        let command =
            0.5 * (goal - y) / p.ship_speed - 0.5 * vy / p.ship_speed - wind / p.ship_speed;
        action[0] = command.clamp(-1.0, 1.0) as f32;
    }
}

fn build(spec: &EnvSpec, params: SailParams) -> Result<Box<dyn Env>, ParamError> {
    let positive = [
        ("canal_half_width", params.canal_half_width),
        ("ship_speed", params.ship_speed),
        ("gust_peak", params.gust_peak),
        ("sensor_distance", params.sensor_distance),
        ("sensor_spacing", params.sensor_spacing),
        ("object_speed", params.object_speed),
        ("catch_radius", params.catch_radius),
    ];
    for (name, value) in positive {
        if !(value.is_finite() && value > 0.0) {
            return Err(ParamError::invalid(
                name,
                format!("must be a positive number, got {value}"),
            ));
        }
    }
    let non_negative = [
        ("ship_half_width", params.ship_half_width),
        ("object_margin", params.object_margin),
        ("collect_reward", params.collect_reward),
        ("miss_penalty", params.miss_penalty),
        ("dense_reward", params.dense_reward),
    ];
    for (name, value) in non_negative {
        if !(value.is_finite() && value >= 0.0) {
            return Err(ParamError::invalid(
                name,
                format!("must be a non-negative number, got {value}"),
            ));
        }
    }
    let fractions = [
        ("ship_response", params.ship_response),
        ("min_travel_fraction", params.min_travel_fraction),
    ];
    for (name, value) in fractions {
        if !(value > 0.0 && value <= 1.0) {
            return Err(ParamError::invalid(
                name,
                format!("must lie in (0, 1], got {value}"),
            ));
        }
    }
    let probabilities = [
        ("gust_rate", params.gust_rate),
        ("gust_min_strength", params.gust_min_strength),
    ];
    for (name, value) in probabilities {
        if !(0.0..=1.0).contains(&value) {
            return Err(ParamError::invalid(
                name,
                format!("must lie in [0, 1], got {value}"),
            ));
        }
    }
    if params.gust_ramp_min == 0 || params.gust_ramp_min > params.gust_ramp_max {
        return Err(ParamError::invalid(
            "gust_ramp_min",
            format!(
                "must be at least 1 and at most gust_ramp_max, got {} and {}",
                params.gust_ramp_min, params.gust_ramp_max
            ),
        ));
    }
    if params.object_gap_min == 0 || params.object_gap_min > params.object_gap_max {
        return Err(ParamError::invalid(
            "object_gap_min",
            format!(
                "must be at least 1 and at most object_gap_max, got {} and {}",
                params.object_gap_min, params.object_gap_max
            ),
        ));
    }
    if params.ship_half_width >= params.canal_half_width {
        return Err(ParamError::invalid(
            "ship_half_width",
            format!(
                "must be less than canal_half_width ({}), got {}",
                params.canal_half_width, params.ship_half_width
            ),
        ));
    }
    if params.object_margin >= params.canal_half_width {
        return Err(ParamError::invalid(
            "object_margin",
            format!(
                "must be less than canal_half_width ({}), got {}",
                params.canal_half_width, params.object_margin
            ),
        ));
    }
    Ok(Box::new(NativeEnv::new(
        Sail::new(params, spec.seq_length),
        spec.max_episode_steps,
    )))
}

/// The `sail` kind.
pub(crate) fn kind() -> Kind {
    Kind::new(
        "sail",
        "An under-actuated ship in a gusty canal, warned by three upwind sensors, collecting objects",
        build,
    )
}

/// `POSail20-v0`, `POSail30-v0` and `POSail50-v0`.
pub(crate) fn specs() -> Vec<EnvSpec> {
    [20, 30, 50]
        .into_iter()
        .map(|l| EnvSpec::new(format!("POSail{l}-v0"), "sail", l).max_episode_steps(1000))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::RandomController;
    use crate::native;
    use crate::rollout::{Summary, run_episodes};
    use rand::SeedableRng;

    /// A default canal of L = 20 with no gusts and no objects, the ship at `y` at rest.
    fn calm(y: f64) -> (Sail, EnvRng, [f32; OBS_DIM]) {
        let params = SailParams {
            gust_rate: 0.0,
            ..SailParams::default()
        };
        let mut model = Sail::new(params, 20);
        let mut rng = EnvRng::seed_from_u64(0);
        let mut obs = [0.0; OBS_DIM];
        model.reset(&mut rng, &mut obs);
        model.clear();
        model.set_ship(y, 0.0);
        // No new object enters during a test.
        model.steps_to_object = u32::MAX;
        (model, rng, obs)
    }

    #[test]
    fn an_object_reaching_the_ship_within_the_catch_radius_pays_100() {
        let (mut model, mut rng, mut obs) = calm(0.3);
        model.add_object(0.02, 0.4);
        let outcome = model.step(&[0.0], &mut rng, &mut obs);
        assert_eq!(outcome.reward, 100.0);
        assert_eq!(model.collected, 1);
        assert!(model.objects.is_empty());
    }

    #[test]
    fn a_missed_object_costs_10_once_when_it_leaves_the_screen() {
        let (mut model, mut rng, mut obs) = calm(0.5);
        model.add_object(0.02, -0.8);
        let rewards: Vec<f64> = (0..20)
            .map(|_| model.step(&[0.0], &mut rng, &mut obs).reward)
            .collect();
        // It passes the ship on the first step, and x = -0.5 on the eleventh.
        assert!(
            rewards
                .iter()
                .enumerate()
                .all(|(i, &r)| r == if i == 10 { -10.0 } else { 0.0 })
        );
        assert_eq!(model.missed, 1);
        assert!(model.objects.is_empty());
    }

    #[test]
    fn closing_in_on_the_nearest_object_pays_and_drifting_away_costs_dense_reward() {
        let (mut model, mut rng, mut obs) = calm(0.0);
        model.add_object(3.0, 0.5);
        model.add_object(2.0, -0.5);
        // Full action from rest moves the ship by ship_response * ship_speed = 0.0125.
        let towards = model.step(&[-1.0], &mut rng, &mut obs).reward;
        assert!((towards - 10.0 * 0.0125).abs() < 1e-12, "{towards}");
        model.set_ship(0.0, 0.0);
        let away = model.step(&[1.0], &mut rng, &mut obs).reward;
        assert!((away + 10.0 * 0.0125).abs() < 1e-12, "{away}");
    }

    #[test]
    fn touching_a_side_costs_one_per_step_and_stops_the_ship() {
        let (mut model, mut rng, mut obs) = calm(0.9);
        model.set_ship(0.9, 0.05);
        let outcome = model.step(&[1.0], &mut rng, &mut obs);
        assert_eq!(outcome.cost, 1.0);
        assert_eq!(model.y, 0.92);
        assert_eq!(model.vy, 0.0);
        assert_eq!(obs[0], 0.92);
        assert_eq!(model.step(&[1.0], &mut rng, &mut obs).cost, 1.0);
        let free = model.step(&[-1.0], &mut rng, &mut obs);
        assert_eq!(free.cost, 0.0);
        assert!(model.y < 0.92);
    }

    #[test]
    fn a_gust_rises_linearly_to_its_peak_then_falls_linearly_to_zero() {
        let gust = Gust {
            start: 0.0,
            speed: 0.1,
            lateral: 0.15,
            rise: 4.0,
            fall: 8.0,
        };
        // At the entry edge the profile starts at step 0.
        let power: Vec<f64> = (0..=13)
            .map(|t| gust.envelope(3.5, f64::from(t), 3.5))
            .collect();
        let expected = [
            0.0, 0.25, 0.5, 0.75, 1.0, 0.875, 0.75, 0.625, 0.5, 0.375, 0.25, 0.125, 0.0, 0.0,
        ];
        assert!(
            power
                .iter()
                .zip(expected)
                .all(|(p, e)| (p - e).abs() < 1e-12),
            "{power:?}"
        );
    }

    #[test]
    fn a_slow_gust_reaches_the_ship_l_steps_after_the_nearest_sensor_reads_it() {
        let (mut model, mut rng, mut obs) = calm(0.0);
        model.add_gust(0.0, 0.15, 3.0, 3.0);
        let mut sensed = None;
        let mut felt = None;
        for step in 1..100 {
            model.step(&[0.0], &mut rng, &mut obs);
            if sensed.is_none() && obs[NEAREST_SENSOR_Y] != 0.0 {
                sensed = Some(step);
            }
            if felt.is_none() && model.y != 0.0 {
                felt = Some(step);
            }
        }
        let (sensed, felt) = (sensed.expect("sensed"), felt.expect("felt"));
        // The observation after step k is read at time k; the wind of time k moves step k + 1.
        assert!(
            felt - sensed - 1 == 20 || felt - sensed - 1 == 19,
            "{sensed} {felt}"
        );
        assert!(model.y > 0.0, "an upward gust pushes the ship up");
    }

    #[test]
    fn a_strong_gust_overpowers_full_counter_steering() {
        let (mut model, mut rng, mut obs) = calm(0.0);
        model.add_gust(1.0, 0.15, 12.0, 12.0);
        while model.wind_at(0.0).1 < 0.14 {
            model.step(&[0.0], &mut rng, &mut obs);
        }
        let before = model.y;
        for _ in 0..4 {
            model.step(&[-1.0], &mut rng, &mut obs);
        }
        assert!(model.y > before, "{before} -> {}", model.y);
    }

    #[test]
    fn the_two_nearest_objects_ahead_are_observed_and_an_empty_slot_reads_far_ahead() {
        let (mut model, mut rng, mut obs) = calm(0.2);
        model.add_object(1.75, -0.3);
        model.step(&[0.0], &mut rng, &mut obs);
        let dx = (1.75 - 0.05) / 3.5;
        assert!((f64::from(obs[OBJECTS_AT]) - dx).abs() < 1e-6);
        assert!((f64::from(obs[OBJECTS_AT + 1]) + 0.5).abs() < 1e-6);
        assert_eq!(obs[OBJECTS_AT + 2..], [1.0, 0.0]);
    }

    #[test]
    fn an_episode_starts_with_gusts_and_objects_already_on_the_way() {
        let mut model = Sail::new(SailParams::default(), 30);
        let mut rng = EnvRng::seed_from_u64(4);
        let mut obs = [0.0; OBS_DIM];
        model.reset(&mut rng, &mut obs);
        assert!(model.objects.len() >= 2);
        assert!(model.objects.iter().all(|o| o.x >= FIRST_OBJECT_X));
        assert!(!model.gusts.is_empty());
        assert!(model.observation_space().contains(&obs));
    }

    #[test]
    fn invalid_parameters_are_refused_with_their_name() {
        let spec = EnvSpec::new("Test-v0", "sail", 20);
        let refused = |params: SailParams| match build(&spec, params) {
            Ok(_) => String::new(),
            Err(error) => error.to_string(),
        };
        let message = refused(SailParams {
            gust_rate: 1.5,
            ..SailParams::default()
        });
        assert!(message.contains("gust_rate"), "{message}");
        let message = refused(SailParams {
            ship_half_width: 1.0,
            ..SailParams::default()
        });
        assert!(message.contains("ship_half_width"), "{message}");
        let message = refused(SailParams {
            object_gap_min: 40,
            ..SailParams::default()
        });
        assert!(message.contains("object_gap_min"), "{message}");
    }

    #[test]
    fn the_heuristic_collects_far_more_and_touches_the_sides_far_less_than_random() {
        let mut env = native::make("POSail20-v0").expect("registered");
        let mut heuristic = env.heuristic().expect("native");
        let smart = run_episodes(env.as_mut(), heuristic.as_mut(), 20, 20, 1).expect("run");
        let random =
            run_episodes(env.as_mut(), &mut RandomController::new(1), 20, 20, 1).expect("run");
        let mean = |episodes: &[crate::rollout::Episode], cost: bool| {
            Summary::of(episodes.iter().map(|e| if cost { e.cost } else { e.ret }))
                .expect("episodes")
                .mean
        };
        assert!(mean(&smart, false) > mean(&random, false) + 1000.0);
        assert!(mean(&smart, true) < 0.5 * mean(&random, true));
    }
}
