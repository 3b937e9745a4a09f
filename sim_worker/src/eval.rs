//! Paired evaluation: every method drives the same seeded episodes; per-step
//! signals (every 0.5 s control step) and per-episode metrics are recorded, and
//! the paper's Table I rows are computed from them.

pub use crate::controller::{Controller, PlannerController};
use crate::map::Map;
use crate::robot::Twist;
use crate::scenario::EpisodeSpec;
use crate::scenario::ScenarioError;
use crate::world::{
    Contact, ContactKind, Driver, MetricsConfig, Outcome, RewardConfig, SimError, StepResult,
    World, WorldConfig,
};
pub use artifacts::{EVAL_MANIFEST, EvalManifest, EvalMethod};
use planners::{LocalPlanner, PlannerKind};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stats::{Summary, summarize95, welch_t_test};
use std::sync::Arc;

/// One control step's signals.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepSignal {
    pub method: String,
    pub episode: usize,
    pub seed: u64,
    pub step: usize,
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub theta: f64,
    pub v: f64,
    pub w: f64,
    pub cmd_v: f64,
    pub cmd_w: f64,
    pub expert_v: f64,
    pub expert_w: f64,
    /// Distance from the LiDAR to the nearest obstacle (the paper's
    /// min_range), as a perfect scanner reads it
    /// ([`crate::world::StepResult::true_min_range`]).
    pub min_range: f64,
    /// min_range minus the footprint radius.
    pub clearance: f64,
    pub reward: f64,
    pub stuck: bool,
    pub collision: bool,
    /// The command as the driver gave it, when the safety layer changed it
    /// (`cmd_v`, `cmd_w` are then the layer's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub requested_v: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub requested_w: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub method: String,
    pub episode: usize,
    pub seed: u64,
    pub name: String,
    pub outcome: Outcome,
    pub steps: usize,
    /// % of steps closer to an obstacle than the metrics' threshold (the
    /// paper: min_range < 0.5 m).
    pub proximity_pct: f64,
    /// Steps where R_s's condition held, and their share.
    pub stuck_steps: usize,
    pub stuck_pct: f64,
    /// The clearance-based variants (clearance < 0.5 m; signed progress and
    /// clearance < 0.15 m), when the metrics report them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proximity_clearance_pct: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stuck_clearance_pct: Option<f64>,
    /// RMSE between the command and the reference planner's command.
    pub rmse: f64,
    /// Steps in which a contact with anything began after a step without one.
    pub collisions: usize,
    /// Global replans (blocked path or deviation).
    pub replans: usize,
    pub episode_return: f64,
    pub path_length: f64,
    /// Contacts by what was touched, one per object and contact
    /// ([`crate::world::Contact`]), and those the robot was at fault for
    /// (absent in records written before contacts were told apart).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contacts_walker: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contacts_wheelchair: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contacts_static: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub at_fault_contacts: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub at_fault_people: Option<usize>,
    /// With the safety layer on: the commands it checked (one per
    /// controller tick), those it replaced by a safe one, those it replaced
    /// by braking, and the control steps in which it changed any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_commands: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_shielded: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_brakes: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_steps: Option<usize>,
}

/// An episode's contacts counted by kind and fault.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ContactCounts {
    pub walker: usize,
    pub wheelchair: usize,
    #[serde(rename = "static")]
    pub static_scene: usize,
    /// The robot's velocity had a positive component towards the contact point.
    pub at_fault: usize,
    /// At fault, with a person (on foot or in a wheelchair).
    pub at_fault_people: usize,
}

impl ContactCounts {
    pub fn add(&mut self, c: &Contact) {
        match c.kind {
            ContactKind::Walker => self.walker += 1,
            ContactKind::Wheelchair => self.wheelchair += 1,
            ContactKind::Static => self.static_scene += 1,
        }
        self.at_fault += c.at_fault as usize;
        self.at_fault_people += (c.at_fault && c.kind.is_person()) as usize;
    }

    pub fn people(&self) -> usize {
        self.walker + self.wheelchair
    }

    pub fn total(&self) -> usize {
        self.people() + self.static_scene
    }

    fn merge(&mut self, o: &ContactCounts) {
        self.walker += o.walker;
        self.wheelchair += o.wheelchair;
        self.static_scene += o.static_scene;
        self.at_fault += o.at_fault;
        self.at_fault_people += o.at_fault_people;
    }
}

impl EpisodeMetrics {
    /// A reached episode of `steps` steps with every other figure zero and
    /// every optional one absent: the tests' starting point.
    #[cfg(test)]
    pub(crate) fn blank(method: &str, episode: usize, steps: usize) -> EpisodeMetrics {
        EpisodeMetrics {
            method: method.into(),
            episode,
            seed: 0,
            name: String::new(),
            outcome: Outcome::ReachedGoal,
            steps,
            proximity_pct: 0.0,
            stuck_steps: 0,
            stuck_pct: 0.0,
            proximity_clearance_pct: None,
            stuck_clearance_pct: None,
            rmse: 0.0,
            collisions: 0,
            replans: 0,
            episode_return: 0.0,
            path_length: 0.0,
            contacts_walker: None,
            contacts_wheelchair: None,
            contacts_static: None,
            at_fault_contacts: None,
            at_fault_people: None,
            shield_commands: None,
            shield_shielded: None,
            shield_brakes: None,
            shield_steps: None,
        }
    }

    /// The episode's contacts by kind and fault, if its record has them.
    pub fn contacts(&self) -> Option<ContactCounts> {
        Some(ContactCounts {
            walker: self.contacts_walker?,
            wheelchair: self.contacts_wheelchair?,
            static_scene: self.contacts_static?,
            at_fault: self.at_fault_contacts?,
            at_fault_people: self.at_fault_people?,
        })
    }

    /// Records `c` as the episode's contacts.
    pub fn set_contacts(&mut self, c: Option<ContactCounts>) {
        self.contacts_walker = c.map(|c| c.walker);
        self.contacts_wheelchair = c.map(|c| c.wheelchair);
        self.contacts_static = c.map(|c| c.static_scene);
        self.at_fault_contacts = c.map(|c| c.at_fault);
        self.at_fault_people = c.map(|c| c.at_fault_people);
    }
}

/// One contact of an evaluation (`contacts.jsonl`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ContactRecord {
    pub method: String,
    pub episode: usize,
    pub seed: u64,
    pub step: usize,
    pub t: f64,
    pub kind: ContactKind,
    pub robot_speed: f64,
    pub robot_towards: f64,
    pub closing_speed: f64,
    pub at_fault: bool,
    pub x: f64,
    pub y: f64,
}

/// The paper's per-episode metrics, step by step: what
/// [`run_episode`] counts, kept apart so that a hand-made episode can be
/// measured.
#[derive(Debug, Clone, Default)]
pub struct EpisodeTally {
    pub steps: usize,
    pub close: usize,
    pub stuck: usize,
    pub close_clearance: usize,
    pub stuck_clearance: usize,
    pub episode_return: f64,
    cmds: Vec<[f64; 2]>,
    experts: Vec<[f64; 2]>,
}

impl EpisodeTally {
    /// One control step's counts (training's collector keeps these alone).
    pub fn count(&mut self, m: &MetricsConfig, r: &StepResult) {
        // The extra column's stuck is tether-v1's R_s condition.
        const V1: RewardConfig = RewardConfig::tether_v1();
        self.steps += 1;
        self.close += (m.proximity_distance(r) < m.proximity_threshold) as usize;
        self.stuck += r.true_stuck as usize;
        self.close_clearance += (r.true_clearance() < m.proximity_threshold) as usize;
        self.stuck_clearance += V1.stuck(
            r.progress,
            V1.distance.of(r.true_min_range, r.true_clearance()),
        ) as usize;
        self.episode_return += r.reward;
    }

    /// One control step: its result, the executed command, the expert's.
    pub fn add(&mut self, m: &MetricsConfig, r: &StepResult, cmd: Twist, expert: Twist) {
        self.count(m, r);
        self.cmds.push(cmd.as_array());
        self.experts.push(expert.as_array());
    }

    /// The episode's shares of steps and its RMSE against the expert.
    pub fn shares(&self) -> EpisodeShares {
        let n = self.steps.max(1) as f64;
        EpisodeShares {
            proximity_pct: 100.0 * self.close as f64 / n,
            stuck_pct: 100.0 * self.stuck as f64 / n,
            proximity_clearance_pct: 100.0 * self.close_clearance as f64 / n,
            stuck_clearance_pct: 100.0 * self.stuck_clearance as f64 / n,
            rmse: stats::rmse(&self.cmds, &self.experts).unwrap_or(0.0),
        }
    }
}

/// What an [`EpisodeTally`] comes to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeShares {
    /// % of steps with the metrics' distance below their threshold.
    pub proximity_pct: f64,
    /// % of steps where R_s's condition held.
    pub stuck_pct: f64,
    /// % of steps with clearance below the threshold.
    pub proximity_clearance_pct: f64,
    /// % of steps with tether-v1's stuck condition.
    pub stuck_clearance_pct: f64,
    /// Between the executed and the expert's commands, over (v, w).
    pub rmse: f64,
}

/// What an episode leaves beside its metrics: every step's signals and
/// every contact.
#[derive(Debug, Default)]
pub struct EpisodeLog {
    pub signals: Vec<StepSignal>,
    pub contacts: Vec<ContactRecord>,
}

/// Run one episode; `log` receives every step and contact, `trace` (if any)
/// every state.
#[allow(clippy::too_many_arguments)]
pub fn run_episode(
    world: &mut World,
    spec: &EpisodeSpec,
    episode: usize,
    controller: &mut dyn Controller,
    reference: &mut dyn LocalPlanner,
    reference_kind: PlannerKind,
    log: &mut EpisodeLog,
    mut trace: Option<&mut crate::render::Trace>,
) -> Result<EpisodeMetrics, SimError> {
    let mut obs = world.reset(spec)?;
    if let Some(t) = trace.as_deref_mut() {
        t.capture(world);
    }
    controller.reset();
    reference.reset();
    let method = controller.name();
    let same = controller.planner_kind() == Some(reference_kind);
    let metrics = world.cfg.metrics.clone();
    let mut tally = EpisodeTally::default();
    let mut counts = ContactCounts::default();
    let mut shield = crate::world::ShieldCounts::default();
    let mut shield_steps = 0;
    let mut path_len = 0.0;
    loop {
        let expert = if same {
            None
        } else {
            Some(world.expert(reference))
        };
        let before = world.robot.pose.pos();
        let r = match controller.local_planner() {
            // A planner drives as move_base runs it.
            Some(planner) => world.step_with(Driver::Planner(planner))?,
            None => {
                let cmd = controller.act(world, &obs, expert.map_or(Twist::ZERO, |e| e.cmd));
                // The expert move_base supervises: the reference planner.
                let valid = expert.is_none_or(|e| e.ok);
                world.step_beside(cmd, expert.map(|e| e.cmd), valid)?
            }
        };
        let cmd = r.command;
        let expert = expert.map_or(cmd, |e| e.cmd);
        obs = world.observation();
        if let Some(t) = trace.as_deref_mut() {
            t.capture(world);
        }
        let pose = world.robot.pose;
        path_len += (pose.pos() - before).length();
        tally.add(&metrics, &r, cmd, expert);
        shield.add(&r.shield);
        shield_steps += (r.shield.changed() > 0) as usize;
        let changed = r.requested != r.command;
        for c in &r.contacts {
            counts.add(c);
            log.contacts.push(ContactRecord {
                method: method.clone(),
                episode,
                seed: spec.seed,
                step: world.steps,
                t: world.time(),
                kind: c.kind,
                robot_speed: c.robot_speed,
                robot_towards: c.robot_towards,
                closing_speed: c.closing_speed,
                at_fault: c.at_fault,
                x: c.x,
                y: c.y,
            });
        }
        log.signals.push(StepSignal {
            method: method.clone(),
            episode,
            seed: spec.seed,
            step: world.steps,
            t: world.time(),
            x: pose.x,
            y: pose.y,
            theta: pose.theta,
            v: world.robot.vel.v,
            w: world.robot.vel.w,
            cmd_v: cmd.v,
            cmd_w: cmd.w,
            expert_v: expert.v,
            expert_w: expert.w,
            min_range: r.true_min_range,
            clearance: r.true_clearance(),
            reward: r.reward,
            stuck: r.true_stuck,
            collision: r.collision,
            requested_v: changed.then_some(r.requested.v),
            requested_w: changed.then_some(r.requested.w),
        });
        if r.outcome != Outcome::Running {
            break;
        }
    }
    let shares = tally.shares();
    let mut m = EpisodeMetrics {
        method,
        episode,
        seed: spec.seed,
        name: spec.name.clone(),
        outcome: world.outcome,
        steps: tally.steps,
        proximity_pct: shares.proximity_pct,
        stuck_steps: tally.stuck,
        stuck_pct: shares.stuck_pct,
        proximity_clearance_pct: metrics
            .extra_columns
            .then_some(shares.proximity_clearance_pct),
        stuck_clearance_pct: metrics.extra_columns.then_some(shares.stuck_clearance_pct),
        rmse: shares.rmse,
        collisions: world.collisions,
        replans: world.replans,
        episode_return: tally.episode_return,
        path_length: path_len,
        contacts_walker: None,
        contacts_wheelchair: None,
        contacts_static: None,
        at_fault_contacts: None,
        at_fault_people: None,
        shield_commands: None,
        shield_shielded: None,
        shield_brakes: None,
        shield_steps: None,
    };
    m.set_contacts(Some(counts));
    if world.shielded() {
        m.shield_commands = Some(shield.commands);
        m.shield_shielded = Some(shield.shielded);
        m.shield_brakes = Some(shield.brakes);
        m.shield_steps = Some(shield_steps);
    }
    Ok(m)
}

/// The episodes of an evaluation: random seeded episodes or one named scenario.
#[derive(Debug, Clone)]
pub enum EpisodeSource {
    Random { pedestrians: usize },
    Scenario(String),
}

#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub episodes: usize,
    pub seed: u64,
    pub source: EpisodeSource,
    pub reference: PlannerKind,
    pub world: WorldConfig,
    pub keep_signals: bool,
    /// The safety layer between every method and the base (None: off).
    pub shield: Option<certificate::ShieldConfig>,
}

/// Episode `i` of an evaluation uses seed `seed + i` for every method (paired).
pub fn episode_spec(map: &Map, cfg: &EvalConfig, i: usize) -> Result<EpisodeSpec, ScenarioError> {
    let seed = cfg.seed.wrapping_add(i as u64);
    match &cfg.source {
        EpisodeSource::Random { pedestrians } => {
            EpisodeSpec::random(map, seed, *pedestrians, cfg.world.robot.radius)
        }
        EpisodeSource::Scenario(name) => EpisodeSpec::scenario(map, name, seed),
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("episode {episode}: {source}")]
    Spec {
        episode: usize,
        #[source]
        source: ScenarioError,
    },
    #[error("episode {episode} (seed {seed}): {source}")]
    Sim {
        episode: usize,
        seed: u64,
        #[source]
        source: SimError,
    },
    #[error("{method}: {source}")]
    Method {
        method: String,
        #[source]
        source: Box<EvalError>,
    },
    #[error("the baseline {0} is not among the evaluated planners")]
    NoBaseline(PlannerKind),
}

pub struct MethodRun {
    pub method: String,
    pub episodes: Vec<EpisodeMetrics>,
    pub signals: Vec<StepSignal>,
    pub contacts: Vec<ContactRecord>,
}

/// Run `episodes` paired episodes for one method, in parallel over episodes
/// (results are in episode order and do not depend on the thread count).
pub fn evaluate(
    map: &Arc<Map>,
    cfg: &EvalConfig,
    make_controller: &(dyn Fn() -> Box<dyn Controller> + Sync),
    progress: &(dyn Fn() + Sync),
) -> Result<MethodRun, EvalError> {
    type Episode = (EpisodeMetrics, Vec<StepSignal>, Vec<ContactRecord>);
    let results: Vec<Result<Episode, EvalError>> = (0..cfg.episodes)
        .into_par_iter()
        .map(|i| {
            let spec = episode_spec(map, cfg, i)
                .map_err(|source| EvalError::Spec { episode: i, source })?;
            let sim = |source| EvalError::Sim {
                episode: i,
                seed: spec.seed,
                source,
            };
            let mut world = World::new(map.clone(), cfg.world.clone()).map_err(sim)?;
            world.set_shield(cfg.shield).map_err(sim)?;
            let mut controller = make_controller();
            let mut reference = cfg.reference.build_with(&cfg.world.planners);
            let mut log = EpisodeLog::default();
            let m = run_episode(
                &mut world,
                &spec,
                i,
                controller.as_mut(),
                reference.as_mut(),
                cfg.reference,
                &mut log,
                None,
            )
            .map_err(sim)?;
            progress();
            Ok((
                m,
                if cfg.keep_signals {
                    log.signals
                } else {
                    Vec::new()
                },
                log.contacts,
            ))
        })
        .collect();
    let mut episodes = Vec::new();
    let mut signals = Vec::new();
    let mut contacts = Vec::new();
    let mut method = String::new();
    for r in results {
        let (m, s, c) = r?;
        method = m.method.clone();
        episodes.push(m);
        signals.extend(s);
        contacts.extend(c);
    }
    Ok(MethodRun {
        method,
        episodes,
        signals,
        contacts,
    })
}

/// One row of Table I.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MethodSummary {
    pub method: String,
    pub episodes: usize,
    pub reached: usize,
    pub aborted: usize,
    pub timeouts: usize,
    /// Steps over the episodes that reached the goal.
    pub steps: Option<Summary>,
    pub proximity_pct: Option<Summary>,
    /// Stuck steps as a % of all steps (pooled), as the paper reports it.
    pub stuck_pct: f64,
    pub rmse: Option<Summary>,
    pub collisions: usize,
    /// Against the baseline method: delta % of the means and Welch p-values.
    pub steps_delta_pct: Option<f64>,
    pub steps_p: Option<f64>,
    pub proximity_delta_pct: Option<f64>,
    pub proximity_p: Option<f64>,
    /// The clearance-based variants and the aborts by kind, when the
    /// episodes carry them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proximity_clearance_pct: Option<Summary>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stuck_clearance_pct: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aborts: Option<AbortCounts>,
    /// Contacts by kind and fault, when every episode's record has them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contacts: Option<ContactSummary>,
    /// What the safety layer did, when it was on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield: Option<ShieldSummary>,
}

/// What the safety layer did over a method's episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ShieldSummary {
    /// Commands it checked (one per controller tick).
    pub commands: usize,
    /// Replaced by the nearest safe command.
    pub shielded: usize,
    /// Replaced by maximal braking.
    pub brakes: usize,
    /// % of the commands it changed.
    pub changed_pct: f64,
    /// % of the control steps in which it changed any.
    pub steps_pct: f64,
}

impl ShieldSummary {
    /// Over episodes that all ran with the safety layer (None otherwise).
    pub fn of<'a>(run: impl IntoIterator<Item = &'a EpisodeMetrics>) -> Option<ShieldSummary> {
        let (mut commands, mut shielded, mut brakes, mut steps, mut all_steps) = (0, 0, 0, 0, 0);
        let mut any = false;
        for e in run {
            any = true;
            commands += e.shield_commands?;
            shielded += e.shield_shielded?;
            brakes += e.shield_brakes?;
            steps += e.shield_steps?;
            all_steps += e.steps;
        }
        if !any {
            return None;
        }
        let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
        Some(ShieldSummary {
            commands,
            shielded,
            brakes,
            changed_pct: pct(shielded + brakes, commands),
            steps_pct: pct(steps, all_steps),
        })
    }
}

/// A method's contacts over its episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ContactSummary {
    #[serde(flatten)]
    pub counts: ContactCounts,
    /// With people (on foot or in a wheelchair).
    pub people: usize,
    /// Episodes with at least one contact the robot was at fault for.
    pub episodes_at_fault: usize,
    /// Distance driven over all episodes (km).
    pub km: f64,
    /// Contacts of any kind per km driven (None when nothing was driven).
    pub per_km: Option<f64>,
    pub at_fault_per_km: Option<f64>,
}

impl ContactSummary {
    /// Over episodes whose records all have contacts (None otherwise).
    pub fn of(run: &[EpisodeMetrics]) -> Option<ContactSummary> {
        if run.is_empty() {
            return None;
        }
        let mut counts = ContactCounts::default();
        let mut episodes_at_fault = 0;
        for e in run {
            let c = e.contacts()?;
            counts.merge(&c);
            episodes_at_fault += (c.at_fault > 0) as usize;
        }
        let km = run.iter().map(|e| e.path_length).sum::<f64>() / 1000.0;
        let per = |n: usize| (km > 0.0).then(|| n as f64 / km);
        Some(ContactSummary {
            people: counts.people(),
            episodes_at_fault,
            km,
            per_km: per(counts.total()),
            at_fault_per_km: per(counts.at_fault),
            counts,
        })
    }
}

/// Aborted episodes by what ended them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AbortCounts {
    /// No global plan, even after the recovery behaviours.
    pub no_plan: usize,
    /// No valid command from the local planner, even after them.
    pub no_control: usize,
    pub severe_collision: usize,
    /// The displacement rule.
    pub trapped: usize,
}

pub fn summarize_method(
    run: &[EpisodeMetrics],
    baseline: Option<&[EpisodeMetrics]>,
) -> MethodSummary {
    let reached_steps = |eps: &[EpisodeMetrics]| -> Vec<f64> {
        eps.iter()
            .filter(|e| e.outcome == Outcome::ReachedGoal)
            .map(|e| e.steps as f64)
            .collect()
    };
    let prox =
        |eps: &[EpisodeMetrics]| -> Vec<f64> { eps.iter().map(|e| e.proximity_pct).collect() };
    let steps_v = reached_steps(run);
    let prox_v = prox(run);
    let rmse_v: Vec<f64> = run.iter().map(|e| e.rmse).collect();
    let total_steps: usize = run.iter().map(|e| e.steps).sum();
    let stuck: usize = run.iter().map(|e| e.stuck_steps).sum();
    // Delta % of the means and Welch p-value against the baseline's sample.
    let versus = |ours: &[f64], theirs: &[f64]| -> (Option<f64>, Option<f64>) {
        match (
            welch_t_test(ours, theirs),
            summarize95(ours),
            summarize95(theirs),
        ) {
            (Ok(t), Ok(x), Ok(y)) => (Some(stats::delta_percent(x.mean, y.mean)), Some(t.p)),
            _ => (None, None),
        }
    };
    let ((sd, sp), (pd, pp)) = match baseline {
        Some(b) => (
            versus(&steps_v, &reached_steps(b)),
            versus(&prox_v, &prox(b)),
        ),
        None => ((None, None), (None, None)),
    };
    let extra = !run.is_empty()
        && run
            .iter()
            .all(|e| e.proximity_clearance_pct.is_some() && e.stuck_clearance_pct.is_some());
    let weighted_stuck = |f: &dyn Fn(&EpisodeMetrics) -> f64| {
        let total: f64 = run.iter().map(|e| f(e) * e.steps as f64 / 100.0).sum();
        100.0 * total / total_steps.max(1) as f64
    };
    let count = |o: Outcome| run.iter().filter(|e| e.outcome == o).count();
    MethodSummary {
        contacts: ContactSummary::of(run),
        shield: ShieldSummary::of(run),
        proximity_clearance_pct: extra
            .then(|| {
                summarize95(
                    &run.iter()
                        .map(|e| e.proximity_clearance_pct.unwrap_or(0.0))
                        .collect::<Vec<_>>(),
                )
                .ok()
            })
            .flatten(),
        stuck_clearance_pct: extra
            .then(|| weighted_stuck(&|e| e.stuck_clearance_pct.unwrap_or(0.0))),
        aborts: extra.then(|| AbortCounts {
            no_plan: count(Outcome::AbortedNoPlan),
            no_control: count(Outcome::AbortedNoControl),
            severe_collision: count(Outcome::AbortedCollision),
            trapped: count(Outcome::AbortedTrapped),
        }),
        method: run.first().map(|e| e.method.clone()).unwrap_or_default(),
        episodes: run.len(),
        reached: run
            .iter()
            .filter(|e| e.outcome == Outcome::ReachedGoal)
            .count(),
        aborted: run.iter().filter(|e| e.outcome.is_aborted()).count(),
        timeouts: run.iter().filter(|e| e.outcome == Outcome::Timeout).count(),
        steps: summarize95(&steps_v).ok(),
        proximity_pct: summarize95(&prox_v).ok(),
        stuck_pct: if total_steps > 0 {
            100.0 * stuck as f64 / total_steps as f64
        } else {
            0.0
        },
        rmse: summarize95(&rmse_v).ok(),
        collisions: run.iter().map(|e| e.collisions).sum(),
        steps_delta_pct: sd,
        steps_p: sp,
        proximity_delta_pct: pd,
        proximity_p: pp,
    }
}

fn fmt_ci(s: &Option<Summary>, prec: usize) -> String {
    match s {
        Some(s) if s.n > 1 => format!(
            "{:.p$} ({:.p$}, {:.p$})",
            s.mean,
            s.ci_low,
            s.ci_high,
            p = prec
        ),
        Some(s) => format!("{:.p$} (n=1)", s.mean, p = prec),
        None => "—".into(),
    }
}

fn fmt_delta(d: Option<f64>, p: Option<f64>) -> String {
    match (d, p) {
        (Some(d), Some(p)) if p < 0.01 => format!("{d:+.0}% (p<0.01)"),
        (Some(d), Some(p)) => format!("{d:+.0}% (p={p:.2})"),
        _ => "—".into(),
    }
}

/// The paper's Table I layout as text.
pub fn format_table(rows: &[MethodSummary], reference: PlannerKind) -> String {
    let mut out = String::new();
    out.push_str(&format!(
        "{:<10} {:>24} {:>16} {:>22} {:>16} {:>8} {:>8} {:>8} {:>8} {:>22} {:>8} {:>8} {:>9} {:>10}\n",
        "Method",
        "Steps mean (95% CI)",
        "Δ (p)",
        "Proximity % (95% CI)",
        "Δ (p)",
        "Stuck %",
        "Aborted",
        "Timeout",
        "Reached",
        format!("RMSE vs {reference} (CI)"),
        "Contacts",
        "People",
        "At fault",
        "Per km",
    ));
    for r in rows {
        let c = r.contacts.as_ref();
        let dash = || "—".to_string();
        out.push_str(&format!(
            "{:<10} {:>24} {:>16} {:>22} {:>16} {:>8.2} {:>8} {:>8} {:>8} {:>22} {:>8} {:>8} {:>9} {:>10}\n",
            r.method,
            fmt_ci(&r.steps, 2),
            fmt_delta(r.steps_delta_pct, r.steps_p),
            fmt_ci(&r.proximity_pct, 2),
            fmt_delta(r.proximity_delta_pct, r.proximity_p),
            r.stuck_pct,
            r.aborted,
            r.timeouts,
            format!("{}/{}", r.reached, r.episodes),
            fmt_ci(&r.rmse, 2),
            c.map_or_else(dash, |c| c.counts.total().to_string()),
            c.map_or_else(dash, |c| c.people.to_string()),
            c.map_or_else(dash, |c| c.counts.at_fault.to_string()),
            c.and_then(|c| c.per_km).map_or_else(dash, |k| format!("{k:.2}")),
        ));
    }
    out
}

/// Write rows as CSV (one column per field, in field order).
pub fn write_csv<T: Serialize>(path: &std::path::Path, rows: &[T]) -> Result<(), csv::Error> {
    let mut w = csv::Writer::from_path(path)?;
    for r in rows {
        w.serialize(r)?;
    }
    w.flush()?;
    Ok(())
}

/// Writes an evaluation directory: every method's episodes, then every
/// method's signals, then the manifest ([`artifacts::eval_dir`]).
pub fn write_eval_dir(
    dir: &std::path::Path,
    manifest: &EvalManifest,
    runs: &[MethodRun],
) -> Result<(), artifacts::FileError> {
    let eps: Vec<&EpisodeMetrics> = runs.iter().flat_map(|r| &r.episodes).collect();
    let sig: Vec<&StepSignal> = runs.iter().flat_map(|r| &r.signals).collect();
    let con: Vec<&ContactRecord> = runs.iter().flat_map(|r| &r.contacts).collect();
    artifacts::eval_dir::EvalDir::new(dir).write(manifest, &eps, &sig, &con)
}

/// One method of an evaluation: how its manifest entry names and drives it,
/// the planner it is (a planner can be the baseline), and its controllers
/// (one per episode, made on the episode's thread).
pub struct MethodSpec {
    pub method: EvalMethod,
    pub planner: Option<PlannerKind>,
    pub make: Box<dyn Fn() -> Box<dyn Controller> + Sync>,
}

impl MethodSpec {
    /// A classical planner with these parameters.
    pub fn planner(kind: PlannerKind, params: &planners::PlannerParams) -> MethodSpec {
        let params = params.clone();
        MethodSpec {
            method: EvalMethod {
                name: kind.name().to_string(),
                driver: "planner".into(),
                model: None,
                seed: None,
            },
            planner: Some(kind),
            make: Box::new(move || Box::new(PlannerController::with_params(kind, &params))),
        }
    }

    /// A learned policy run here through onnxruntime (`reference` is the
    /// evaluation's expert, the a_e a Residual model takes unless it was
    /// trained on another planner).
    pub fn onnx(
        name: &str,
        model: &std::path::Path,
        policy: crate::policy::OnnxPolicy,
        planners: &planners::PlannerParams,
        reference: PlannerKind,
    ) -> Result<MethodSpec, crate::policy::PolicyError> {
        // Every episode gets its own session; check once that one opens.
        crate::policy::PolicyController::new(&policy, planners, reference)?;
        let planners = planners.clone();
        Ok(MethodSpec {
            method: EvalMethod {
                name: name.to_string(),
                driver: "onnx".into(),
                model: Some(model.display().to_string()),
                seed: artifacts::training_seed_of(model),
            },
            planner: None,
            make: Box::new(move || {
                Box::new(
                    crate::policy::PolicyController::new(&policy, &planners, reference)
                        .expect("a session of this model opened before"),
                )
            }),
        })
    }
}

/// The safety layer an evaluation ran with, in words (its manifest's).
pub fn shield_description(s: &certificate::ShieldConfig) -> String {
    format!(
        "safety layer on: {} m beyond the footprint from {} m/s, less when slower (at least {} m), \
         model step {} s; a policy's command held for the control period, a planner's for one \
         controller tick, then braked",
        s.margin, s.margin_speed, s.floor, s.dt
    )
}

/// An evaluation's results: its manifest, every method's episodes and
/// signals, and Table I's rows (each against the baseline's episodes).
pub struct Evaluation {
    pub manifest: EvalManifest,
    /// The planner the similarity RMSE is measured against.
    pub reference: PlannerKind,
    pub runs: Vec<MethodRun>,
    pub rows: Vec<MethodSummary>,
}

/// What `--summary-json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalSummary {
    pub map: String,
    pub episodes: usize,
    pub seed: u64,
    pub baseline: String,
    pub reference: String,
    pub methods: Vec<MethodSummary>,
    /// What the metrics count (absent from summaries written before).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub definitions: Option<artifacts::MetricDefinitions>,
}

/// Runs every method on the same seeded episodes (the baseline first if it
/// is given later), then Table I's rows against `baseline`. `progress` hears
/// the method's name after each episode.
pub fn evaluate_methods(
    map: &Arc<Map>,
    cfg: &EvalConfig,
    baseline: PlannerKind,
    methods: Vec<MethodSpec>,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<Evaluation, EvalError> {
    if !methods.iter().any(|m| m.planner == Some(baseline)) {
        return Err(EvalError::NoBaseline(baseline));
    }
    let mut runs = Vec::with_capacity(methods.len());
    for m in &methods {
        let name = m.method.name.as_str();
        let run =
            evaluate(map, cfg, &*m.make, &|| progress(name)).map_err(|e| EvalError::Method {
                method: name.to_string(),
                source: Box::new(e),
            })?;
        runs.push(run);
    }
    let base = methods
        .iter()
        .position(|m| m.planner == Some(baseline))
        .expect("checked above");
    let rows = runs
        .iter()
        .enumerate()
        .map(|(i, r)| {
            summarize_method(
                &r.episodes,
                (i != base).then_some(runs[base].episodes.as_slice()),
            )
        })
        .collect();
    let manifest = EvalManifest {
        map: map.name.clone(),
        episodes: cfg.episodes,
        seed: cfg.seed,
        source: match &cfg.source {
            EpisodeSource::Random { .. } => "random".into(),
            EpisodeSource::Scenario(s) => s.clone(),
        },
        baseline: baseline.name().to_string(),
        reference: cfg.reference.name().to_string(),
        methods: methods.into_iter().map(|m| m.method).collect(),
        created_ms: artifacts::now_ms(),
        definitions: Some(cfg.world.metric_definitions()),
        shield: cfg
            .shield
            .map(|s| serde_json::to_value(s).expect("two numbers serialise")),
    };
    Ok(Evaluation {
        manifest,
        reference: cfg.reference,
        runs,
        rows,
    })
}

impl Evaluation {
    /// Table I as text.
    pub fn table(&self) -> String {
        format_table(&self.rows, self.reference)
    }

    pub fn summary(&self) -> EvalSummary {
        EvalSummary {
            map: self.manifest.map.clone(),
            episodes: self.manifest.episodes,
            seed: self.manifest.seed,
            baseline: self.manifest.baseline.clone(),
            reference: self.manifest.reference.clone(),
            methods: self.rows.clone(),
            definitions: self.manifest.definitions.clone(),
        }
    }

    /// Every method's episodes, then every method's signals.
    pub fn episodes(&self) -> Vec<&EpisodeMetrics> {
        self.runs.iter().flat_map(|r| &r.episodes).collect()
    }

    pub fn signals(&self) -> Vec<&StepSignal> {
        self.runs.iter().flat_map(|r| &r.signals).collect()
    }

    pub fn contacts(&self) -> Vec<&ContactRecord> {
        self.runs.iter().flat_map(|r| &r.contacts).collect()
    }

    /// The evaluation directory (episodes, signals, then the manifest).
    pub fn write_dir(&self, dir: &std::path::Path) -> Result<(), artifacts::FileError> {
        write_eval_dir(dir, &self.manifest, &self.runs)
    }
}
