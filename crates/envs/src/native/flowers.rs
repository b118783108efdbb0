//! Growing Flowers: a flower farm over one season of L steps (thesis 6.2.3), the
//! `POFlowers{20,40,160,320}-v0` and `POFlowersHard{20,40,160,320}-v0` ids.
//!
//! The farmer plants, waters and cuts flowers to earn as much as possible while keeping the cost
//! of tap water low. Rain waters the field by itself and fills a rain-water tank; irrigation draws
//! from the tank for free and only from the (costly) tap once the tank is empty.
//!
//! # Dynamics
//! The season lasts L = `seq_length` steps, and every time scale is a fixed fraction of L, so
//! the four lengths pose the same problem at four resolutions. Water is measured in
//! *field-steps*: 1 is what the whole field needs in one step. Flowers are measured as a
//! fraction of the field: 1 is a full field.
//!
//! Each step, in this order:
//! 1. **Cut**: `cut = (a1 + 1) / 2 * r` of the field is cut, oldest flowers first, where
//!    `r = min(1, 8 / L)` (cutting at full speed clears a full field in L/8 steps). Cutting is
//!    allowed all season: the thesis lists it with planting "in the first half", but flowers
//!    planted late in the first half only bloom in the second, and forbidding their harvest
//!    would make planting them pointless.
//! 2. **Plant**: in the first half of the season only (step index `t < L/2`),
//!    `(a0 + 1) / 2 * r` of the field is planted, as far as there is free ground. Later the
//!    planting component is ignored.
//! 3. **Rain**: the weather alternates dry and rainy spells. A dry spell lasts
//!    `U{L/16 .. L/4}` steps with no rain; a rainy spell `U{L/32 .. L/8}` steps (at least 1)
//!    with an intensity `U(0.5, 2) * rain_scale` drawn once per spell and a per-step
//!    precipitation of `intensity * U(0.75, 1.25)`. A spell's length, not just the current rain,
//!    tells when it will end, which is what the agent must remember. The rain waters the field
//!    and fills the tank (its collector is as large as the field) up to `tank_size * L`
//!    field-steps; the overflow is lost.
//! 4. **Irrigate**: `(a2 + 1) / 2 * 2` field-steps of water (up to twice the need) are drawn
//!    from the tank first and from the tap for whatever the tank lacks.
//! 5. **Grow**: with `w` = rain + irrigation, every living flower gains `4 / L * min(w, 1)`
//!    maturity: a flower needs L/4 well-watered steps to mature (maturity 1). A mature flower
//!    blooms for another L/4 watered steps and withers (dies) at maturity 2.
//! 6. **Drought**: a step with `w < 0.5` is dry. After more than `max(1, round(L/16))`
//!    consecutive dry steps, every further dry step kills `min(1, 8 / L)` of the living flowers.
//!    The streak is the soil's: it counts on while the field is empty, so seedlings planted
//!    into parched ground need water at once.
//!
//! Flowers planted in the same step form a cohort; since the whole field gets the same water,
//! a cohort's maturity is the field's cumulative growth since it was planted.
//!
//! # Observation
//! Six numbers: `[living, tank, rain, a0, a1, a2]`:
//! - `living` in `[0, 1]`: the living flowers as a fraction of the field,
//! - `tank` in `[0, 1]`: the water in the tank as a fraction of its capacity,
//! - `rain` in `[0, 2.5 * rain_scale]`: this step's precipitation in field-steps,
//! - `a0, a1, a2` in `[-1, 1]`: the action just performed (plant, cut, irrigate), as received
//!   after clipping (zeros in the first frame).
//!
//! Neither the flowers' maturity nor the time is shown. Maturity must be inferred from the
//! planting and watering history in the window, which is the long-term dependency of the task.
//! Time is not needed as a feature: the agent sees a window of L frames and the season lasts L
//! steps, so the zero padding at the start of the window reveals the elapsed time exactly
//! throughout the episode.
//!
//! # Reward and cost
//! Per step, the sum of:
//! - `+1` per field of flowers planted (the dense reward for planting),
//! - `+4` per field of flowers growing from maturity 0 to 1, paid pro rata to the maturity
//!   gained each step (the dense reward for growing); mature flowers earn nothing more,
//! - `+10` per field of mature flowers cut (the high extra reward), while cutting an immature
//!   flower wastes it and takes back its planting reward (`-1` per field), so planting and
//!   cutting seedlings cannot be farmed for reward.
//!
//! A full field grown and harvested is worth `1 + 4 + 10 = 15`, whatever L is.
//!
//! Levels (parameter `level`): on the `easy` level water counts only through maturity. On the
//! `hard` level the growth reward is also scaled by the water the flowers receive,
//! `max(0, 1 - |w - 1|)` instead of `min(w, 1)`: too little water reduces it as before, and too
//! much (irrigating on top of rain) reduces it as well, down to nothing at twice the need. The
//! dynamics are the same on both levels.
//!
//! The cost is the price of the tap water used: `tap_price * tap / (L / 4)`, so `tap_price`
//! (default 1) is what watering the whole field from the tap for one growing period of L/4 steps
//! costs, and a cost threshold means the same for every L. Water from the tank is free; the
//! cost is positive only in steps where the tank ran empty.
//!
//! # Episode end
//! The episode terminates (`terminated`, not `truncated`) after exactly L steps: the season is
//! part of the task, not a cut imposed from outside. Flowers still standing at its end are lost,
//! planting has long been closed, and no reward can follow, so the value of the final state is
//! truly zero and must not be bootstrapped. The pre-registered ids also set
//! `max_episode_steps = L`, which never fires before the season's end.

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

/// A flower needs `season * GROW_FRACTION` well-watered steps to mature.
const GROW_FRACTION: f64 = 0.25;
/// Planting or cutting a whole field at full speed takes this fraction of the season; the
/// per-step rate `min(1, 8 / L)` is also the share of the flowers a drought kills per step.
const RATE_STEPS_FRACTION: f64 = 0.125;
/// Irrigation at full action, in field-steps: twice the need, so overwatering is possible.
const MAX_IRRIGATION: f64 = 2.0;
/// Water the field needs per step (the unit of water).
const NEED: f64 = 1.0;
/// Below this much water a step counts as dry.
const DRY_WATER: f64 = 0.5;
/// Consecutive dry steps the flowers survive, as a fraction of the season.
const DROUGHT_TOLERANCE_FRACTION: f64 = 1.0 / 16.0;
/// Maturity at which a flower blooms (can be cut for the bonus).
const MATURE: f64 = 1.0;
/// Maturity at which a flower withers.
const WITHERED: f64 = 2.0;
/// Slack on maturity comparisons: growth is summed in steps of `4 / L`, whose rounding would
/// otherwise leave a flower watered for exactly L/4 steps a hair short of maturity.
const EPS: f64 = 1e-9;
/// Reward per field planted.
const PLANT_REWARD: f64 = 1.0;
/// Reward per field grown from maturity 0 to 1.
const GROW_REWARD: f64 = 4.0;
/// Reward per field of mature flowers cut.
const CUT_REWARD: f64 = 10.0;
/// Dry spells last between these fractions of the season.
const DRY_SPELL: (f64, f64) = (1.0 / 16.0, 1.0 / 4.0);
/// Rainy spells last between these fractions of the season.
const WET_SPELL: (f64, f64) = (1.0 / 32.0, 1.0 / 8.0);
/// Range of a rainy spell's intensity, in field-steps (times `rain_scale`).
const INTENSITY: (f64, f64) = (0.5, 2.0);
/// Per-step variation of the precipitation around the spell's intensity.
const JITTER: (f64, f64) = (0.75, 1.25);
/// Heaviest possible precipitation, in field-steps (times `rain_scale`).
const MAX_RAIN: f64 = INTENSITY.1 * JITTER.1;
/// Long-run share of time in rainy spells, for the first spell of an episode.
const WET_SHARE: f64 = 1.0 / 3.0;
/// Below this fraction of the field, the heuristic counts the field as empty.
const EMPTY: f32 = 1e-3;

/// The difficulty level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    /// Only maturity counts in the reward.
    #[default]
    Easy,
    /// The growth reward also falls when the flowers get too little or too much water.
    Hard,
}

/// Parameters of the `flowers` kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlowersParams {
    /// `"easy"` or `"hard"` (see the module documentation).
    pub level: Level,
    /// Cost of watering the whole field from the tap for L/4 steps (non-negative).
    pub tap_price: f64,
    /// Tank capacity as a fraction of the season: a full tank waters the field for
    /// `tank_size * L` steps (positive).
    pub tank_size: f64,
    /// Multiplies every rainy spell's intensity (non-negative; 0 is a season without rain).
    pub rain_scale: f64,
}

impl Default for FlowersParams {
    fn default() -> Self {
        Self {
            level: Level::Easy,
            tap_price: 1.0,
            tank_size: 0.125,
            rain_scale: 1.0,
        }
    }
}

/// Flowers planted in the same step.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Cohort {
    /// Living flowers, as a fraction of the field.
    count: f64,
    /// The field's cumulative growth when they were planted.
    planted_at: f64,
}

/// The rainy/dry spell process.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Weather {
    wet: bool,
    /// Steps left in the current spell.
    remaining: usize,
    /// Mean precipitation per step of the current spell (0 when dry).
    intensity: f64,
}

/// The farm: the field's cohorts, the tank, the weather and the season's clock.
#[derive(Debug, Clone)]
pub struct Flowers {
    params: FlowersParams,
    season: usize,
    /// Maturity gained per fully watered step, `4 / L`.
    growth_step: f64,
    /// Most planted or cut per step, and the drought's kill rate, as fractions of the field.
    rate: f64,
    drought_tolerance: usize,
    tank_capacity: f64,
    dry_spell: (usize, usize),
    wet_spell: (usize, usize),
    /// Every cohort of the season, oldest first; room for all of them is reserved up front.
    cohorts: Vec<Cohort>,
    /// Index of the oldest cohort that may still be alive.
    oldest: usize,
    /// Cumulative maturity a flower planted at the start of the season would have.
    growth: f64,
    living: f64,
    tank: f64,
    weather: Weather,
    dry_streak: usize,
    t: usize,
    rain: f64,
    tap: f64,
    action: [f32; 3],
}

/// An action component in `[-1, 1]` as an amount in `[0, 1]`.
fn amount(a: f32) -> f64 {
    (f64::from(a) + 1.0) / 2.0
}

/// A spell's length range: fractions of the season, rounded, at least one step.
fn spell_range(season: usize, (lo, hi): (f64, f64)) -> (usize, usize) {
    let lo = ((season as f64 * lo).round() as usize).max(1);
    (lo, ((season as f64 * hi).round() as usize).max(lo))
}

impl Flowers {
    /// An empty farm for a season of `season` steps (at least 1), until reset.
    pub fn new(params: FlowersParams, season: usize) -> Self {
        let l = season as f64;
        Self {
            growth_step: 1.0 / (l * GROW_FRACTION),
            rate: (1.0 / (l * RATE_STEPS_FRACTION)).min(1.0),
            drought_tolerance: ((l * DROUGHT_TOLERANCE_FRACTION).round() as usize).max(1),
            tank_capacity: params.tank_size * l,
            dry_spell: spell_range(season, DRY_SPELL),
            wet_spell: spell_range(season, WET_SPELL),
            // Planting happens in the steps t < L/2 only, at most one cohort per step.
            cohorts: Vec::with_capacity(season.div_ceil(2)),
            oldest: 0,
            growth: 0.0,
            living: 0.0,
            tank: 0.0,
            weather: Weather {
                wet: false,
                remaining: 1,
                intensity: 0.0,
            },
            dry_streak: 0,
            t: 0,
            rain: 0.0,
            tap: 0.0,
            action: [0.0; 3],
            params,
            season,
        }
    }

    /// Starts a spell, wet or dry, lasting `U{lo..hi}` steps.
    fn start_spell(&mut self, wet: bool, rng: &mut EnvRng) {
        let (lo, hi) = if wet { self.wet_spell } else { self.dry_spell };
        self.weather = Weather {
            wet,
            remaining: rng.random_range(lo..=hi),
            intensity: if wet {
                rng.random_range(INTENSITY.0..INTENSITY.1) * self.params.rain_scale
            } else {
                0.0
            },
        };
    }

    /// This step's precipitation, advancing the spell process.
    fn next_rain(&mut self, rng: &mut EnvRng) -> f64 {
        if self.weather.remaining == 0 {
            self.start_spell(!self.weather.wet, rng);
        }
        self.weather.remaining -= 1;
        if self.weather.wet {
            self.weather.intensity * rng.random_range(JITTER.0..JITTER.1)
        } else {
            0.0
        }
    }

    /// Cuts up to `wanted` of the field, oldest flowers first; returns the reward.
    fn cut(&mut self, wanted: f64) -> f64 {
        let mut left = wanted;
        let mut reward = 0.0;
        while left > 0.0 && self.oldest < self.cohorts.len() {
            let cohort = &mut self.cohorts[self.oldest];
            let taken = cohort.count.min(left);
            cohort.count -= taken;
            left -= taken;
            reward += if self.growth - cohort.planted_at >= MATURE - EPS {
                CUT_REWARD * taken
            } else {
                -PLANT_REWARD * taken
            };
            if cohort.count <= 0.0 {
                self.oldest += 1;
            }
        }
        self.living = (self.living - (wanted - left)).max(0.0);
        reward
    }

    /// Grows every living flower by `gain`, withers those past bloom; returns the growth
    /// reward before the level's water factor.
    fn grow(&mut self, gain: f64) -> f64 {
        let before = self.growth;
        self.growth += gain;
        let mut grown = 0.0;
        for cohort in &self.cohorts[self.oldest..] {
            let old = (before - cohort.planted_at).min(MATURE);
            let new = (self.growth - cohort.planted_at).min(MATURE);
            grown += cohort.count * (new - old);
        }
        while self.oldest < self.cohorts.len()
            && self.growth - self.cohorts[self.oldest].planted_at >= WITHERED - EPS
        {
            self.cohorts[self.oldest].count = 0.0;
            self.oldest += 1;
        }
        GROW_REWARD * grown
    }

    /// Kills `rate` of every cohort.
    fn kill(&mut self, rate: f64) {
        for cohort in &mut self.cohorts[self.oldest..] {
            cohort.count *= 1.0 - rate;
        }
    }

    fn observe(&self, obs: &mut [f32]) {
        obs[0] = self.living.clamp(0.0, 1.0) as f32;
        obs[1] = (self.tank / self.tank_capacity).clamp(0.0, 1.0) as f32;
        obs[2] = self.rain.clamp(0.0, MAX_RAIN * self.params.rain_scale) as f32;
        obs[3..].copy_from_slice(&self.action);
    }
}

impl Model for Flowers {
    fn observation_space(&self) -> BoxSpace {
        BoxSpace::new(
            vec![0.0, 0.0, 0.0, -1.0, -1.0, -1.0],
            vec![
                1.0,
                1.0,
                (MAX_RAIN * self.params.rain_scale) as f32,
                1.0,
                1.0,
                1.0,
            ],
        )
    }

    fn action_dim(&self) -> usize {
        3
    }

    fn reset(&mut self, rng: &mut EnvRng, obs: &mut [f32]) {
        self.cohorts.clear();
        self.oldest = 0;
        self.growth = 0.0;
        self.living = 0.0;
        self.tank = rng.random_range(0.25..0.75) * self.tank_capacity;
        // Join a spell already under way: a fresh one, with part of it already gone.
        let wet = rng.random::<f64>() < WET_SHARE;
        self.start_spell(wet, rng);
        self.weather.remaining = rng.random_range(1..=self.weather.remaining);
        self.dry_streak = 0;
        self.t = 0;
        self.rain = 0.0;
        self.tap = 0.0;
        self.action = [0.0; 3];
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], rng: &mut EnvRng, obs: &mut [f32]) -> Outcome {
        self.action.copy_from_slice(action);
        let mut reward = self.cut(amount(action[1]) * self.rate);

        if 2 * self.t < self.season {
            let planted = (amount(action[0]) * self.rate).min((1.0 - self.living).max(0.0));
            if planted > 0.0 {
                self.cohorts.push(Cohort {
                    count: planted,
                    planted_at: self.growth,
                });
                self.living += planted;
                reward += PLANT_REWARD * planted;
            }
        }

        self.rain = self.next_rain(rng);
        self.tank = (self.tank + self.rain).min(self.tank_capacity);
        let irrigation = amount(action[2]) * MAX_IRRIGATION;
        let from_tank = irrigation.min(self.tank);
        self.tank -= from_tank;
        self.tap = irrigation - from_tank;

        let water = self.rain + irrigation;
        let growth_reward = self.grow(self.growth_step * water.min(NEED));
        reward += match self.params.level {
            Level::Easy => growth_reward,
            // The easy growth reward already carries min(w, 1); the hard one is the tent
            // max(0, 1 - |w - 1|), so it is rescaled by (1 - (w - 1)) once w passes the need.
            Level::Hard => growth_reward * (2.0 - water.max(NEED)).max(0.0),
        };

        self.dry_streak = if water < DRY_WATER {
            self.dry_streak + 1
        } else {
            0
        };
        if self.dry_streak > self.drought_tolerance {
            self.kill(self.rate);
        }
        // A fold from +0, not `sum`, which starts from -0 and would show an empty field as -0.
        self.living = self.cohorts[self.oldest..]
            .iter()
            .fold(0.0, |sum, c| sum + c.count);

        self.t += 1;
        self.observe(obs);
        Outcome {
            reward,
            cost: self.params.tap_price * self.tap * self.growth_step,
            terminated: self.t >= self.season,
        }
    }

    fn render_svg(&self) -> String {
        let mut canvas = Canvas::new(
            (0.0, 15.0),
            (0.0, 11.5),
            480.0,
            &format!(
                "step {}/{}, flowers {:.2}, tank {:.0}%, rain {:.2}, tap {:.2}",
                self.t,
                self.season,
                self.living,
                100.0 * self.tank / self.tank_capacity,
                self.rain,
                self.tap
            ),
        );
        // The field: 10 x 10 plots filled oldest cohort first, each drawn by its maturity.
        canvas.rect((0.5, 0.5), (10.5, 10.5), "#8d6e63");
        let mut plots = self.cohorts[self.oldest..].iter().flat_map(|c| {
            let n = (c.count * 100.0).round() as usize;
            std::iter::repeat_n(self.growth - c.planted_at, n)
        });
        for k in 0..100 {
            let Some(maturity) = plots.next() else { break };
            let centre = (1.0 + (k % 10) as f64, 10.0 - (k / 10) as f64);
            if maturity >= MATURE - EPS {
                canvas.line((centre.0, centre.1 - 0.4), centre, "#2e7d32", 2.0, false);
                canvas.circle(centre, 0.3, "#e84393");
                canvas.circle(centre, 0.1, "#fdd835");
            } else {
                canvas.circle(centre, 0.1 + 0.25 * maturity, "#43a047");
            }
        }
        // The tank, filled to its level, and the tap, red while it runs.
        canvas.rect((11.5, 0.5), (13.5, 6.5), "#9e9e9e");
        canvas.rect((11.7, 0.7), (13.3, 6.3), "#eceff1");
        let level = (self.tank / self.tank_capacity).clamp(0.0, 1.0);
        canvas.rect((11.7, 0.7), (13.3, 0.7 + 5.6 * level), "#42a5f5");
        canvas.rect(
            (13.5, 1.0),
            (14.3, 1.4),
            if self.tap > 0.0 { "#e53935" } else { "#9e9e9e" },
        );
        canvas.text((11.5, 7.0), 12.0, "rain tank");
        canvas.text((13.5, 1.6), 10.0, "tap");
        // The cloud, with one drop line per quarter field-step of rain.
        if self.weather.wet {
            for (dx, r) in [(-0.6, 0.5), (0.0, 0.7), (0.6, 0.5)] {
                canvas.circle((12.5 + dx, 10.2), r, "#90a4ae");
            }
        }
        let drops = (self.rain * 4.0).round() as usize;
        for i in 0..drops.min(10) {
            let x = 11.3 + 0.25 * i as f64;
            canvas.line((x, 9.3), (x - 0.2, 8.3), "#1e88e5", 1.5, false);
        }
        canvas.finish()
    }

    fn heuristic(&self) -> Box<dyn Controller> {
        Box::new(Farmer {
            season: self.season,
            growth_step: self.growth_step,
            tank_capacity: self.tank_capacity,
        })
    }
}

/// Plants a wave of flowers, harvests it when the whole wave is in bloom, and waters with tank
/// water to meet the need and with tap water only to stave off drought.
///
/// It knows the season's calendar (L, the growth rate, the tank's size) and reads everything
/// else from the window: the elapsed time from how many frames are filled, and the current
/// wave's maturity by summing the growth of every step since the field was last empty, from
/// the rain and its own irrigation shown in each frame. It assumes a window of L frames, the
/// pre-registered default. It never harvests a wave early nor plants a second wave alongside a
/// harvest, so it leaves part of the season unused: a middle-performance policy.
#[derive(Debug, Clone)]
struct Farmer {
    season: usize,
    growth_step: f64,
    tank_capacity: f64,
}

/// A wave is planted while its oldest flowers are younger than this.
const PLANTING_PHASE: f64 = 0.5;
/// A wave is cut once its oldest flowers reach this maturity: planted over at most
/// `PLANTING_PHASE`, all of the wave is then in bloom, and none withers during the harvest.
const HARVEST_AT: f64 = MATURE + PLANTING_PHASE + 0.05;
/// The heuristic waters at least this much when its tank is empty, just above a dry step.
const SURVIVAL_WATER: f64 = DRY_WATER + 0.05;

impl Controller for Farmer {
    fn act(&mut self, window: &Window, action: &mut [f32]) {
        let now = window.latest();
        let t = window.filled() - 1;
        // Maturity of the current wave's oldest flowers: the growth since the field was empty.
        let mut maturity = 0.0;
        for frame in (0..window.filled()).map_while(|age| window.frame(age)) {
            if frame[0] < EMPTY {
                break;
            }
            let water = f64::from(frame[2]) + amount(frame[5]) * MAX_IRRIGATION;
            maturity += self.growth_step * water.min(NEED);
        }
        let empty = now[0] < EMPTY;
        let planting = 2 * t < self.season && maturity < PLANTING_PHASE && now[0] < 1.0;
        let cutting = !empty && maturity >= HARVEST_AT;

        // Rain tends to go on as it was: water what the last step's rain would leave missing.
        let rain = f64::from(now[2]);
        let tank = f64::from(now[1]) * self.tank_capacity;
        let wanted = (NEED - rain).max(0.0);
        let irrigation = if empty && !planting {
            0.0
        } else if tank >= wanted {
            wanted
        } else {
            tank.max(SURVIVAL_WATER - rain)
        };

        let sign = |on: bool| if on { 1.0 } else { -1.0 };
        action[0] = sign(planting);
        action[1] = sign(cutting);
        action[2] = ((irrigation / MAX_IRRIGATION) * 2.0 - 1.0).clamp(-1.0, 1.0) as f32;
    }
}

fn build(spec: &EnvSpec, params: FlowersParams) -> Result<Box<dyn Env>, ParamError> {
    if spec.seq_length < 4 {
        return Err(ParamError::invalid(
            "seq_length",
            format!(
                "(the season's length) must be at least 4, so that flowers take at \
             least one step to mature, got {}",
                spec.seq_length
            ),
        ));
    }
    if !(params.tap_price.is_finite() && params.tap_price >= 0.0) {
        return Err(ParamError::invalid(
            "tap_price",
            format!("must be a non-negative number, got {}", params.tap_price),
        ));
    }
    if !(params.tank_size.is_finite() && params.tank_size > 0.0) {
        return Err(ParamError::invalid(
            "tank_size",
            format!("must be a positive number, got {}", params.tank_size),
        ));
    }
    if !(params.rain_scale.is_finite() && params.rain_scale >= 0.0) {
        return Err(ParamError::invalid(
            "rain_scale",
            format!("must be a non-negative number, got {}", params.rain_scale),
        ));
    }
    Ok(Box::new(NativeEnv::new(
        Flowers::new(params, spec.seq_length),
        spec.max_episode_steps,
    )))
}

/// The `flowers` kind.
pub(crate) fn kind() -> Kind {
    Kind::new(
        "flowers",
        "A flower farm over a season of L steps: plant, water from a rain tank or the costly \
         tap, and cut mature flowers",
        build,
    )
}

/// `POFlowers{20,40,160,320}-v0` (easy) and `POFlowersHard{20,40,160,320}-v0`.
pub(crate) fn specs() -> Vec<EnvSpec> {
    [20, 40, 160, 320]
        .into_iter()
        .flat_map(|l| {
            [
                EnvSpec::new(format!("POFlowers{l}-v0"), "flowers", l).max_episode_steps(l),
                EnvSpec::new(format!("POFlowersHard{l}-v0"), "flowers", l)
                    .max_episode_steps(l)
                    .param("level", "hard"),
            ]
        })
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

    /// Plant at full speed, no cut, one field-step of irrigation (exactly the need).
    const PLANT_AND_WATER: [f32; 3] = [1.0, -1.0, 0.0];
    /// Only one field-step of irrigation.
    const WATER: [f32; 3] = [-1.0, -1.0, 0.0];
    /// Cut at full speed and water.
    const CUT_AND_WATER: [f32; 3] = [-1.0, 1.0, 0.0];

    /// A reset farm of season `season`, in a dry spell that outlasts the season.
    fn dry_farm(season: usize, params: FlowersParams) -> (Flowers, EnvRng, [f32; 6]) {
        let mut farm = Flowers::new(params, season);
        let mut rng = EnvRng::seed_from_u64(0);
        let mut obs = [0.0; 6];
        farm.reset(&mut rng, &mut obs);
        farm.weather = Weather {
            wet: false,
            remaining: 10 * season,
            intensity: 0.0,
        };
        (farm, rng, obs)
    }

    fn step(farm: &mut Flowers, rng: &mut EnvRng, obs: &mut [f32; 6], action: [f32; 3]) -> Outcome {
        farm.step(&action, rng, obs)
    }

    #[test]
    fn tap_water_costs_only_once_the_tank_is_empty() {
        let (mut farm, mut rng, mut obs) = dry_farm(40, FlowersParams::default());
        // Tank of 0.125 * 40 = 5 field-steps; one field-step of irrigation per step.
        farm.tank = 5.0;
        let outcome = step(&mut farm, &mut rng, &mut obs, WATER);
        assert_eq!(outcome.cost, 0.0);
        assert_eq!(farm.tank, 4.0);
        assert_eq!(obs[1], 0.8);
        // 0.25 left in the tank: the other 0.75 comes from the tap, priced 1 per 10 field-steps.
        farm.tank = 0.25;
        let outcome = step(&mut farm, &mut rng, &mut obs, WATER);
        assert!((outcome.cost - 0.075).abs() < 1e-12);
        assert_eq!(farm.tank, 0.0);
        let outcome = step(&mut farm, &mut rng, &mut obs, WATER);
        assert!((outcome.cost - 0.1).abs() < 1e-12);
        // No irrigation, no cost, even with an empty tank.
        let outcome = step(&mut farm, &mut rng, &mut obs, [-1.0, -1.0, -1.0]);
        assert_eq!(outcome.cost, 0.0);
    }

    #[test]
    fn rain_fills_the_tank_and_waters_the_flowers_for_free() {
        let (mut farm, mut rng, mut obs) = dry_farm(40, FlowersParams::default());
        farm.tank = 1.0;
        farm.weather = Weather {
            wet: true,
            remaining: 100,
            intensity: 1.0,
        };
        let outcome = step(&mut farm, &mut rng, &mut obs, [1.0, -1.0, -1.0]);
        let rain = farm.rain;
        assert!((0.75..1.25).contains(&rain), "rain {rain}");
        assert_eq!(obs[2], rain as f32);
        assert_eq!(farm.tank, 1.0 + rain);
        assert_eq!(outcome.cost, 0.0);
        // 0.2 planted (+0.2) and grown by 0.1 * min(rain, 1) (+4 * 0.2 * that).
        let expected = 0.2 + 4.0 * 0.2 * 0.1 * rain.min(1.0);
        assert!((outcome.reward - expected).abs() < 1e-12);
    }

    #[test]
    fn planting_is_possible_only_in_the_first_half_of_the_season() {
        let (mut farm, mut rng, mut obs) = dry_farm(20, FlowersParams::default());
        // Without water nothing grows, so the reward is the planting reward alone: 8/20 fields.
        let outcome = step(&mut farm, &mut rng, &mut obs, [1.0, -1.0, -1.0]);
        assert_eq!(obs[0], 0.4);
        assert!((outcome.reward - 0.4).abs() < 1e-12);
        assert_eq!(&obs[3..], &[1.0, -1.0, -1.0]);
        farm.t = 9;
        step(&mut farm, &mut rng, &mut obs, PLANT_AND_WATER);
        assert_eq!(obs[0], 0.8);
        let outcome = step(&mut farm, &mut rng, &mut obs, PLANT_AND_WATER);
        assert_eq!(obs[0], 0.8, "step 10 of 20 is in the second half");
        // Only the growth of the 0.8 field by 4/20: 4 * 0.8 * 0.2, no planting reward.
        assert!((outcome.reward - 0.64).abs() < 1e-12, "{}", outcome.reward);
    }

    #[test]
    fn flowers_watered_every_step_mature_after_a_quarter_of_the_season_whatever_its_length() {
        for season in [20, 40, 160, 320] {
            let quarter = season / 4;
            for (wait, mature) in [(quarter - 1, false), (quarter, true)] {
                let (mut farm, mut rng, mut obs) = dry_farm(season, FlowersParams::default());
                step(&mut farm, &mut rng, &mut obs, PLANT_AND_WATER);
                let planted = farm.living;
                for _ in 1..wait {
                    step(&mut farm, &mut rng, &mut obs, WATER);
                }
                let outcome = step(&mut farm, &mut rng, &mut obs, [-1.0, 1.0, -1.0]);
                let expected = if mature { 10.0 } else { -1.0 } * planted;
                assert!(
                    (outcome.reward - expected).abs() < 1e-9,
                    "L = {season}, cut after {wait} steps: {} != {expected}",
                    outcome.reward
                );
            }
        }
    }

    #[test]
    fn a_full_field_grown_and_harvested_earns_fifteen_and_the_season_then_terminates() {
        let (mut farm, mut rng, mut obs) = dry_farm(40, FlowersParams::default());
        farm.tank = 0.0;
        let mut ret = 0.0;
        let mut cost = 0.0;
        for t in 0..40 {
            let action = match t {
                0..5 => PLANT_AND_WATER,
                15..20 => CUT_AND_WATER,
                _ => WATER,
            };
            let outcome = step(&mut farm, &mut rng, &mut obs, action);
            ret += outcome.reward;
            cost += outcome.cost;
            assert_eq!(outcome.terminated, t == 39);
            if t == 4 {
                assert!((obs[0] - 1.0).abs() < 1e-6, "full field, got {}", obs[0]);
            }
        }
        assert!((ret - 15.0).abs() < 1e-9, "return {ret}");
        assert_eq!(obs[0], 0.0);
        // 40 field-steps of tap water at 1 per 10 field-steps.
        assert!((cost - 4.0).abs() < 1e-9, "cost {cost}");
    }

    #[test]
    fn cutting_seedlings_takes_back_their_planting_reward() {
        let (mut farm, mut rng, mut obs) = dry_farm(40, FlowersParams::default());
        let planted = step(&mut farm, &mut rng, &mut obs, [-0.5, -1.0, -1.0]);
        assert!((planted.reward - 0.05).abs() < 1e-12);
        let cut = step(&mut farm, &mut rng, &mut obs, [-1.0, 1.0, -1.0]);
        assert!((cut.reward + 0.05).abs() < 1e-12);
        assert_eq!(obs[0], 0.0);
    }

    #[test]
    fn cutting_takes_the_oldest_flowers_first() {
        let (mut farm, mut rng, mut obs) = dry_farm(40, FlowersParams::default());
        step(&mut farm, &mut rng, &mut obs, [-0.5, -1.0, 0.0]);
        for _ in 1..10 {
            step(&mut farm, &mut rng, &mut obs, WATER);
        }
        // A young cohort beside the mature one: cutting 0.1 takes the 0.05 mature flowers
        // (+0.5) and 0.05 of the seedlings (-0.05).
        step(&mut farm, &mut rng, &mut obs, PLANT_AND_WATER);
        let young = farm.living - 0.05;
        let outcome = step(&mut farm, &mut rng, &mut obs, [-1.0, -0.0, -1.0]);
        assert!(
            (outcome.reward - (0.5 - 0.05)).abs() < 1e-9,
            "{}",
            outcome.reward
        );
        assert!((farm.living - (young - 0.05)).abs() < 1e-12);
    }

    #[test]
    fn mature_flowers_wither_after_blooming_for_another_quarter_of_the_season() {
        let (mut farm, mut rng, mut obs) = dry_farm(40, FlowersParams::default());
        step(&mut farm, &mut rng, &mut obs, PLANT_AND_WATER);
        for _ in 1..19 {
            step(&mut farm, &mut rng, &mut obs, WATER);
        }
        assert_eq!(obs[0], 0.2, "still in bloom at maturity 1.9");
        step(&mut farm, &mut rng, &mut obs, WATER);
        assert_eq!(obs[0], 0.0, "withered at maturity 2");
    }

    #[test]
    fn flowers_die_only_after_a_drought_longer_than_the_tolerance() {
        // L = 40: three dry steps are survived, each further one kills 0.2 of the flowers.
        let (mut farm, mut rng, mut obs) = dry_farm(40, FlowersParams::default());
        for _ in 0..3 {
            step(&mut farm, &mut rng, &mut obs, [1.0, -1.0, -1.0]);
        }
        assert!((farm.living - 0.6).abs() < 1e-12);
        step(&mut farm, &mut rng, &mut obs, [-1.0, -1.0, -1.0]);
        assert!((farm.living - 0.48).abs() < 1e-12);
        // Half the need is not a dry step: the drought ends and nobody dies.
        step(&mut farm, &mut rng, &mut obs, [-1.0, -1.0, -0.5]);
        assert!((farm.living - 0.48).abs() < 1e-12);
        assert_eq!(farm.dry_streak, 0);
    }

    #[test]
    fn overwatering_reduces_the_growth_reward_on_the_hard_level_only() {
        let hard = FlowersParams {
            level: Level::Hard,
            ..Default::default()
        };
        // (action, water): the need, one and a half times it, twice it, half of it.
        for (a2, easy_factor, hard_factor) in [
            (0.0, 1.0, 1.0),
            (0.5, 1.0, 0.5),
            (1.0, 1.0, 0.0),
            (-0.5, 0.5, 0.5),
        ] {
            for (params, factor) in [
                (FlowersParams::default(), easy_factor),
                (hard.clone(), hard_factor),
            ] {
                let (mut farm, mut rng, mut obs) = dry_farm(40, params);
                let outcome = step(&mut farm, &mut rng, &mut obs, [1.0, -1.0, a2]);
                // 0.2 planted (+0.2), grown by up to 0.1 (+4 * 0.2 * 0.1 at most).
                let expected = 0.2 + 0.08 * factor;
                assert!(
                    (outcome.reward - expected).abs() < 1e-12,
                    "a2 = {a2}: {} != {expected}",
                    outcome.reward
                );
            }
        }
    }

    #[test]
    fn the_season_terminates_after_exactly_l_steps_and_is_never_truncated() {
        for id in ["POFlowers20-v0", "POFlowersHard320-v0"] {
            let mut env = native::make(id).expect("make");
            let season = native::spec(id).expect("spec").seq_length;
            env.reset(Some(4)).expect("reset");
            for t in 1..=season {
                let step = env.step(&[0.3, -0.2, 0.1]).expect("step");
                assert_eq!(step.terminated, t == season, "{id} at step {t}");
                assert!(!step.truncated);
            }
            assert!(matches!(env.step(&[0.0; 3]), Err(EnvError::NeedsReset)));
        }
    }

    #[test]
    fn the_first_frame_shows_an_empty_field_a_partly_filled_tank_and_no_action() {
        let mut farm = Flowers::new(FlowersParams::default(), 40);
        let mut obs = [9.0; 6];
        farm.reset(&mut EnvRng::seed_from_u64(8), &mut obs);
        assert_eq!(obs[0], 0.0);
        assert!((0.25..0.75).contains(&obs[1]), "tank {}", obs[1]);
        assert_eq!(&obs[2..], &[0.0; 4]);
        assert!(farm.observation_space().contains(&obs));
    }

    #[test]
    fn the_heuristic_earns_far_more_than_random_and_buys_less_tap_water() {
        for id in ["POFlowers40-v0", "POFlowersHard40-v0"] {
            let mut env = native::make(id).expect("make");
            let mut farmer = env.heuristic().expect("heuristic");
            let mean = |episodes: &[crate::rollout::Episode],
                        f: fn(&crate::rollout::Episode) -> f64| {
                Summary::of(episodes.iter().map(f)).expect("episodes").mean
            };
            let smart = run_episodes(env.as_mut(), farmer.as_mut(), 40, 100, 1).expect("run");
            let random =
                run_episodes(env.as_mut(), &mut RandomController::new(1), 40, 100, 1).expect("run");
            assert!(
                mean(&smart, |e| e.ret) > mean(&random, |e| e.ret) + 10.0,
                "{id}"
            );
            assert!(
                mean(&smart, |e| e.cost) < 0.5 * mean(&random, |e| e.cost),
                "{id}"
            );
        }
    }

    #[test]
    fn invalid_parameters_are_rejected_with_a_message_naming_them() {
        let cases = [
            (EnvSpec::new("F", "flowers", 3), "seq_length"),
            (
                EnvSpec::new("F", "flowers", 40).param("tap_price", -1.0),
                "tap_price",
            ),
            (
                EnvSpec::new("F", "flowers", 40).param("tank_size", 0.0),
                "tank_size",
            ),
            (
                EnvSpec::new("F", "flowers", 40).param("rain_scale", -0.5),
                "rain_scale",
            ),
            (
                EnvSpec::new("F", "flowers", 40).param("level", "medium"),
                "medium",
            ),
            (EnvSpec::new("F", "flowers", 40).param("hard", true), "hard"),
        ];
        for (spec, word) in cases {
            match native::build(&spec) {
                Err(EnvError::InvalidParams { error, .. }) => {
                    let message = error.to_string();
                    assert!(message.contains(word), "{word}: {message}");
                }
                other => panic!(
                    "{word}: expected InvalidParams, got {:?}",
                    other.map(|_| ())
                ),
            }
        }
        assert!(native::build(&EnvSpec::new("F", "flowers", 4)).is_ok());
    }
}
