//! `tether_sim._core`: Tether's world for Python, built by maturin into the
//! `tether_sim` wheel. The Gymnasium classes (`tether_sim.HospitalEnv`,
//! `tether_sim.HospitalVectorEnv`) are Python (`python/tether_sim`); this
//! module is what they call: [`env::Env`] (one world, its expert, the
//! episode) and a batch of them stepped on Rust threads with the GIL
//! released.
//!
//! Arrays cross as little-endian `float32` bytes (a `bytearray` numpy reads
//! without a copy); everything else as Python scalars, tuples and dicts.
//! Errors are Python exceptions named for what went wrong: `ValueError`
//! for a setting or an action that is not one, `RuntimeError` for stepping
//! outside an episode or a step the simulator refuses.

pub mod env;

use env::{Env, EnvError, EnvSpec, Transition};
use planners::PlanOutput;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict, PyList};
use rayon::prelude::*;
use std::sync::Mutex;

impl From<EnvError> for PyErr {
    fn from(e: EnvError) -> PyErr {
        match e {
            EnvError::Config(_) | EnvError::Action(_) => PyValueError::new_err(e.to_string()),
            EnvError::Ended(_) | EnvError::Sim(_) => PyRuntimeError::new_err(format!("{e:#}")),
        }
    }
}

/// The configuration as a TOML table: `config_toml` (a TOML text) and
/// `config_json` (a JSON object, what a Python dict becomes), the latter
/// merged over the former key by key.
fn config_table(config_toml: Option<&str>, config_json: Option<&str>) -> PyResult<toml::Table> {
    let mut t: toml::Table = match config_toml {
        Some(text) => toml::from_str(text)
            .map_err(|e| PyValueError::new_err(format!("the configuration is not TOML: {e}")))?,
        None => toml::Table::new(),
    };
    if let Some(json) = config_json {
        let over: toml::Table = serde_json::from_str(json).map_err(|e| {
            PyValueError::new_err(format!(
                "the configuration is not a table of TOML values: {e}"
            ))
        })?;
        sim_worker::config::merge(&mut t, over);
    }
    Ok(t)
}

fn spec(
    preset: &str,
    expert: &str,
    config_toml: Option<&str>,
    config_json: Option<&str>,
    map: Option<&str>,
    shield: bool,
) -> PyResult<EnvSpec> {
    Ok(EnvSpec::new(
        preset,
        expert,
        config_table(config_toml, config_json)?,
        map.map(Into::into),
        shield,
    )?)
}

fn floats<'py>(py: Python<'py>, x: &[f32]) -> Bound<'py, PyByteArray> {
    let bytes: Vec<u8> = x.iter().flat_map(|f| f.to_le_bytes()).collect();
    PyByteArray::new(py, &bytes)
}

/// A step's `info`: a_e for the next step, the outcome, the distances, the
/// contacts, the commands and the paper's per-step metrics.
fn info<'py>(py: Python<'py>, t: &Transition) -> PyResult<Bound<'py, PyDict>> {
    let r = &t.result;
    let d = expert_info(py, &t.expert)?;
    d.set_item("outcome", env::outcome_name(r.outcome))?;
    d.set_item("min_range", r.min_range)?;
    d.set_item("true_min_range", r.true_min_range)?;
    d.set_item("clearance", r.clearance)?;
    d.set_item("progress", r.progress)?;
    d.set_item("collision", r.collision)?;
    d.set_item("approach_speed", r.approach_speed)?;
    let contacts = PyList::empty(py);
    for c in &r.contacts {
        let cd = PyDict::new(py);
        cd.set_item("kind", env::contact_kind(c))?;
        cd.set_item("at_fault", c.at_fault)?;
        cd.set_item("robot_speed", c.robot_speed)?;
        cd.set_item("robot_towards", c.robot_towards)?;
        cd.set_item("closing_speed", c.closing_speed)?;
        cd.set_item("x", c.x)?;
        cd.set_item("y", c.y)?;
        contacts.append(cd)?;
    }
    d.set_item("contacts", contacts)?;
    d.set_item("command", (r.command.v, r.command.w))?;
    d.set_item("requested", (r.requested.v, r.requested.w))?;
    d.set_item("shield_changed", r.shield.changed())?;
    d.set_item("proximity", t.metrics.proximity)?;
    d.set_item("stuck", t.metrics.stuck)?;
    d.set_item("squared_deviation", t.metrics.squared_deviation)?;
    Ok(d)
}

fn expert_info<'py>(py: Python<'py>, a_e: &PlanOutput) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("expert_action", (a_e.cmd.v, a_e.cmd.w))?;
    d.set_item("expert_valid", a_e.ok)?;
    Ok(d)
}

type StepTuple<'py> = (Bound<'py, PyByteArray>, f64, bool, bool, Bound<'py, PyDict>);
type ResetTuple<'py> = (Bound<'py, PyByteArray>, Bound<'py, PyDict>);

/// `env` reset to the episode of `seed`: the observation and its `info`.
fn reset_tuple<'py>(py: Python<'py>, env: &mut Env, seed: u64) -> PyResult<ResetTuple<'py>> {
    let (obs, a_e) = env.reset(seed)?;
    let info = expert_info(py, &a_e)?;
    info.set_item("episode_seed", seed)?;
    Ok((floats(py, &obs), info))
}

type Spaces<'py> = (
    Bound<'py, PyByteArray>,
    Bound<'py, PyByteArray>,
    [f64; 2],
    [f64; 2],
);

/// The observation space's (low, high) as float32 bytes, then the action
/// box's (low, high).
fn spaces<'py>(py: Python<'py>, env: &Env) -> Spaces<'py> {
    let (low, high) = env.layout().bounds();
    let l = env.limits();
    (floats(py, &low), floats(py, &high), l.low, l.high)
}

fn step_tuple<'py>(py: Python<'py>, t: &Transition) -> PyResult<StepTuple<'py>> {
    Ok((
        floats(py, &t.observation),
        t.reward,
        t.terminated,
        t.truncated,
        info(py, t)?,
    ))
}

/// One world (see [`env`]).
#[pyclass(module = "tether_sim._core")]
struct Sim {
    env: Mutex<Env>,
}

impl Sim {
    fn env(&self) -> std::sync::MutexGuard<'_, Env> {
        // A panic inside a step poisons nothing the next reset does not redo.
        self.env.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[pymethods]
impl Sim {
    #[new]
    #[pyo3(signature = (preset="paper", expert="dwa", config_toml=None, config_json=None, map=None, shield=true))]
    fn new(
        preset: &str,
        expert: &str,
        config_toml: Option<&str>,
        config_json: Option<&str>,
        map: Option<&str>,
        shield: bool,
    ) -> PyResult<Sim> {
        let spec = spec(preset, expert, config_toml, config_json, map, shield)?;
        Ok(Sim {
            env: Mutex::new(Env::new(spec)?),
        })
    }

    /// (observation low, observation high, action low, action high).
    fn spaces<'py>(&self, py: Python<'py>) -> Spaces<'py> {
        spaces(py, &self.env())
    }

    /// The step cap (a truncation) and the control period (s).
    fn max_steps(&self) -> usize {
        self.env().config().episode.max_steps
    }

    fn control_period(&self) -> f64 {
        self.env().config().episode.control_period
    }

    fn reset<'py>(&self, py: Python<'py>, seed: u64) -> PyResult<ResetTuple<'py>> {
        reset_tuple(py, &mut self.env(), seed)
    }

    fn step<'py>(&self, py: Python<'py>, v: f64, w: f64) -> PyResult<StepTuple<'py>> {
        let t = py.detach(|| self.env().step([v, w]))?;
        step_tuple(py, &t)
    }

    fn step_expert<'py>(&self, py: Python<'py>) -> PyResult<StepTuple<'py>> {
        let t = py.detach(|| self.env().step_expert())?;
        step_tuple(py, &t)
    }

    /// A planner's command in the current state: ((v, w), valid).
    #[pyo3(signature = (planner=None))]
    fn expert_action(&self, planner: Option<&str>) -> PyResult<((f64, f64), bool)> {
        let kind = planner.map(env::planner_kind).transpose()?;
        let a = self.env().expert_action(kind)?;
        Ok(((a.cmd.v, a.cmd.w), a.ok))
    }

    /// The robot's pose (x, y, theta) and velocity (v, w), true.
    fn state(&self) -> ((f64, f64, f64), (f64, f64)) {
        let e = self.env();
        let r = &e.world().robot;
        ((r.pose.x, r.pose.y, r.pose.theta), (r.vel.v, r.vel.w))
    }

    /// An RGB frame: (bytes, height, width).
    fn render<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyByteArray>, usize, usize)> {
        let c = self.env().render()?;
        Ok((PyByteArray::new(py, &c.rgb), c.height, c.width))
    }
}

/// Worlds stepped together on Rust threads, the GIL released.
#[pyclass(module = "tether_sim._core")]
struct VecSim {
    envs: Mutex<Vec<Env>>,
}

impl VecSim {
    fn envs(&self) -> std::sync::MutexGuard<'_, Vec<Env>> {
        self.envs.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[pymethods]
impl VecSim {
    #[new]
    #[pyo3(signature = (n, preset="paper", expert="dwa", config_toml=None, config_json=None, map=None, shield=true))]
    fn new(
        n: usize,
        preset: &str,
        expert: &str,
        config_toml: Option<&str>,
        config_json: Option<&str>,
        map: Option<&str>,
        shield: bool,
    ) -> PyResult<VecSim> {
        if n == 0 {
            return Err(PyValueError::new_err("a vector environment needs n >= 1"));
        }
        let spec = spec(preset, expert, config_toml, config_json, map, shield)?;
        // One map and its routes for all the worlds.
        let (map, cfg) = spec.load()?;
        let envs = (0..n)
            .map(|_| Env::on(spec.clone(), map.clone(), cfg.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(VecSim {
            envs: Mutex::new(envs),
        })
    }

    fn __len__(&self) -> usize {
        self.envs().len()
    }

    /// Reset world `i` to the episode of `seed`: (observation, info).
    fn reset_one<'py>(&self, py: Python<'py>, i: usize, seed: u64) -> PyResult<ResetTuple<'py>> {
        let mut envs = self.envs();
        let n = envs.len();
        let e = envs
            .get_mut(i)
            .ok_or_else(|| PyValueError::new_err(format!("no world {i} of {n}")))?;
        reset_tuple(py, e, seed)
    }

    /// The worlds' spaces (they share one configuration): as `Sim.spaces`.
    fn spaces<'py>(&self, py: Python<'py>) -> Spaces<'py> {
        spaces(py, &self.envs()[0])
    }

    /// Step every world with its action (`actions`: n (v, w) pairs, or None
    /// for a world to skip): per world, the step's tuple or None. A world's
    /// error is raised for the first world that has one, after all stepped.
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: Vec<Option<(f64, f64)>>,
        expert: bool,
    ) -> PyResult<Vec<Option<StepTuple<'py>>>> {
        let results: Vec<Option<Result<Transition, EnvError>>> = py.detach(|| {
            let mut envs = self.envs();
            if actions.len() != envs.len() {
                return Err(EnvError::Action(format!(
                    "{} actions for {} worlds",
                    actions.len(),
                    envs.len()
                )));
            }
            Ok(envs
                .par_iter_mut()
                .zip(actions.par_iter())
                .map(|(e, a)| {
                    a.map(|(v, w)| {
                        if expert {
                            e.step_expert()
                        } else {
                            e.step([v, w])
                        }
                    })
                })
                .collect())
        })?;
        let mut out = Vec::with_capacity(results.len());
        let mut first_error = None;
        for (i, r) in results.into_iter().enumerate() {
            match r {
                None => out.push(None),
                Some(Ok(t)) => out.push(Some(step_tuple(py, &t)?)),
                Some(Err(e)) => {
                    first_error.get_or_insert((i, e));
                    out.push(None);
                }
            }
        }
        if let Some((i, e)) = first_error {
            let err: PyErr = e.into();
            return Err(PyRuntimeError::new_err(format!("world {i}: {}", err)));
        }
        Ok(out)
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    m.add_class::<VecSim>()?;
    m.add(
        "OBSERVATION_LAYOUT",
        protocol::ObservationLayout::PAPER.describe(),
    )?;
    Ok(())
}
