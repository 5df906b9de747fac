//! Curriculum escalation (paper §III-C, §IV-C.4): training starts at an obstacle-free level and
//! moves to denser obstacle fields (levels 0–4, densities in `sim`'s `[curriculum]`) once the
//! policy has mastered the current one.
//!
//! Two plans:
//! - **Adaptive** (the paper's rule, with a performance gate): after every iteration, the
//!   figures of the episodes that ran at the current level are recorded ([`LevelFigures`]). The
//!   level is raised when (a) at least `min_steps_per_level` env steps were spent at it, (b)
//!   `2·window` iterations with episodes were recorded there, (c) the return has converged: with
//!   M₁ the mean of the last `window` iterations' returns and M₀ the mean of the `window` before
//!   them, |M₁ − M₀| / max(|M₀|, 1) < `epsilon` — a return still rising *or falling* has not —
//!   and (d) the policy performs at this level: over the last `window` iterations the mean
//!   share of episodes that kept their clearance (no body within `sim`'s `reward.margins` plus
//!   `reward.clearance`: the collision-free rate where the clearance is 0) is at least
//!   `min_collision_free_rate`, the mean second-half E/G at most `max_formation_error` and the
//!   mean progress toward the destination at least `min_progress` of the top speed v_max.
//!   Without (d) a flat return counts as mastery even when the team collides or never forms,
//!   and the levels rise at about the minimum steps per level; without its progress, a formed
//!   team standing still (which keeps its clearance and its shape) would.
//! - **Fixed**: a schedule `level:steps,...`, for scripted sweeps; the last level stays.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

use crate::algo::error::ConfigError;

/// The highest curriculum level.
pub const MAX_LEVEL: usize = 4;
/// The largest step count a budget or schedule may name: 10¹⁴ env steps, about a thousand years
/// at this machine's ~4 000 env steps/s — beyond it a number is a typo, not a plan.
pub const MAX_STEPS: u64 = 100_000_000_000_000;

/// The adaptive rule's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EscalationRule {
    /// Relative improvement of the return's moving average under which it counts as converged.
    /// (default 0.02.)
    pub epsilon: f64,
    /// Iterations in each of the two moving-average windows. (default 10.)
    pub window: usize,
    /// Env steps at a level before it may be left. (default 200 000.)
    pub min_steps_per_level: u64,
    /// The level training stops escalating at. (default 4.)
    pub max_level: usize,
    /// Mean share of the last window's episodes at a level that kept their clearance before it
    /// may be left: the episodes the reward's r_avoid paid nothing in, so at `reward.clearance`
    /// 0 the collision-free rate. (default 0.9: the project's level-3 bar.)
    pub min_collision_free_rate: f64,
    /// Mean second-half E/G over the last window's episodes at a level before it may be left.
    /// (default 0.05: the project's level-3 bar, and the E/G under which a formation counts as
    /// converged in evaluation.)
    pub max_formation_error: f64,
    /// Mean progress toward the destination over the last window's episodes at a level, as a
    /// share of the top speed v_max, before it may be left. (default 0.25: a team driving at a
    /// quarter of its top speed, a third of what the default recipe learns at level 0 —
    /// enough to tell a team that navigates from one that stands formed.)
    pub min_progress: f64,
}

impl Default for EscalationRule {
    fn default() -> Self {
        EscalationRule {
            epsilon: 0.02,
            window: 10,
            min_steps_per_level: 200_000,
            max_level: MAX_LEVEL,
            min_collision_free_rate: 0.9,
            max_formation_error: 0.05,
            min_progress: 0.25,
        }
    }
}

/// How the level moves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CurriculumPlan {
    Adaptive(EscalationRule),
    /// (level, env steps at it), in order.
    Fixed(Vec<(usize, u64)>),
}

impl Default for CurriculumPlan {
    fn default() -> Self {
        CurriculumPlan::Adaptive(EscalationRule::default())
    }
}

impl CurriculumPlan {
    /// Parses `adaptive` or a fixed schedule `0:2M,1:500k,2:1500000` (k and M multiply by 10³ and
    /// 10⁶).
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        if text == "adaptive" {
            return Ok(CurriculumPlan::default());
        }
        let mut schedule = Vec::new();
        for item in text.split(',') {
            let (level, steps) = item.split_once(':').ok_or_else(|| {
                ConfigError::unparsable("--curriculum", item, "`level:steps` (or use `adaptive`)")
            })?;
            let level: usize = level
                .trim()
                .parse()
                .map_err(|_| ConfigError::unparsable("--curriculum", level, "a level number"))?;
            if level > MAX_LEVEL {
                return Err(ConfigError::out_of_range(
                    "--curriculum level",
                    level,
                    format!("must be at most {MAX_LEVEL}"),
                ));
            }
            schedule.push((level, parse_steps(steps.trim())?));
        }
        Ok(CurriculumPlan::Fixed(schedule))
    }

    /// Checks the plan against a scenario with `levels` curriculum levels (its densities).
    pub fn validate(&self, levels: usize) -> Result<(), ConfigError> {
        let top = levels.min(MAX_LEVEL + 1).saturating_sub(1);
        let fits = |level: usize, field: &str| {
            if level > top {
                Err(ConfigError::out_of_range(
                    format!("curriculum.{field}"),
                    level,
                    format!("the scenario's levels are 0–{top} (curriculum.densities)"),
                ))
            } else {
                Ok(())
            }
        };
        match self {
            CurriculumPlan::Adaptive(r) => {
                fits(r.max_level, "adaptive.max_level")?;
                if !(r.epsilon.is_finite()) {
                    return Err(ConfigError::out_of_range(
                        "curriculum.adaptive.epsilon",
                        r.epsilon,
                        "must be finite",
                    ));
                }
                if !(0.0..=1.0).contains(&r.min_collision_free_rate) {
                    return Err(ConfigError::out_of_range(
                        "curriculum.adaptive.min_collision_free_rate",
                        r.min_collision_free_rate,
                        "must be in [0, 1]",
                    ));
                }
                if !(0.0..=1.0).contains(&r.min_progress) {
                    return Err(ConfigError::out_of_range(
                        "curriculum.adaptive.min_progress",
                        r.min_progress,
                        "must be in [0, 1] (a share of the top speed)",
                    ));
                }
                if r.max_formation_error.is_nan() || r.max_formation_error < 0.0 {
                    return Err(ConfigError::out_of_range(
                        "curriculum.adaptive.max_formation_error",
                        r.max_formation_error,
                        "must be ≥ 0 (inf: no bound)",
                    ));
                }
                if r.window == 0 {
                    return Err(ConfigError::out_of_range(
                        "curriculum.adaptive.window",
                        0,
                        "must be ≥ 1",
                    ));
                }
                Ok(())
            }
            CurriculumPlan::Fixed(s) if s.is_empty() => Err(ConfigError::out_of_range(
                "curriculum.fixed",
                "[]",
                "the schedule needs at least one (level, steps) pair",
            )),
            CurriculumPlan::Fixed(s) => s
                .iter()
                .try_for_each(|&(level, _)| fits(level, "fixed level")),
        }
    }
}

/// `2M`, `500k`, `1500000`.
pub fn parse_steps(text: &str) -> Result<u64, ConfigError> {
    let not_a_count =
        || ConfigError::unparsable("step count", text, "a step count (e.g. 2M, 500k, 1500000)");
    let (digits, factor) = match text.chars().last() {
        Some('M' | 'm') => (&text[..text.len() - 1], 1e6),
        Some('k' | 'K') => (&text[..text.len() - 1], 1e3),
        _ => (text, 1.0),
    };
    let value: f64 = digits.parse().map_err(|_| not_a_count())?;
    if !(value >= 0.0 && value.is_finite()) {
        return Err(not_a_count());
    }
    let steps = (value * factor).round();
    if steps > MAX_STEPS as f64 {
        return Err(ConfigError::out_of_range(
            "step count",
            text,
            format!("must be at most {MAX_STEPS:e} (a thousand years of training here)"),
        ));
    }
    Ok(steps as u64)
}

/// What the episodes that finished in one iteration at the current level did (means over them).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LevelFigures {
    pub episode_return: f64,
    /// Share of the episodes with no body within margin plus clearance. Checkpoints of formats
    /// up to 4, trained and read without a clearance, call it the collision-free rate.
    #[serde(alias = "collision_free_rate")]
    pub clearance_kept_rate: f64,
    /// Second-half E/G.
    pub formation_error: f64,
    /// Mean progress toward the destination as a share of the top speed. Checkpoints saved
    /// before the gate had it (2026-12-24) read it as met.
    #[serde(default = "full_progress")]
    pub progress_share: f64,
}

/// The progress share of figures recorded before it was (a gate they passed then).
fn full_progress() -> f64 {
    1.0
}

/// A level change, for the log and the metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    pub from: usize,
    pub to: usize,
    pub env_steps: u64,
    pub iteration: u64,
}

/// The controller's state (all of it is checkpointed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Curriculum {
    pub plan: CurriculumPlan,
    pub level: usize,
    /// Env steps spent at the current level (fixed plan: in the current stage).
    pub steps_at_level: u64,
    /// Env steps at each level so far (index = level).
    pub steps_per_level: Vec<u64>,
    /// The figures of the last 2·window iterations at this level (adaptive plan).
    #[serde(default)]
    recent: VecDeque<LevelFigures>,
    pub transitions: Vec<Transition>,
    /// Position in a fixed schedule.
    stage: usize,
}

impl Curriculum {
    /// Starts at `level` (the adaptive plan) or at the schedule's first level.
    pub fn new(plan: CurriculumPlan, level: usize) -> Self {
        let level = match &plan {
            CurriculumPlan::Fixed(s) => s[0].0,
            CurriculumPlan::Adaptive(_) => level,
        };
        Curriculum {
            plan,
            level,
            steps_at_level: 0,
            steps_per_level: vec![0; MAX_LEVEL + 1],
            recent: VecDeque::new(),
            transitions: Vec::new(),
            stage: 0,
        }
    }

    /// Records an iteration of `env_steps` steps whose finished episodes at the current level
    /// did `figures` (None: none finished), and returns the transition if the level changes.
    /// `total_steps` and `iteration` are the counters after it.
    pub fn observe(
        &mut self,
        env_steps: u64,
        figures: Option<LevelFigures>,
        total_steps: u64,
        iteration: u64,
    ) -> Option<Transition> {
        self.steps_at_level += env_steps;
        self.steps_per_level[self.level] += env_steps;
        let next = match &self.plan {
            CurriculumPlan::Fixed(schedule) => {
                let (_, budget) = schedule[self.stage];
                if self.steps_at_level >= budget && self.stage + 1 < schedule.len() {
                    self.stage += 1;
                    // A stage's budget counts from its own start, even at an unchanged level.
                    self.steps_at_level = 0;
                    Some(schedule[self.stage].0)
                } else {
                    None
                }
            }
            CurriculumPlan::Adaptive(rule) => {
                if let Some(f) = figures {
                    self.recent.push_back(f);
                    while self.recent.len() > 2 * rule.window {
                        self.recent.pop_front();
                    }
                }
                (self.level < rule.max_level
                    && self.steps_at_level >= rule.min_steps_per_level
                    && self.recent.len() == 2 * rule.window
                    && {
                        let w = rule.window as f64;
                        let mean = |skip: usize, f: fn(&LevelFigures) -> f64| {
                            self.recent
                                .iter()
                                .skip(skip)
                                .take(rule.window)
                                .map(f)
                                .sum::<f64>()
                                / w
                        };
                        let older = mean(0, |f| f.episode_return);
                        let newer = mean(rule.window, |f| f.episode_return);
                        let converged = (newer - older).abs() / older.abs().max(1.0) < rule.epsilon;
                        let performs = mean(rule.window, |f| f.clearance_kept_rate)
                            >= rule.min_collision_free_rate
                            && mean(rule.window, |f| f.formation_error) <= rule.max_formation_error
                            && mean(rule.window, |f| f.progress_share) >= rule.min_progress;
                        converged && performs
                    })
                .then_some(self.level + 1)
            }
        };
        let to = next.filter(|&to| to != self.level)?;
        let transition = Transition {
            from: self.level,
            to,
            env_steps: total_steps,
            iteration,
        };
        self.level = to;
        self.steps_at_level = 0;
        self.recent.clear();
        self.transitions.push(transition.clone());
        Some(transition)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules_parse_with_suffixes_and_bad_ones_are_named() {
        assert_eq!(
            CurriculumPlan::parse("0:2M,1:500k,3:1500").unwrap(),
            CurriculumPlan::Fixed(vec![(0, 2_000_000), (1, 500_000), (3, 1500)])
        );
        assert!(
            CurriculumPlan::parse("0-2M")
                .unwrap_err()
                .to_string()
                .contains("`0-2M`")
        );
        assert!(
            CurriculumPlan::parse("7:1M")
                .unwrap_err()
                .to_string()
                .contains("level = 7")
        );
        assert!(
            parse_steps("1e23")
                .unwrap_err()
                .to_string()
                .contains("at most")
        );
        assert_eq!(parse_steps("2M").unwrap(), 2_000_000);
        assert!(
            CurriculumPlan::parse("1:lots")
                .unwrap_err()
                .to_string()
                .contains("`lots`")
        );
    }

    #[test]
    fn a_plan_beyond_the_scenarios_levels_is_refused_by_name() {
        let fixed = CurriculumPlan::Fixed(vec![(0, 10), (4, 10)]);
        assert!(fixed.validate(5).is_ok());
        let err = fixed.validate(3).unwrap_err().to_string();
        assert!(err.contains("level = 4") && err.contains("0–2"), "{err}");
        let err = CurriculumPlan::default()
            .validate(2)
            .unwrap_err()
            .to_string();
        assert!(err.contains("max_level = 4"), "{err}");
        let beyond_the_top_speed = CurriculumPlan::Adaptive(EscalationRule {
            min_progress: 1.2,
            ..EscalationRule::default()
        });
        let err = beyond_the_top_speed.validate(5).unwrap_err().to_string();
        assert!(
            err.contains("min_progress = 1.2") && err.contains("share"),
            "{err}"
        );
        let err = CurriculumPlan::Fixed(Vec::new()).validate(5).unwrap_err();
        assert_eq!(
            err,
            ConfigError::out_of_range(
                "curriculum.fixed",
                "[]",
                "the schedule needs at least one (level, steps) pair"
            )
        );
    }

    #[test]
    fn a_stage_at_an_unchanged_level_gets_its_own_budget() {
        let mut sut = Curriculum::new(CurriculumPlan::parse("1:100,1:100,2:1").unwrap(), 0);
        assert_eq!(
            sut.observe(100, None, 100, 1),
            None,
            "same level: no transition"
        );
        assert_eq!(
            sut.observe(50, None, 150, 2),
            None,
            "the second stage has 100 steps"
        );
        assert_eq!(sut.observe(50, None, 200, 3).map(|t| t.to), Some(2));
    }

    #[test]
    fn a_fixed_schedule_moves_on_when_a_stage_is_spent_and_keeps_its_last_level() {
        let mut sut = Curriculum::new(CurriculumPlan::parse("0:100,2:50").unwrap(), 0);
        assert_eq!(sut.observe(60, None, 60, 1), None);
        let t = sut.observe(60, None, 120, 2).unwrap();
        assert_eq!((t.from, t.to, t.env_steps), (0, 2, 120));
        assert_eq!(sut.observe(1000, None, 1120, 3), None);
        assert_eq!(sut.level, 2);
        assert_eq!(sut.steps_per_level, vec![120, 0, 1000, 0, 0]);
    }

    fn figures(
        episode_return: f64,
        clearance_kept_rate: f64,
        formation_error: f64,
    ) -> LevelFigures {
        LevelFigures {
            episode_return,
            clearance_kept_rate,
            formation_error,
            progress_share: 0.8,
        }
    }

    fn rule(max_level: usize) -> EscalationRule {
        EscalationRule {
            epsilon: 0.05,
            window: 3,
            min_steps_per_level: 1000,
            max_level,
            ..EscalationRule::default()
        }
    }

    #[test]
    fn the_adaptive_rule_waits_for_a_plateau_and_the_minimum_steps() {
        let mut sut = Curriculum::new(CurriculumPlan::Adaptive(rule(1)), 0);
        // Improving returns: no escalation even after the minimum steps.
        for (k, r) in [-100.0, -80.0, -60.0, -40.0, -30.0, -20.0]
            .iter()
            .enumerate()
        {
            assert_eq!(
                sut.observe(
                    500,
                    Some(figures(*r, 1.0, 0.01)),
                    500 * (k as u64 + 1),
                    k as u64
                ),
                None
            );
        }
        // A plateau: 3 + 3 iterations within 5 %.
        let mut escalated = None;
        for k in 0..6 {
            escalated = escalated.or(sut.observe(500, Some(figures(-10.0, 1.0, 0.01)), 0, 6 + k));
        }
        assert_eq!(escalated.map(|t| (t.from, t.to)), Some((0, 1)));
        // At max_level it stays.
        for k in 0..20 {
            assert_eq!(
                sut.observe(500, Some(figures(-10.0, 1.0, 0.01)), 0, 20 + k),
                None
            );
        }
    }

    #[test]
    fn a_falling_return_has_not_converged() {
        let mut sut = Curriculum::new(CurriculumPlan::Adaptive(rule(1)), 0);
        // From −10 to −20: a relative change of −1, below ε under the old signed rule.
        for (k, r) in [-10.0, -10.0, -10.0, -20.0, -20.0, -20.0]
            .iter()
            .enumerate()
        {
            assert_eq!(
                sut.observe(
                    500,
                    Some(figures(*r, 1.0, 0.01)),
                    500 * (k as u64 + 1),
                    k as u64
                ),
                None,
                "iteration {k}"
            );
        }
    }

    #[test]
    fn figures_saved_before_the_clearance_and_the_progress_read_as_kept_and_met() {
        let saved = r#"{"episode_return":-3.0,"collision_free_rate":0.75,"formation_error":0.01}"#;
        let read: LevelFigures = serde_json::from_str(saved).unwrap();
        let met = LevelFigures {
            progress_share: 1.0,
            ..figures(-3.0, 0.75, 0.01)
        };
        assert_eq!(read, met);
    }

    #[test]
    fn a_flat_return_waits_for_the_team_to_keep_its_clearance_and_formation_and_to_drive() {
        let mut sut = Curriculum::new(CurriculumPlan::Adaptive(rule(2)), 0);
        let mut k = 0u64;
        let mut feed = |sut: &mut Curriculum, f: LevelFigures, n: usize| {
            (0..n)
                .filter_map(|_| {
                    k += 1;
                    sut.observe(500, Some(f), 500 * k, k)
                })
                .last()
        };
        assert_eq!(
            feed(&mut sut, figures(-10.0, 0.5, 0.01), 12),
            None,
            "colliding"
        );
        assert_eq!(
            feed(&mut sut, figures(-10.0, 1.0, 0.2), 12),
            None,
            "out of formation"
        );
        let standing = LevelFigures {
            progress_share: 0.05,
            ..figures(-10.0, 1.0, 0.01)
        };
        assert_eq!(feed(&mut sut, standing, 12), None, "formed, standing still");
        assert_eq!(
            feed(&mut sut, figures(-10.0, 0.95, 0.04), 3).map(|t| t.to),
            Some(1),
            "every gate met over the last window"
        );
    }
}
