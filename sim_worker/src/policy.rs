//! Learned policies exported to ONNX, run through onnxruntime (`ort`,
//! load-dynamic: the library named by `ORT_DYLIB_PATH`), as evaluation
//! controllers beside the classical planners, so every row of Table I comes
//! from the same episode loop.
//!
//! Three kinds of model, told apart by their model card
//! ([`protocol::model_card`], which `server train` writes):
//! - `output = command`, input `obs`: the actor's (v, w) (TD3+OE, TD3);
//! - `output = command`, inputs `obs,expert`: Residual, which needs a_e;
//! - `output = dwa_parameters` / `teb_parameters`: APPLR, whose 8 parameters
//!   drive a DWA or a TEB.

use crate::controller::Controller;
use crate::robot::Twist;
use crate::world::{Observation, World};
use ort::session::Session;
use planners::LocalPlanner;
use planners::applr::{TunedPlanner, parameters, tuned_planner};
use protocol::ObservationLayout;
use protocol::model_card::{INPUT_EXPERT, INPUT_OBSERVATION, OUTPUT_ACTION};
pub use protocol::model_card::{ModelCard, PolicyOutput};
use std::path::Path;
use std::sync::{Arc, OnceLock};

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(
        "ORT_DYLIB_PATH must name libonnxruntime.so (bash scripts/test.sh installs the onnxruntime wheel into .venv: \
         .venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.*); {0}"
    )]
    Runtime(RuntimeUnavailable),
    #[error("model {path}: {message}")]
    Model { path: String, message: String },
}

/// Why onnxruntime could not be loaded (kept for every later caller).
#[derive(Debug, Clone, thiserror::Error)]
#[error("{0}")]
pub struct RuntimeUnavailable(String);

/// Why an inference gave no output.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error("observation has {got} values, the model takes {per_row} per row ({rows} rows)")]
    Shape {
        got: usize,
        per_row: usize,
        rows: usize,
    },
    #[error("the model gave {values} values for {rows} requests")]
    Outputs { values: usize, rows: usize },
    #[error(transparent)]
    Ort(#[from] ort::Error),
}

static ENVIRONMENT: OnceLock<Result<ort::environment::Environment, RuntimeUnavailable>> =
    OnceLock::new();

/// The process-wide onnxruntime environment.
pub fn environment() -> Result<&'static ort::environment::Environment, PolicyError> {
    ENVIRONMENT
        .get_or_init(|| {
            let fail = RuntimeUnavailable;
            let path = std::env::var("ORT_DYLIB_PATH")
                .map_err(|_| fail("ORT_DYLIB_PATH is not set".into()))?;
            if !Path::new(&path).exists() {
                return Err(fail(format!("{path} does not exist")));
            }
            ort::init_from(&path)
                .map_err(|e| fail(e.to_string()))?
                .build()
                .map_err(|e| fail(e.to_string()))
        })
        .as_ref()
        .map_err(|e| PolicyError::Runtime(e.clone()))
}

/// A loaded, validated model file; cheap to clone, one session per controller.
#[derive(Clone)]
pub struct OnnxPolicy {
    pub name: String,
    pub path: String,
    bytes: Arc<Vec<u8>>,
    /// What the model says about itself.
    pub card: ModelCard,
    /// The graph takes a_e as its second input (Residual).
    pub wants_expert: bool,
    /// The planner the model was trained against (the card's `expert`).
    pub expert: Option<planners::PlannerKind>,
    pub obs_dim: usize,
}

impl OnnxPolicy {
    /// Load `path`, check its card against the observation `layout` it will
    /// be given, and that one inference on a zero observation gives an
    /// output of the declared size.
    pub fn load(
        name: &str,
        path: &Path,
        layout: ObservationLayout,
    ) -> Result<OnnxPolicy, PolicyError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| PolicyError::Model {
            path: p.clone(),
            message: e.to_string(),
        })?;
        Self::from_bytes(name, &p, bytes, layout)
    }

    /// As [`OnnxPolicy::load`], for model bytes that arrived over the network;
    /// `origin` names them in errors.
    pub fn from_bytes(
        name: &str,
        origin: &str,
        bytes: Vec<u8>,
        layout: ObservationLayout,
    ) -> Result<OnnxPolicy, PolicyError> {
        let obs_dim = layout.dim();
        let p = origin.to_string();
        let bad = |m: String| PolicyError::Model {
            path: p.clone(),
            message: m,
        };
        let session = new_session(&bytes, &p)?;
        let meta = session.metadata().map_err(|e| bad(e.to_string()))?;
        let card = ModelCard::from_metadata(|k| meta.custom(k)).map_err(|e| bad(e.to_string()))?;
        drop(meta);
        if let Some(l) = card.observation
            && l != layout
        {
            return Err(bad(format!(
                "reads {} scans of {} beams to {} m, this world produces {} scans of {} beams to {} m",
                l.history, l.beams, l.range_max, layout.history, layout.beams, layout.range_max
            )));
        }
        if let Some(d) = card.observation_len()
            && d != obs_dim
        {
            return Err(bad(format!(
                "expects observations of {d} values, this world produces {obs_dim}"
            )));
        }
        let names: Vec<String> = session
            .inputs()
            .iter()
            .map(|i| i.name().to_string())
            .collect();
        let wants_expert = match names.as_slice() {
            [a] if a == INPUT_OBSERVATION => false,
            [a, b] if a == INPUT_OBSERVATION && b == INPUT_EXPERT => true,
            other => return Err(bad(format!("unexpected inputs {other:?}"))),
        };
        let expert = match card.expert.as_deref() {
            Some("dwa") => Some(planners::PlannerKind::Dwa),
            Some("teb") => Some(planners::PlannerKind::Teb),
            _ => None,
        };
        let output = card.output;
        let policy = OnnxPolicy {
            name: name.to_string(),
            path: p.clone(),
            bytes: Arc::new(bytes),
            card,
            wants_expert,
            expert,
            obs_dim,
        };
        let mut s = PolicySession {
            policy: policy.clone(),
            session,
        };
        let out = s
            .infer(&vec![0.0; obs_dim], [0.0, 0.0])
            .map_err(|e| bad(e.to_string()))?;
        let want = tuned_planner(output).map_or(2, |k| parameters(k).len());
        if out.len() != want {
            return Err(bad(format!(
                "outputs {} values per observation, a {output:?} model must give {want}",
                out.len()
            )));
        }
        Ok(policy)
    }

    pub fn session(&self) -> Result<PolicySession, PolicyError> {
        let session = new_session(&self.bytes, &self.path)?;
        Ok(PolicySession {
            policy: self.clone(),
            session,
        })
    }
}

fn new_session(bytes: &[u8], origin: &str) -> Result<Session, PolicyError> {
    let env = environment()?;
    let bad = |e: ort::Error| PolicyError::Model {
        path: origin.to_string(),
        message: e.to_string(),
    };
    Session::builder(env)
        .map_err(bad)?
        // Episodes already run in parallel: one thread per session.
        .with_intra_threads(1)
        .map_err(|e| bad(e.into()))?
        .commit_from_memory(bytes)
        .map_err(bad)
}

pub struct PolicySession {
    pub policy: OnnxPolicy,
    session: Session,
}

impl PolicySession {
    /// One observation (flat, [`Observation::to_vec`] layout) -> the model's output.
    pub fn infer(&mut self, obs: &[f32], expert: [f32; 2]) -> Result<Vec<f32>, InferError> {
        self.infer_batch(obs, &[expert])
    }

    /// `n = experts.len()` observations, concatenated, in one run -> n outputs, concatenated.
    pub fn infer_batch(
        &mut self,
        obs: &[f32],
        experts: &[[f32; 2]],
    ) -> Result<Vec<f32>, InferError> {
        let n = experts.len();
        if n == 0 || obs.len() != n * self.policy.obs_dim {
            return Err(InferError::Shape {
                got: obs.len(),
                per_row: self.policy.obs_dim,
                rows: n,
            });
        }
        // Views of the caller's buffers: onnxruntime reads them in place.
        let x = ort::value::TensorRef::from_array_view(([n, self.policy.obs_dim], obs))?;
        let outputs = if self.policy.wants_expert {
            let e = ort::value::TensorRef::from_array_view(([n, 2usize], experts.as_flattened()))?;
            self.session
                .run(ort::inputs![INPUT_OBSERVATION => x, INPUT_EXPERT => e])?
        } else {
            self.session.run(ort::inputs![INPUT_OBSERVATION => x])?
        };
        let (_, v) = outputs[OUTPUT_ACTION].try_extract_tensor::<f32>()?;
        Ok(v.to_vec())
    }
}

/// A learned policy driving the robot in evaluation.
pub struct PolicyController {
    session: PolicySession,
    /// APPLR's planner, run with the parameters the policy outputs.
    tuned: Option<TunedPlanner>,
    /// For a Residual model built on another planner than the evaluation's
    /// reference: that planner, run here for the model's a_e input.
    own_expert: Option<Box<dyn LocalPlanner>>,
}

impl PolicyController {
    pub fn new(
        policy: &OnnxPolicy,
        planners: &planners::PlannerParams,
        reference: planners::PlannerKind,
    ) -> Result<Self, PolicyError> {
        let own_expert = match policy.expert {
            Some(k) if policy.wants_expert && k != reference => Some(k.build_with(planners)),
            _ => None,
        };
        Ok(PolicyController {
            session: policy.session()?,
            tuned: tuned_planner(policy.card.output).map(|k| TunedPlanner::new(k, planners)),
            own_expert,
        })
    }
}

impl Controller for PolicyController {
    fn name(&self) -> String {
        self.session.policy.name.clone()
    }

    fn reset(&mut self) {
        if let Some(t) = self.tuned.as_mut() {
            t.reset();
        }
        if let Some(e) = self.own_expert.as_mut() {
            e.reset();
        }
    }

    fn act(&mut self, world: &World, obs: &Observation, expert: Twist) -> Twist {
        let expert = match self.own_expert.as_mut() {
            Some(e) => e.plan(&world.planner_input()).cmd,
            None => expert,
        };
        let out = match self
            .session
            .infer(obs.as_slice(), [expert.v as f32, expert.w as f32])
        {
            Ok(v) if v.iter().all(|x| x.is_finite()) => v,
            // A failed or non-finite inference falls back to the expert, as the
            // server does; evaluation records the command it executed.
            _ => return expert,
        };
        match self.tuned.as_mut() {
            Some(t) => t.plan_with(&out, &world.planner_input()).cmd,
            // The command the robot executes: an actor whose box is wider than
            // the robot's (the paper's 2 tanh(.)) is clipped as the base clips it,
            // so the similarity and the trace record what was driven.
            None => world
                .cfg
                .robot
                .clamp(Twist::new(out[0] as f64, out[1] as f64)),
        }
    }
}
