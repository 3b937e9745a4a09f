//! The environment a Gymnasium `Env` wraps, free of Python: one world, its
//! expert and the episode's bookkeeping. What an episode is, how a step is
//! taken and what it reports are the simulator's own (`sim_worker`): the
//! Python side only translates.
//!
//! - `reset(seed)` draws the episode `sim_worker eval --seed S` draws for
//!   seed S (`EpisodeSpec::random` with the configuration's crowd), so a
//!   seeded rollout can be held against an evaluation episode for episode.
//! - `step(action)` holds the action for one control period beside the
//!   expert's command in the state it starts from (move_base supervises
//!   that expert), as training's collector and the evaluation of a policy
//!   do; the action is clamped into the robot's velocity box first, as the
//!   world clamps every command.
//! - `step_expert()` lets the expert drive the period as move_base runs it
//!   (at its controller frequency, with its recoveries): what `sim_worker
//!   eval --planner E` does. Its planner is its own instance, so asking for
//!   a_e (another instance) never changes the expert's own drive.
//! - `expert_action(kind)` is a planner's command in the current state, the
//!   a_e of Algorithm 1, for any planner: the configured expert's a_e comes
//!   with every step (`Transition::expert`).
//! - After the episode ends, stepping is an error ([`EnvError::Ended`]) until
//!   the next reset.

use planners::{LocalPlanner, PlanOutput, PlannerKind};
use protocol::{ObservationLayout, VelocityLimits};
use sim_worker::render::{Canvas, Trace, VIDEO_MARGIN_M, render_frame};
use sim_worker::world::{Contact, Driver, SimError, StepResult};
use sim_worker::{EpisodeSpec, Map, Outcome, Twist, World, WorldConfig};
use std::sync::Arc;

/// What can go wrong, named for the Python exception it becomes.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// A setting that is not one (unknown preset, key, planner; bad value).
    #[error("{0}")]
    Config(String),
    /// An action that is not a finite (v, w).
    #[error("{0}")]
    Action(String),
    /// Stepping before a reset or after the episode ended.
    #[error("{0}")]
    Ended(String),
    /// The simulator refused (a start it cannot place, a map that does not load).
    #[error(transparent)]
    Sim(#[from] SimError),
}

/// How an environment is made.
#[derive(Debug, Clone)]
pub struct EnvSpec {
    /// The world configuration (its `preset` key included): what `--config`
    /// gives `sim_worker eval`.
    pub config: toml::Table,
    /// A map file (Tether TOML or map_server YAML); None: the hospital.
    pub map: Option<std::path::PathBuf>,
    /// The expert a_e comes from and `step_expert` drives with.
    pub expert: PlannerKind,
    /// The safety layer between every command and the base (None: off).
    pub shield: Option<certificate::ShieldConfig>,
}

impl EnvSpec {
    /// A spec from the Python constructor's arguments: `preset` must agree
    /// with a `preset` key the configuration gives.
    pub fn new(
        preset: &str,
        expert: &str,
        mut config: toml::Table,
        map: Option<std::path::PathBuf>,
        shield: bool,
    ) -> Result<EnvSpec, EnvError> {
        let preset: sim_worker::config::Preset = preset
            .parse()
            .map_err(|e: sim_worker::config::UnknownPreset| EnvError::Config(e.to_string()))?;
        match config.get("preset") {
            None => {
                config.insert("preset".into(), toml::Value::String(preset.name().into()));
            }
            Some(toml::Value::String(p)) if p == preset.name() => {}
            Some(other) => {
                return Err(EnvError::Config(format!(
                    "the configuration's preset {other} is not the preset asked for ({:?})",
                    preset.name()
                )));
            }
        }
        Ok(EnvSpec {
            config,
            map,
            expert: planner_kind(expert)?,
            shield: shield.then(certificate::ShieldConfig::default),
        })
    }

    /// The map, its pedestrian routes computed, and the validated
    /// configuration.
    pub fn load(&self) -> Result<(Arc<Map>, WorldConfig), EnvError> {
        let cfg = WorldConfig::try_from(self.config.clone())
            .map_err(|e| EnvError::Config(format!("the world configuration: {e}")))?;
        cfg.validate()?;
        let radius = cfg.crowd.route_radius();
        let map = match &self.map {
            Some(p) => {
                let map = Arc::new(Map::load(p).map_err(|e| EnvError::Config(format!("{e:#}")))?);
                map.warm_routes(radius);
                map
            }
            None => hospital(radius),
        };
        Ok((map, cfg))
    }
}

/// The built-in hospital, one per pedestrian route radius in this process,
/// its routes computed when first made (as training's and the bench's worlds
/// have them): every environment on it shares them, so no environment's
/// steps pay for the A* of a route it meets first (computed lazily, they
/// took an environment's first thousands of steps from 2500 to 1000 steps/s).
/// The routes are deterministic, so sharing them changes no episode.
fn hospital(route_radius: f64) -> Arc<Map> {
    /// The hospitals made so far, by their route radius's bits.
    type Hospitals = std::sync::Mutex<Vec<(u64, Arc<Map>)>>;
    static MAPS: std::sync::OnceLock<Hospitals> = std::sync::OnceLock::new();
    let mut maps = MAPS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    let key = route_radius.to_bits();
    if let Some((_, m)) = maps.iter().find(|(k, _)| *k == key) {
        return m.clone();
    }
    let map = Arc::new(Map::hospital());
    map.warm_routes(route_radius);
    maps.push((key, map.clone()));
    map
}

/// A planner by the name `sim_worker eval --planner` takes.
pub fn planner_kind(name: &str) -> Result<PlannerKind, EnvError> {
    name.parse::<PlannerKind>()
        .map_err(|e| EnvError::Config(e.to_string()))
}

/// One step's outcome, in the world's terms.
#[derive(Debug, Clone)]
pub struct Transition {
    pub observation: Vec<f32>,
    pub reward: f64,
    /// Terminal: the goal reached or the episode aborted (no bootstrap).
    pub terminated: bool,
    /// The step cap: a truncation (bootstrap from the next state).
    pub truncated: bool,
    pub result: StepResult,
    /// The expert's command and validity in the state the step led to: a_e
    /// for the next step.
    pub expert: PlanOutput,
    /// The paper's per-step metrics (the evaluation's definitions).
    pub metrics: StepMetrics,
}

/// What the evaluation counts of one step (`sim_worker::eval::EpisodeTally`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepMetrics {
    /// The metrics' distance (the paper: the nearest true LiDAR return) is
    /// under the proximity threshold.
    pub proximity: bool,
    /// R_s's condition with the true distance.
    pub stuck: bool,
    /// (command − expert)², summed over (v, w): the RMSE's term.
    pub squared_deviation: f64,
}

/// One environment.
pub struct Env {
    spec: EnvSpec,
    map: Arc<Map>,
    world: World,
    /// Gives a_e (and `expert_action` for the configured kind).
    reference: Box<dyn LocalPlanner>,
    /// Drives `step_expert` (its own warm start, as an evaluation's planner).
    driver: Box<dyn LocalPlanner>,
    /// Other planners asked for by `expert_action`, made on first use.
    others: Vec<(PlannerKind, Box<dyn LocalPlanner>)>,
    expert: Option<PlanOutput>,
    running: bool,
    trace: Trace,
    background: Option<Canvas>,
}

/// Metres per pixel of `render()`: the study's videos'.
pub const RENDER_PX: f64 = 0.05;

impl Env {
    pub fn new(spec: EnvSpec) -> Result<Env, EnvError> {
        let (map, cfg) = spec.load()?;
        Env::on(spec, map, cfg)
    }

    /// An environment on a map and configuration already loaded (`spec`'s).
    pub fn on(spec: EnvSpec, map: Arc<Map>, cfg: WorldConfig) -> Result<Env, EnvError> {
        let mut world = World::new(map.clone(), cfg.clone())?;
        world.set_shield(spec.shield)?;
        Ok(Env {
            reference: spec.expert.build_with(&cfg.planners),
            driver: spec.expert.build_with(&cfg.planners),
            others: Vec::new(),
            spec,
            map,
            world,
            expert: None,
            running: false,
            trace: Trace::default(),
            background: None,
        })
    }

    pub fn config(&self) -> &WorldConfig {
        &self.world.cfg
    }

    pub fn layout(&self) -> ObservationLayout {
        self.world.cfg.observation_layout()
    }

    /// The action box: the robot's velocity limits.
    pub fn limits(&self) -> VelocityLimits {
        self.world.cfg.robot.limits()
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// Start the episode of `seed`: its first observation and a_e there.
    pub fn reset(&mut self, seed: u64) -> Result<(Vec<f32>, PlanOutput), EnvError> {
        let cfg = &self.world.cfg;
        let spec = EpisodeSpec::random(&self.map, seed, cfg.crowd.count, cfg.robot.radius)
            .map_err(|e| EnvError::Config(format!("episode {seed}: {e}")))?;
        let obs = self.world.reset(&spec)?;
        self.reference.reset();
        self.driver.reset();
        for (_, p) in &mut self.others {
            p.reset();
        }
        self.running = true;
        self.trace = Trace::default();
        self.trace.capture(&self.world);
        self.background = None;
        let a_e = self.world.expert(self.reference.as_mut());
        self.expert = Some(a_e);
        Ok((obs.0, a_e))
    }

    /// a_e of the current state, or why there is none: no episode yet.
    fn started(&self) -> Result<PlanOutput, EnvError> {
        self.expert
            .ok_or_else(|| EnvError::Ended("no episode has started: call reset() first".into()))
    }

    /// a_e of the current state of an episode that is still running.
    fn check_running(&self) -> Result<PlanOutput, EnvError> {
        let a_e = self.started()?;
        if !self.running {
            return Err(EnvError::Ended(format!(
                "the episode has ended ({}): call reset() to start another",
                outcome_name(self.world.outcome)
            )));
        }
        Ok(a_e)
    }

    /// Hold `action` (v, w) for one control period beside the expert.
    pub fn step(&mut self, action: [f64; 2]) -> Result<Transition, EnvError> {
        if !(action[0].is_finite() && action[1].is_finite()) {
            return Err(EnvError::Action(format!(
                "the action ({}, {}) is not finite",
                action[0], action[1]
            )));
        }
        let a_e = self.check_running()?;
        let cmd = self.world.cfg.robot.clamp(Twist::new(action[0], action[1]));
        let r = self.world.step_beside(cmd, Some(a_e.cmd), a_e.ok)?;
        Ok(self.after(r, a_e.cmd))
    }

    /// Let the expert drive one control period, as move_base runs it.
    pub fn step_expert(&mut self) -> Result<Transition, EnvError> {
        self.check_running()?;
        let r = self
            .world
            .step_with(Driver::Planner(self.driver.as_mut()))?;
        // The evaluation's RMSE of a planner against itself: its own command.
        let cmd = r.command;
        Ok(self.after(r, cmd))
    }

    fn after(&mut self, r: StepResult, expert_before: Twist) -> Transition {
        let m = &self.world.cfg.metrics;
        let metrics = StepMetrics {
            proximity: m.proximity_distance(&r) < m.proximity_threshold,
            stuck: r.true_stuck,
            squared_deviation: (r.command.v - expert_before.v).powi(2)
                + (r.command.w - expert_before.w).powi(2),
        };
        self.trace.capture(&self.world);
        self.running = r.outcome == Outcome::Running;
        let a_e = self.world.expert(self.reference.as_mut());
        self.expert = Some(a_e);
        Transition {
            observation: self.world.observation().0,
            reward: r.reward,
            terminated: r.done,
            truncated: r.truncated && !r.done,
            expert: a_e,
            metrics,
            result: r,
        }
    }

    /// A planner's command in the current state (the configured expert's is
    /// the a_e the last step reported).
    pub fn expert_action(&mut self, kind: Option<PlannerKind>) -> Result<PlanOutput, EnvError> {
        let a_e = self.started()?;
        let kind = kind.unwrap_or(self.spec.expert);
        if kind == self.spec.expert {
            return Ok(a_e);
        }
        let i = match self.others.iter().position(|(k, _)| *k == kind) {
            Some(i) => i,
            None => {
                self.others
                    .push((kind, kind.build_with(&self.world.cfg.planners)));
                self.others.len() - 1
            }
        };
        Ok(self.world.expert(self.others[i].1.as_mut()))
    }

    /// The current state drawn as the study's videos draw it: the map, the
    /// plan, the robot's track so far, the pedestrians, the goal; the view
    /// is fixed for the episode (its start and goal with the videos' margin).
    pub fn render(&mut self) -> Result<Canvas, EnvError> {
        self.started()?;
        let background = self.background.get_or_insert_with(|| {
            let start = self.trace.robot.first().map_or(self.trace.goal, |r| r.0);
            let goal = self.trace.goal;
            let lo = planners::geometry::V2::new(start.x.min(goal.x), start.y.min(goal.y));
            let hi = planners::geometry::V2::new(start.x.max(goal.x), start.y.max(goal.y));
            let m = planners::geometry::V2::new(VIDEO_MARGIN_M, VIDEO_MARGIN_M);
            Canvas::of_map(&self.map, RENDER_PX).crop(lo - m, hi + m)
        });
        let last = self.trace.robot.len().saturating_sub(1) as f64;
        Ok(render_frame(background, &self.trace, last))
    }
}

/// An outcome by its wire name (`reached_goal`, `aborted_no_control`, ...).
pub fn outcome_name(o: Outcome) -> String {
    serde_json::to_value(o)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_else(|| format!("{o:?}"))
}

/// A contact by its record's names.
pub fn contact_kind(c: &Contact) -> String {
    serde_json::to_value(c.kind)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_else(|| format!("{:?}", c.kind))
}
