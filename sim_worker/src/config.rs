//! Everything a world reads, and its presets.
//!
//! A configuration starts from a preset (`preset = "paper"` unless a TOML
//! says otherwise) and every key the TOML gives overrides it:
//!
//! - `paper` (the default): the paper's world and yardstick; where the paper
//!   is silent, the authors' code; where their code is plainly buggy, the
//!   paper. docs/RESULTS.md lists every setting with its source.
//! - `tether-v1`: the settings Tether used before the paper preset
//!   (clearance-based reward and metrics, the displacement abort rule, no
//!   terminal rewards, the world's own no-plan rule), kept so that the tables
//!   made with them can be made again.

use crate::pedestrians::CrowdConfig;
use crate::robot::{LidarConfig, RobotConfig};
use planners::PlannerParams;
use planners::move_base::MoveBaseParams;
use protocol::ObservationLayout;
use serde::{Deserialize, Serialize};

/// A world configuration's starting point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preset {
    #[serde(rename = "paper")]
    Paper,
    #[serde(rename = "tether-v1")]
    TetherV1,
}

impl Preset {
    pub const ALL: [Preset; 2] = [Preset::Paper, Preset::TetherV1];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::TetherV1 => "tether-v1",
        }
    }
}

/// A preset name that is none of them.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown preset {0:?}: the presets are paper, tether-v1")]
pub struct UnknownPreset(pub String);

impl std::str::FromStr for Preset {
    type Err = UnknownPreset;
    fn from_str(s: &str) -> Result<Preset, UnknownPreset> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| UnknownPreset(s.to_string()))
    }
}

/// What "the distance to the nearest obstacle" is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Distance {
    /// The nearest LiDAR return, from the LiDAR at the robot's centre (the
    /// paper's min_range).
    MinRange,
    /// The nearest return minus the footprint radius.
    Clearance,
}

impl Distance {
    /// This distance, of a step's nearest range and clearance.
    pub fn of(self, min_range: f64, clearance: f64) -> f64 {
        match self {
            Distance::MinRange => min_range,
            Distance::Clearance => clearance,
        }
    }
}

/// The paper's reward, R = R_t + R_w + R_c + R_s (section "Reward Function"),
/// and the authors' terminal rewards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// R_t, per step.
    pub step_penalty: f64,
    /// d_collision of R_c = min(d_collision - d_c_offset, 0).
    pub distance: Distance,
    /// d_c_offset: 0.5 in the paper, 1.0 in the authors' code (tether-v1's
    /// configurations call it `clearance_offset`).
    pub collision_offset: f64,
    /// R_s when progress < stuck_progress and d_collision < stuck_distance.
    pub stuck_penalty: f64,
    pub stuck_progress: f64,
    /// Compare |progress| (the authors' code: lingering, whichever way) rather
    /// than the signed progress.
    pub stuck_abs_progress: bool,
    /// tether-v1's `stuck_clearance`.
    pub stuck_distance: f64,
    /// Replace the step's reward at an episode's end: `goal_reward` when it
    /// reaches the goal, `abort_reward` when it is aborted, `timeout_reward` at
    /// the step cap (the authors' code: +10, -1, -1).
    pub terminal_rewards: bool,
    pub goal_reward: f64,
    pub abort_reward: f64,
    pub timeout_reward: f64,
}

impl RewardConfig {
    const fn paper() -> RewardConfig {
        RewardConfig {
            step_penalty: -0.1,
            distance: Distance::MinRange,
            collision_offset: 0.5,
            stuck_penalty: -2.0,
            stuck_progress: 0.01,
            stuck_abs_progress: true,
            stuck_distance: 0.15,
            terminal_rewards: true,
            goal_reward: 10.0,
            abort_reward: -1.0,
            timeout_reward: -1.0,
        }
    }

    /// tether-v1's reward; its R_s condition is also the metrics' clearance-based
    /// stuck column.
    pub const fn tether_v1() -> RewardConfig {
        RewardConfig {
            distance: Distance::Clearance,
            stuck_abs_progress: false,
            terminal_rewards: false,
            ..RewardConfig::paper()
        }
    }

    /// R_s's condition: lingering near an obstacle.
    pub fn stuck(&self, progress: f64, distance: f64) -> bool {
        let p = if self.stuck_abs_progress {
            progress.abs()
        } else {
            progress
        };
        p < self.stuck_progress && distance < self.stuck_distance
    }
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig::paper()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeConfig {
    pub control_period: f64,
    pub physics_dt: f64,
    /// Step cap: reaching it is a timeout (truncation), not an abort.
    pub max_steps: usize,
    pub goal_tolerance: f64,
    /// Waypoint: the first global-path point farther than this...
    pub waypoint_lookahead: f64,
    /// ...or, with this on, where the path turns by 30°–150° (the authors'
    /// rule: the angle between the path to the halfway point and on from it,
    /// for points more than 0.5 m away).
    pub waypoint_turn: bool,
    /// Without move_base: steps in a row without a global plan before the
    /// episode is aborted.
    pub max_no_plan_steps: usize,
    /// The displacement rule, 0 = off: abort when the robot moved less than
    /// `trapped_distance` over `trapped_window` steps.
    pub trapped_window: usize,
    pub trapped_distance: f64,
    /// A contact that begins at this approach speed or faster (m/s) is a
    /// severe collision and aborts the episode; 0 = off.
    pub severe_collision_speed: f64,
    /// Replan when the robot is this far from its path.
    pub replan_deviation: f64,
    /// Minimum steps between replans triggered by a blocked path.
    pub replan_interval: usize,
    /// Scans in the observation window.
    pub history: usize,
    /// Cost the global planner adds per 0.1 m cell occupied by a scan obstacle
    /// (inflated by the robot radius). Finite: short detours around people are
    /// taken, but a person in a doorway does not send the robot through three
    /// other rooms; the local planner waits or squeezes by. Infinity makes scanned
    /// obstacles lethal, as in a move_base global costmap with an obstacle layer.
    pub scan_obstacle_cost: f64,
    /// Scan obstacles closer than this to the robot are lethal for the global planner.
    pub scan_lethal_radius: f64,
    /// Global costmap inflation for A*.
    pub global_inflation_radius: f64,
    pub global_cost_scaling: f64,
    pub global_cost_weight: f64,
}

impl EpisodeConfig {
    fn tether_v1() -> EpisodeConfig {
        EpisodeConfig {
            control_period: 0.5,
            physics_dt: 0.05,
            max_steps: 800,
            goal_tolerance: 1.0,
            waypoint_lookahead: 3.0,
            waypoint_turn: false,
            max_no_plan_steps: 20,
            trapped_window: 30,
            trapped_distance: 0.5,
            severe_collision_speed: 0.0,
            replan_deviation: 1.0,
            replan_interval: 4,
            scan_obstacle_cost: 50.0,
            scan_lethal_radius: 1.0,
            history: 4,
            global_inflation_radius: 1.0,
            global_cost_scaling: 3.0,
            global_cost_weight: 3.0,
        }
    }

    fn paper() -> EpisodeConfig {
        EpisodeConfig {
            waypoint_turn: true,
            trapped_window: 0,
            severe_collision_speed: SEVERE_COLLISION_SPEED,
            ..EpisodeConfig::tether_v1()
        }
    }
}

/// The paper's aborts include "severe collisions that cause the robot to
/// tip/flip". A contact beginning at 0.5 m/s or more is one: above TEB's and
/// at DWA's cruising speed (0.4, 0.55 m/s), half the robot's top speed.
pub const SEVERE_COLLISION_SPEED: f64 = 0.5;

impl Default for EpisodeConfig {
    fn default() -> Self {
        EpisodeConfig::paper()
    }
}

/// How the robot's base departs from what its software is told: the
/// command's latency and the odometry's errors. Off by default (the base
/// executes each command at once and its odometry is the true pose); on,
/// they are perturbations of the world that nothing above the base knows
/// of: the planners, the policy and the safety layer work as configured.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaseConfig {
    /// The base executes each command this many control periods after it
    /// was given (until then the one before, from rest at the start).
    pub command_delay_periods: usize,
    pub odometry: OdometryConfig,
}

impl BaseConfig {
    /// Whether the software's pose is the odometry's, not the true one.
    pub fn drifts(&self) -> bool {
        self.odometry != OdometryConfig::default()
    }
}

/// The odometry's errors: the pose the robot believes is its wheels'
/// velocity, scaled by these errors, integrated from the start pose, with a
/// heading random walk. Contact pushes move the robot, not its odometry.
/// Everything the robot's software computes (observation, waypoint, global
/// and local plans, local costmap, safety layer) uses the believed pose;
/// the LiDAR, contacts and the goal test use the true one.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    /// Relative error of the measured forward speed (0.02: 2% more than driven).
    pub v_scale_error: f64,
    /// Relative error of the measured turn rate.
    pub w_scale_error: f64,
    /// Heading random walk (rad per √m driven): a standard deviation of
    /// `heading_walk * sqrt(d)` after d metres.
    pub heading_walk: f64,
}

/// Domain randomisation: per episode, each perturbation named here is drawn
/// uniformly from its range `[low, high]` (from the episode's seed) and
/// replaces the configured value for that episode. Absent keys keep the
/// configured value; an empty table randomises nothing. The safety layer
/// keeps the configured body (it is told the nominal robot).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomizeConfig {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lidar_noise_std: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lidar_dropout_prob: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lidar_spurious_prob: Option<[f64; 2]>,
    /// Whole control periods, both ends included.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub command_delay_periods: Option<[usize; 2]>,
    /// A factor on both of `[robot]`'s acceleration limits.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acceleration_scale: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub odometry_v_scale_error: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub odometry_w_scale_error: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub odometry_heading_walk: Option<[f64; 2]>,
    /// A factor on both ends of the walkers' and the wheelchairs' speed ranges.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pedestrian_speed_scale: Option<[f64; 2]>,
}

impl RandomizeConfig {
    pub fn is_empty(&self) -> bool {
        *self == RandomizeConfig::default()
    }

    /// `nominal` with every randomised value set by `pick`, which is given
    /// each range in the order of the fields above.
    fn apply(
        &self,
        nominal: &WorldConfig,
        mut pick: impl FnMut(&'static str, [f64; 2]) -> f64,
    ) -> WorldConfig {
        let mut c = nominal.clone();
        if let Some(r) = self.lidar_noise_std {
            c.lidar.noise_std = pick("lidar_noise_std", r);
        }
        if let Some(r) = self.lidar_dropout_prob {
            c.lidar.dropout_prob = pick("lidar_dropout_prob", r);
        }
        if let Some(r) = self.lidar_spurious_prob {
            c.lidar.spurious_prob = pick("lidar_spurious_prob", r);
        }
        if let Some([lo, hi]) = self.command_delay_periods {
            // Uniform over the whole periods lo..=hi.
            let x = pick("command_delay_periods", [lo as f64, hi as f64 + 1.0]);
            c.base.command_delay_periods = (x.floor() as usize).min(hi);
        }
        if let Some(r) = self.acceleration_scale {
            let k = pick("acceleration_scale", r);
            c.robot.acc_v *= k;
            c.robot.acc_w *= k;
        }
        if let Some(r) = self.odometry_v_scale_error {
            c.base.odometry.v_scale_error = pick("odometry_v_scale_error", r);
        }
        if let Some(r) = self.odometry_w_scale_error {
            c.base.odometry.w_scale_error = pick("odometry_w_scale_error", r);
        }
        if let Some(r) = self.odometry_heading_walk {
            c.base.odometry.heading_walk = pick("odometry_heading_walk", r);
        }
        if let Some(r) = self.pedestrian_speed_scale {
            let k = pick("pedestrian_speed_scale", r);
            for v in c.crowd.walker_speed.iter_mut() {
                *v *= k;
            }
            for v in c.crowd.wheelchair_speed.iter_mut() {
                *v *= k;
            }
        }
        c
    }

    /// This episode's world: `nominal` with each range drawn from `rng`.
    pub fn draw(&self, nominal: &WorldConfig, rng: &mut impl rand::Rng) -> WorldConfig {
        self.apply(nominal, |_, [lo, hi]| {
            if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            }
        })
    }

    /// Every range ordered, and the world valid at both ends of all.
    fn validate(&self, nominal: &WorldConfig) -> Result<(), crate::world::SimError> {
        let mut bad = None;
        if let Some([lo, hi]) = self.command_delay_periods
            && lo > hi
        {
            bad = Some(format!(
                "randomize command_delay_periods [{lo}, {hi}] must have low <= high"
            ));
        }
        self.apply(nominal, |key, [lo, hi]| {
            let scale = key.ends_with("_scale");
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                bad.get_or_insert(format!(
                    "randomize {key} [{lo}, {hi}] must be finite with low <= high"
                ));
            } else if scale && lo <= 0.0 {
                bad.get_or_insert(format!("randomize {key} [{lo}, {hi}] must be above 0"));
            }
            lo
        });
        if let Some(m) = bad {
            return Err(crate::world::SimError::Config(m));
        }
        // The world at every range's low end, then at every high end.
        let at_ends = |end: usize| {
            let mut c = self.apply(nominal, |_, r| r[end]);
            c.randomize = RandomizeConfig::default();
            c.validate().map_err(|e| {
                crate::world::SimError::Config(format!(
                    "randomize at its {} ends: {e}",
                    ["low", "high"][end]
                ))
            })
        };
        at_ends(0)?;
        at_ends(1)
    }
}

/// The evaluation's yardstick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsConfig {
    /// Proximity risk: % of control steps with this distance below
    /// `proximity_threshold` (the paper: min_range < 0.5 m). Stuck is R_s's
    /// condition, as the reward defines it.
    pub distance: Distance,
    pub proximity_threshold: f64,
    /// Report beside them the clearance-based variants (proximity with
    /// clearance < threshold; stuck with signed progress and clearance, as
    /// tether-v1 defined them) and the aborts by kind.
    pub extra_columns: bool,
}

impl MetricsConfig {
    /// What the proximity column counts, in words (the table's footnote).
    pub fn proximity_definition(&self) -> String {
        let d = match self.distance {
            Distance::MinRange => "min_range",
            Distance::Clearance => "clearance (min_range - footprint radius)",
        };
        format!(
            "proximity = % of control steps with {d} < {} m",
            self.proximity_threshold
        )
    }

    /// What stuck counts, in words, under `reward`'s R_s condition.
    pub fn stuck_definition(reward: &RewardConfig) -> String {
        let p = if reward.stuck_abs_progress {
            "|progress|"
        } else {
            "progress"
        };
        let d = match reward.distance {
            Distance::MinRange => "min_range",
            Distance::Clearance => "clearance",
        };
        format!(
            "stuck = % of control steps with {p} < {} m and {d} < {} m (R_s's condition)",
            reward.stuck_progress, reward.stuck_distance
        )
    }

    /// The distance proximity risk measures in a step: the true one (a
    /// perturbed scanner's noise is not the robot's nearness).
    pub fn proximity_distance(&self, r: &crate::world::StepResult) -> f64 {
        self.distance.of(r.true_min_range, r.true_clearance())
    }
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig {
            distance: Distance::MinRange,
            proximity_threshold: 0.5,
            extra_columns: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "toml::Table")]
pub struct WorldConfig {
    /// The preset the settings started from (informational: every setting
    /// below is explicit).
    pub preset: Preset,
    pub robot: RobotConfig,
    pub lidar: LidarConfig,
    pub crowd: CrowdConfig,
    pub reward: RewardConfig,
    pub episode: EpisodeConfig,
    pub metrics: MetricsConfig,
    /// The navigation goal's supervision: patience, recoveries, aborts.
    pub move_base: MoveBaseParams,
    /// The classical planners' parameters (`[planners.dwa]`, `[planners.teb]`).
    pub planners: PlannerParams,
    /// The base's latency and odometry errors (none by default).
    pub base: BaseConfig,
    /// Perturbations drawn per episode (none by default).
    pub randomize: RandomizeConfig,
}

impl WorldConfig {
    /// What an evaluation in this world counts, in words: its manifest
    /// carries them, and every table of it says them.
    pub fn metric_definitions(&self) -> artifacts::MetricDefinitions {
        artifacts::MetricDefinitions {
            proximity: self.metrics.proximity_definition(),
            stuck: MetricsConfig::stuck_definition(&self.reward),
            contacts: format!(
                "contacts = one per object touched and contact begun (a person on foot, a person \
                 in a wheelchair, or the static scene, with the {} m footprint); at fault when the \
                 robot's velocity had a positive component towards the contact point; per km of \
                 path driven",
                self.robot.radius
            ),
        }
    }

    pub fn preset(p: Preset) -> WorldConfig {
        match p {
            Preset::Paper => WorldConfig {
                preset: p,
                robot: RobotConfig::default(),
                lidar: LidarConfig::default(),
                crowd: CrowdConfig::default(),
                reward: RewardConfig::paper(),
                episode: EpisodeConfig::paper(),
                metrics: MetricsConfig::default(),
                move_base: MoveBaseParams::default(),
                planners: PlannerParams::default(),
                base: BaseConfig::default(),
                randomize: RandomizeConfig::default(),
            },
            Preset::TetherV1 => WorldConfig {
                preset: p,
                reward: RewardConfig::tether_v1(),
                episode: EpisodeConfig::tether_v1(),
                metrics: MetricsConfig {
                    distance: Distance::Clearance,
                    proximity_threshold: 0.5,
                    extra_columns: false,
                },
                // The planners were called once per 0.5 s control step.
                move_base: MoveBaseParams {
                    enabled: false,
                    controller_frequency: 2.0,
                    ..MoveBaseParams::default()
                },
                planners: PlannerParams::tether_v1(),
                ..WorldConfig::preset(Preset::Paper)
            },
        }
    }

    /// The observation this world produces (its LiDAR and scan window).
    pub fn observation_layout(&self) -> ObservationLayout {
        ObservationLayout {
            history: self.episode.history,
            beams: self.lidar.beams,
            range_max: self.lidar.max_range as f32,
        }
    }

    /// Length of the flat observation: history x beams + v, w, sin, cos, distance.
    pub fn observation_dim(&self) -> usize {
        self.observation_layout().dim()
    }

    pub fn validate(&self) -> Result<(), crate::world::SimError> {
        let e = &self.episode;
        let bad = |m: String| Err(crate::world::SimError::Config(m));
        if !(e.physics_dt > 0.0 && e.control_period >= e.physics_dt) {
            return bad(format!(
                "physics_dt {} must be positive and <= control_period {}",
                e.physics_dt, e.control_period
            ));
        }
        if self.lidar.beams == 0 || self.lidar.max_range.is_nan() || self.lidar.max_range <= 0.0 {
            return bad("lidar needs beams > 0 and max_range > 0".into());
        }
        let l = &self.lidar;
        if !(l.noise_std >= 0.0 && l.noise_std.is_finite()) {
            return bad(format!("lidar noise_std {} must be >= 0", l.noise_std));
        }
        for (key, p) in [
            ("dropout_prob", l.dropout_prob),
            ("spurious_prob", l.spurious_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return bad(format!("lidar {key} {p} must be within [0, 1]"));
            }
        }
        if l.spurious_prob > 0.0
            && !(l.spurious_max_range > 0.0 && l.spurious_max_range <= l.max_range)
        {
            return bad(format!(
                "lidar spurious_max_range {} must be within (0, max_range {}]",
                l.spurious_max_range, l.max_range
            ));
        }
        if let Some(sc) = &l.scanner
            && !(sc.fov_deg > 0.0 && sc.fov_deg <= 360.0 && sc.beams >= 2)
        {
            return bad(format!(
                "lidar.scanner needs fov_deg within (0, 360] and at least 2 beams, got {} \
                 degrees and {} beams",
                sc.fov_deg, sc.beams
            ));
        }
        let o = &self.base.odometry;
        for (key, x) in [
            ("v_scale_error", o.v_scale_error),
            ("w_scale_error", o.w_scale_error),
        ] {
            if !(x.is_finite() && x.abs() < 1.0) {
                return bad(format!("base.odometry {key} {x} must be within (-1, 1)"));
            }
        }
        if !(o.heading_walk.is_finite() && o.heading_walk >= 0.0) {
            return bad(format!(
                "base.odometry heading_walk {} must be >= 0",
                o.heading_walk
            ));
        }
        if e.history == 0 {
            return bad("history must be at least 1 scan".into());
        }
        if !(self.robot.radius > 0.0
            && self.robot.max_v > self.robot.min_v
            && self.robot.max_w > 0.0)
        {
            return bad("robot needs radius > 0, max_v > min_v, max_w > 0".into());
        }
        if !self.robot.body().is_valid() {
            return bad(format!(
                "robot acc_v {} and acc_w {} must be finite and above 0",
                self.robot.acc_v, self.robot.acc_w
            ));
        }
        let c = &self.crowd;
        for (key, [lo, hi]) in [
            ("walker_speed", c.walker_speed),
            ("wheelchair_speed", c.wheelchair_speed),
            ("dwell", c.dwell),
        ] {
            if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi) {
                return bad(format!(
                    "crowd {key} [{lo}, {hi}] must have 0 <= low <= high"
                ));
            }
        }
        if !(e.severe_collision_speed.is_finite() && e.severe_collision_speed >= 0.0) {
            return bad(format!(
                "severe_collision_speed must be >= 0 (0: off), got {}",
                e.severe_collision_speed
            ));
        }
        if !self.randomize.is_empty() {
            self.randomize.validate(self)?;
        }
        self.move_base.validate()?;
        self.planners.validate()?;
        let f = self.move_base.controller_frequency;
        if f * e.physics_dt > 1.0 + 1e-9 {
            return bad(format!(
                "move_base.controller_frequency {f} Hz is faster than the physics \
                 (physics_dt {} s): at most {} Hz",
                e.physics_dt,
                1.0 / e.physics_dt
            ));
        }
        Ok(())
    }
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig::preset(Preset::Paper)
    }
}

/// A world configuration table that is not one.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    Preset(#[from] UnknownPreset),
    #[error("preset must be a name (paper, tether-v1), got {0}")]
    PresetType(String),
    #[error(transparent)]
    Toml(#[from] toml::de::Error),
    #[error("the preset does not serialise: {0}")]
    Serialize(#[from] toml::ser::Error),
}

/// The settings as the table gives them, complete (a preset merged under).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Complete {
    preset: Preset,
    robot: RobotConfig,
    lidar: LidarConfig,
    crowd: CrowdConfig,
    reward: RewardConfig,
    episode: EpisodeConfig,
    metrics: MetricsConfig,
    move_base: MoveBaseParams,
    planners: PlannerParams,
    base: BaseConfig,
    randomize: RandomizeConfig,
}

/// Keys older configurations used (tether-v1's, dwa_local_planner's kinetic
/// names), and what they are called now: (table path, old, new).
const RENAMED: [(&[&str], &str, &str); 6] = [
    (&["reward"], "clearance_offset", "collision_offset"),
    (&["reward"], "stuck_clearance", "stuck_distance"),
    (&["planners", "dwa"], "max_trans_vel", "max_vel_trans"),
    (&["planners", "dwa"], "min_trans_vel", "min_vel_trans"),
    (&["planners", "dwa"], "max_rot_vel", "max_vel_theta"),
    (&["planners", "dwa"], "min_rot_vel", "min_vel_theta"),
];

/// `over` merged into `base`: tables key by key, anything else replaced (how a
/// configuration file overrides its preset, here and in the learner's).
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// A table's `preset` key, removed from it (absent: `paper`).
pub fn take_preset(t: &mut toml::Table) -> Result<Preset, ConfigError> {
    match t.remove("preset") {
        None => Ok(Preset::Paper),
        Some(toml::Value::String(s)) => Ok(s.parse()?),
        Some(other) => Err(ConfigError::PresetType(other.to_string())),
    }
}

impl TryFrom<toml::Table> for WorldConfig {
    type Error = ConfigError;

    fn try_from(mut t: toml::Table) -> Result<WorldConfig, ConfigError> {
        let preset = take_preset(&mut t)?;
        for (path, old, new) in RENAMED {
            let mut table = Some(&mut t);
            for key in path {
                table = match table.and_then(|tt| tt.get_mut(*key)) {
                    Some(toml::Value::Table(inner)) => Some(inner),
                    _ => None,
                };
            }
            if let Some(tt) = table
                && !tt.contains_key(new)
                && let Some(v) = tt.remove(old)
            {
                tt.insert(new.to_string(), v);
            }
        }
        let mut base = toml::Table::try_from(WorldConfig::preset(preset))?;
        merge(&mut base, t);
        let c: Complete = toml::Value::Table(base).try_into()?;
        Ok(WorldConfig {
            preset: c.preset,
            robot: c.robot,
            lidar: c.lidar,
            crowd: c.crowd,
            reward: c.reward,
            episode: c.episode,
            metrics: c.metrics,
            move_base: c.move_base,
            planners: c.planners,
            base: c.base,
            randomize: c.randomize,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_table_starts_from_its_preset_and_overrides_it() {
        let c: WorldConfig = toml::from_str("").unwrap();
        assert_eq!(c, WorldConfig::preset(Preset::Paper));
        let c: WorldConfig =
            toml::from_str("preset = \"tether-v1\"\n[episode]\nmax_steps = 100\n").unwrap();
        assert_eq!(c.preset, Preset::TetherV1);
        assert_eq!(c.episode.max_steps, 100);
        assert_eq!(c.episode.trapped_window, 30, "the rest is tether-v1's");
        assert_eq!(c.reward, RewardConfig::tether_v1());
        // Old names still read.
        let c: WorldConfig = toml::from_str("[reward]\nclearance_offset = 1.0\n").unwrap();
        assert_eq!(c.reward.collision_offset, 1.0);
        // A written configuration reads back as it was.
        let text = toml::to_string(&WorldConfig::preset(Preset::TetherV1)).unwrap();
        let back: WorldConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, WorldConfig::preset(Preset::TetherV1));
    }

    #[test]
    fn bad_presets_and_keys_are_refused_by_name() {
        let e = toml::from_str::<WorldConfig>("preset = \"gazebo\"\n").unwrap_err();
        assert!(e.to_string().contains("unknown preset \"gazebo\""), "{e}");
        let e = toml::from_str::<WorldConfig>("preset = 3\n").unwrap_err();
        assert!(e.to_string().contains("preset must be a name"), "{e}");
        let e = toml::from_str::<WorldConfig>("[episode]\nmax_stepz = 3\n").unwrap_err();
        assert!(e.to_string().contains("max_stepz"), "{e}");
        let mut c = WorldConfig::default();
        c.move_base.controller_frequency = -5.0;
        let e = c.validate().unwrap_err();
        let crate::world::SimError::Planner(p) = &e else {
            panic!("a planner parameter's error: {e:?}")
        };
        assert_eq!(p.key, "move_base.controller_frequency");
        assert_eq!(
            p.to_string(),
            "move_base.controller_frequency must be > 0, got -5"
        );
    }

    #[test]
    fn a_ros_dwa_yaml_means_what_it_meant_in_noetic() {
        // The keys of a noetic dwa_local_planner YAML, as TOML.
        let c: WorldConfig = toml::from_str(
            "[planners.dwa]\nmax_vel_trans = 0.5\nmin_vel_trans = 0.05\n\
             max_vel_theta = 1.2\nmin_vel_theta = 0.3\n",
        )
        .unwrap();
        let d = &c.planners.dwa;
        assert_eq!((d.max_vel_trans, d.min_vel_trans), (0.5, 0.05));
        assert_eq!((d.max_vel_theta, d.min_vel_theta), (1.2, 0.3));
        // min_vel_theta is a magnitude: the window stays symmetric.
        let dwa = planners::Dwa::new(d.clone());
        let (_, _, w_lo, w_hi) = dwa.window(crate::robot::Twist::ZERO, 10.0);
        assert_eq!((w_lo, w_hi), (-1.2, 1.2));
        // Kinetic's names are read as their noetic successors.
        let k: WorldConfig =
            toml::from_str("[planners.dwa]\nmin_rot_vel = 0.2\nmax_trans_vel = 0.4\n").unwrap();
        assert_eq!(k.planners.dwa.min_vel_theta, 0.2);
        assert_eq!(k.planners.dwa.max_vel_trans, 0.4);
        // A key neither has is refused by name.
        let e =
            toml::from_str::<WorldConfig>("[planners.dwa]\nmin_vel_thetta = 0.2\n").unwrap_err();
        assert!(e.to_string().contains("min_vel_thetta"), "{e}");
        let e =
            toml::from_str::<WorldConfig>("[planners.teb]\nmax_number_clases = 4\n").unwrap_err();
        assert!(e.to_string().contains("max_number_clases"), "{e}");
        let key = |c: &WorldConfig| match c.validate() {
            Err(crate::world::SimError::Planner(p)) => p.key,
            other => panic!("a planner parameter's error: {other:?}"),
        };
        let mut bad = WorldConfig::default();
        bad.planners.dwa.max_vel_theta = -1.0;
        assert_eq!(key(&bad), "planners.dwa.max_vel_theta");
        let mut bad = WorldConfig::default();
        bad.planners.teb.max_number_classes = 0;
        assert_eq!(key(&bad), "planners.teb.max_number_classes, lm_max_trials");
    }

    #[test]
    fn the_stuck_condition_is_the_presets() {
        let paper = RewardConfig::paper();
        assert!(paper.stuck(-0.005, 0.1) && paper.stuck(0.005, 0.1));
        assert!(
            !paper.stuck(-0.3, 0.1),
            "backing away at speed is not lingering"
        );
        assert!(!paper.stuck(0.0, 0.2));
        let v1 = RewardConfig::tether_v1();
        assert!(
            v1.stuck(-0.3, 0.1),
            "tether-v1 compared the signed progress"
        );
    }
}
