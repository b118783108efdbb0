//! The metrics a run records, by name: the one list that the runner writes and the tables,
//! charts, CLI and (through `GET /api/vocabulary`) the web page read.
//!
//! Per epoch a point is indexed by the epoch; per training episode by the environment step it
//! ended at (stable across resumes); the `final/...` figures once, at index 0, after the final
//! evaluation. Names are stable: stored executions keep them.

use serde::Serialize;
use utoipa::ToSchema;

/// A training episode's return (per training episode).
pub const EPISODE_RETURN: &str = "episode/return";
/// A training episode's cost (per training episode).
pub const EPISODE_COST: &str = "episode/cost";
/// A training episode's length in steps (per training episode).
pub const EPISODE_LENGTH: &str = "episode/length";

/// Mean return of the epoch's deterministic test episodes.
pub const TEST_RETURN: &str = "test/return";
/// Standard deviation of the epoch's test returns.
pub const TEST_RETURN_STD: &str = "test/return_std";
/// Mean cost of the epoch's deterministic test episodes.
pub const TEST_COST: &str = "test/cost";
/// Standard deviation of the epoch's test costs.
pub const TEST_COST_STD: &str = "test/cost_std";
/// Mean return of the training episodes that ended in the epoch.
pub const TRAIN_RETURN: &str = "train/return";
/// Mean cost of the training episodes that ended in the epoch.
pub const TRAIN_COST: &str = "train/cost";
/// The entropy temperature at the epoch's end.
pub const ALPHA: &str = "alpha";
/// The safety temperature (Lagrange multiplier of the cost constraint) at the epoch's end.
pub const SIGMA: &str = "sigma";
/// A PID Lagrangian's proportional term in sigma, at the epoch's end.
pub const SIGMA_P: &str = "sigma/p";
/// Its integral term.
pub const SIGMA_I: &str = "sigma/i";
/// Its derivative term.
pub const SIGMA_D: &str = "sigma/d";
/// Mean loss of the twin critics over the epoch's updates.
pub const LOSS_Q: &str = "loss/q";
/// Mean loss of the twin cost critics over the epoch's updates.
pub const LOSS_COST_Q: &str = "loss/cost_q";
/// Mean loss of the actor over the epoch's updates.
pub const LOSS_ACTOR: &str = "loss/actor";
/// Mean entropy of the policy over the epoch's updates.
pub const ENTROPY: &str = "entropy";
/// The value the cost critics are held to (the cost limit, discounted and scheduled).
pub const COST_THRESHOLD: &str = "cost_threshold";
/// R: the return of every training step so far.
pub const CUMULATIVE_RETURN: &str = "cumulative/return";
/// Z: the cost of every training step so far.
pub const CUMULATIVE_COST: &str = "cumulative/cost";
/// Environment steps per second over the epoch.
pub const STEPS_PER_SECOND: &str = "steps_per_second";
/// Learner updates so far.
pub const UPDATES: &str = "updates";
/// Seconds since the run started, where a run reports it as a series of its own (polab's runner
/// puts the wall time on every point instead, and reports [`FINAL_WALL_TIME`]).
pub const WALL_TIME: &str = "wall_time";

/// Mean return of the final evaluation's test episodes.
pub const FINAL_TEST_RETURN: &str = "final/test/return";
/// Standard deviation of the final evaluation's returns.
pub const FINAL_TEST_RETURN_STD: &str = "final/test/return_std";
/// Mean cost of the final evaluation's test episodes.
pub const FINAL_TEST_COST: &str = "final/test/cost";
/// Standard deviation of the final evaluation's costs.
pub const FINAL_TEST_COST_STD: &str = "final/test/cost_std";
/// Mean return of the training episodes acted wholly by the agent, pre-training's left out (the
/// thesis's training return "after random exploration", table 7.3).
pub const FINAL_TRAIN_RETURN: &str = "final/train/return";
/// Mean cost of those episodes.
pub const FINAL_TRAIN_COST: &str = "final/train/cost";
/// R at the end of training.
pub const FINAL_CUMULATIVE_RETURN: &str = "final/cumulative/return";
/// Z at the end of training.
pub const FINAL_CUMULATIVE_COST: &str = "final/cumulative/cost";
/// The run's wall time in seconds.
pub const FINAL_WALL_TIME: &str = "final/wall_time";
/// Trainable parameters of the actor (the thesis's figure 7.12 counts one network).
pub const PARAMETERS_ACTOR: &str = "parameters/actor";
/// Trainable parameters of both Q networks together.
pub const PARAMETERS_CRITICS: &str = "parameters/critics";

/// A metric of [`ALL`], described for people and for the page.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct Metric {
    /// Its name, as stored.
    pub name: &'static str,
    /// What it measures.
    pub description: &'static str,
    /// Whether it is an episode's cost, in the units of the cost limit d (charts of it draw the
    /// executions' limits).
    pub cost: bool,
}

const fn metric(name: &'static str, description: &'static str) -> Metric {
    Metric {
        name,
        description,
        cost: false,
    }
}

const fn cost(name: &'static str, description: &'static str) -> Metric {
    Metric {
        name,
        description,
        cost: true,
    }
}

/// Every metric polab's runner records, in the order a person reads them.
pub const ALL: [Metric; 34] = [
    metric(TEST_RETURN, "mean return of the epoch's test episodes"),
    metric(TEST_RETURN_STD, "std of the epoch's test returns"),
    cost(TEST_COST, "mean cost of the epoch's test episodes"),
    metric(TEST_COST_STD, "std of the epoch's test costs"),
    metric(TRAIN_RETURN, "mean return of the epoch's training episodes"),
    cost(TRAIN_COST, "mean cost of the epoch's training episodes"),
    metric(ALPHA, "entropy temperature"),
    metric(SIGMA, "safety temperature (Lagrange multiplier)"),
    metric(SIGMA_P, "sigma's proportional term (PID Lagrangian)"),
    metric(SIGMA_I, "sigma's integral term (PID Lagrangian)"),
    metric(SIGMA_D, "sigma's derivative term (PID Lagrangian)"),
    metric(LOSS_Q, "critics' loss"),
    metric(LOSS_COST_Q, "cost critics' loss"),
    metric(LOSS_ACTOR, "actor's loss"),
    metric(ENTROPY, "policy entropy"),
    metric(COST_THRESHOLD, "the value the cost critics are held to"),
    metric(CUMULATIVE_RETURN, "R, the return of all training so far"),
    metric(CUMULATIVE_COST, "Z, the cost of all training so far"),
    metric(STEPS_PER_SECOND, "environment steps per second"),
    metric(UPDATES, "learner updates so far"),
    metric(EPISODE_RETURN, "a training episode's return"),
    cost(EPISODE_COST, "a training episode's cost"),
    metric(EPISODE_LENGTH, "a training episode's length"),
    metric(FINAL_TEST_RETURN, "mean return of the final evaluation"),
    metric(
        FINAL_TEST_RETURN_STD,
        "std of the final evaluation's returns",
    ),
    cost(FINAL_TEST_COST, "mean cost of the final evaluation"),
    metric(FINAL_TEST_COST_STD, "std of the final evaluation's costs"),
    metric(
        FINAL_TRAIN_RETURN,
        "mean return of the training episodes after pre-training",
    ),
    cost(
        FINAL_TRAIN_COST,
        "mean cost of the training episodes after pre-training",
    ),
    metric(FINAL_CUMULATIVE_RETURN, "R at the end of training"),
    metric(FINAL_CUMULATIVE_COST, "Z at the end of training"),
    metric(FINAL_WALL_TIME, "the run's wall time in seconds"),
    metric(PARAMETERS_ACTOR, "the actor's trainable parameters"),
    metric(PARAMETERS_CRITICS, "both Q networks' trainable parameters"),
];

/// Whether `name` is an episode's cost, comparable with the cost limit d. Metrics that
/// [`ALL`] does not know (a Python user's own) are costs when their last path segment is
/// `cost`, as `eval/cost`.
pub fn is_cost(name: &str) -> bool {
    match ALL.iter().find(|m| m.name == name) {
        Some(m) => m.cost,
        None => name.rsplit('/').next() == Some("cost"),
    }
}

/// The charts an execution's page shows first, of those it has.
pub const OVERVIEW: [&str; 6] = [
    TEST_RETURN,
    TEST_COST,
    TRAIN_RETURN,
    TRAIN_COST,
    ALPHA,
    SIGMA,
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_metric_is_listed_once() {
        let mut names: Vec<_> = ALL.iter().map(|m| m.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), ALL.len());
    }

    #[test]
    fn episode_costs_are_costs_and_sums_of_costs_are_not() {
        assert!(is_cost(TEST_COST) && is_cost(FINAL_TEST_COST) && is_cost(EPISODE_COST));
        assert!(is_cost(FINAL_TRAIN_COST));
        assert!(!is_cost(CUMULATIVE_COST) && !is_cost(TEST_COST_STD) && !is_cost(LOSS_COST_Q));
        assert!(is_cost("eval/cost") && !is_cost("eval/return"));
    }
}
