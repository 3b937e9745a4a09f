//! The model card: what an exported policy says about itself, stored as the
//! ONNX model's `metadata_props`. The learner writes it; the server, the
//! evaluation and the sim workers read it, and nothing else defines its keys.
//!
//! | key | value |
//! |---|---|
//! | `method` | `td3oe`, `td3`, `residual`, `applr` |
//! | `expert` | the planner trained against: `dwa`, `teb` |
//! | `eps_max` | the certified trust-region radius (absent: no certificate) |
//! | `observation_layout` | [`ObservationLayout::describe`] |
//! | `observation_dim` | the flat observation's length |
//! | `action_low`, `action_high` | the action box, comma-separated |
//! | `training_steps`, `updates` | how far the policy was trained |
//! | `g_max`, `lambda0` | TD3+OE's Lipschitz bound and weight cap |
//! | `rho` | Residual RL's residual radius |
//! | `inputs` | the graph's inputs: `obs`, or `obs,expert` |
//! | `output` | `command` (v, w), or `dwa_parameters` / `teb_parameters` (APPLR's 8 of that planner) |

use crate::observation::ObservationLayout;

/// What a policy's output is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyOutput {
    /// A velocity command (v, w).
    Command,
    /// The parameters of a DWA that then plans the command (APPLR).
    DwaParameters,
    /// The parameters of a TEB that then plans the command (APPLR on TEB).
    TebParameters,
}

impl PolicyOutput {
    pub fn name(self) -> &'static str {
        match self {
            PolicyOutput::Command => "command",
            PolicyOutput::DwaParameters => "dwa_parameters",
            PolicyOutput::TebParameters => "teb_parameters",
        }
    }
}

/// The graph's input and output names.
pub const INPUT_OBSERVATION: &str = "obs";
pub const INPUT_EXPERT: &str = "expert";
pub const OUTPUT_ACTION: &str = "action";

#[derive(Debug, Clone, PartialEq)]
pub struct ModelCard {
    pub method: String,
    pub expert: Option<String>,
    pub eps_max: Option<f64>,
    pub observation: Option<ObservationLayout>,
    pub observation_dim: Option<usize>,
    pub action_low: Option<Vec<f64>>,
    pub action_high: Option<Vec<f64>>,
    pub training_steps: Option<u64>,
    pub updates: Option<u64>,
    pub g_max: Option<f64>,
    pub lambda0: Option<f64>,
    pub rho: Option<f64>,
    /// Empty when the card does not say.
    pub inputs: Vec<String>,
    pub output: PolicyOutput,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CardError {
    #[error("model card: {key} = {value:?} is not {expected}")]
    Value {
        key: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("model card: observation_dim {dim} does not match its layout ({layout} values)")]
    Dimension { dim: usize, layout: usize },
    #[error("model card: action_low and action_high differ in length")]
    ActionBox,
}

/// A number of an f32 network parameter (an action bound) as the shortest
/// decimal that prints it, read as f64: what the card states and what a
/// server projects onto (f32 -0.2 is -0.2 here, not -0.20000000298).
pub fn decimal_of_f32(x: f32) -> f64 {
    x.to_string().parse().expect("an f32 prints as a number")
}

fn join(v: &[f64]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

impl ModelCard {
    /// A card with only its method and output; the rest unknown.
    pub fn new(method: &str, output: PolicyOutput) -> ModelCard {
        ModelCard {
            method: method.to_string(),
            expert: None,
            eps_max: None,
            observation: None,
            observation_dim: None,
            action_low: None,
            action_high: None,
            training_steps: None,
            updates: None,
            g_max: None,
            lambda0: None,
            rho: None,
            inputs: Vec::new(),
            output,
        }
    }

    /// The card as ONNX metadata, in this order.
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let mut m: Vec<(&str, String)> = vec![("method", self.method.clone())];
        let mut opt = |k: &'static str, v: Option<String>| {
            if let Some(v) = v {
                m.push((k, v));
            }
        };
        opt("expert", self.expert.clone());
        opt("eps_max", self.eps_max.map(|x| x.to_string()));
        opt("observation_layout", self.observation.map(|l| l.describe()));
        opt(
            "observation_dim",
            self.observation_dim
                .or(self.observation.map(|l| l.dim()))
                .map(|d| d.to_string()),
        );
        opt("action_low", self.action_low.as_deref().map(join));
        opt("action_high", self.action_high.as_deref().map(join));
        opt("training_steps", self.training_steps.map(|x| x.to_string()));
        opt("updates", self.updates.map(|x| x.to_string()));
        opt("g_max", self.g_max.map(|x| x.to_string()));
        opt("lambda0", self.lambda0.map(|x| x.to_string()));
        opt("rho", self.rho.map(|x| x.to_string()));
        opt(
            "inputs",
            (!self.inputs.is_empty()).then(|| self.inputs.join(",")),
        );
        m.push(("output", self.output.name().to_string()));
        m.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
    }

    /// Reads a card from metadata (`get(key)` is the value stored under key).
    /// A model without a `method` is `unknown`, without an `output` a command
    /// policy; a value that is there but malformed is an error.
    pub fn from_metadata(get: impl Fn(&str) -> Option<String>) -> Result<ModelCard, CardError> {
        fn parse<T: std::str::FromStr>(
            get: &impl Fn(&str) -> Option<String>,
            key: &'static str,
            expected: &'static str,
        ) -> Result<Option<T>, CardError> {
            get(key)
                .map(|v| {
                    v.trim().parse().map_err(|_| CardError::Value {
                        key,
                        value: v.clone(),
                        expected,
                    })
                })
                .transpose()
        }
        fn list(
            get: &impl Fn(&str) -> Option<String>,
            key: &'static str,
        ) -> Result<Option<Vec<f64>>, CardError> {
            get(key)
                .map(|v| {
                    v.split(',')
                        .map(|x| x.trim().parse::<f64>())
                        .collect::<Result<Vec<f64>, _>>()
                        .ok()
                        .filter(|l| l.iter().all(|x| x.is_finite()))
                        .ok_or(CardError::Value {
                            key,
                            value: v.clone(),
                            expected: "a comma-separated list of finite numbers",
                        })
                })
                .transpose()
        }
        let output = match get("output").as_deref() {
            None | Some("command") => PolicyOutput::Command,
            Some("dwa_parameters") => PolicyOutput::DwaParameters,
            Some("teb_parameters") => PolicyOutput::TebParameters,
            Some(other) => {
                return Err(CardError::Value {
                    key: "output",
                    value: other.to_string(),
                    expected: "command, dwa_parameters or teb_parameters",
                });
            }
        };
        let observation = match get("observation_layout") {
            None => None,
            Some(text) => Some(ObservationLayout::from_description(&text).ok_or(
                CardError::Value {
                    key: "observation_layout",
                    value: text.clone(),
                    expected: "an observation layout",
                },
            )?),
        };
        let observation_dim: Option<usize> = parse(&get, "observation_dim", "a length")?;
        if let (Some(dim), Some(l)) = (observation_dim, observation)
            && dim != l.dim()
        {
            return Err(CardError::Dimension {
                dim,
                layout: l.dim(),
            });
        }
        let positive = |key: &'static str| -> Result<Option<f64>, CardError> {
            match parse::<f64>(&get, key, "a positive number")? {
                Some(x) if !(x.is_finite() && x > 0.0) => Err(CardError::Value {
                    key,
                    value: x.to_string(),
                    expected: "a positive number",
                }),
                x => Ok(x),
            }
        };
        let card = ModelCard {
            method: get("method").unwrap_or_else(|| "unknown".into()),
            expert: get("expert"),
            eps_max: positive("eps_max")?,
            observation,
            observation_dim,
            action_low: list(&get, "action_low")?,
            action_high: list(&get, "action_high")?,
            training_steps: parse(&get, "training_steps", "a step count")?,
            updates: parse(&get, "updates", "an update count")?,
            g_max: positive("g_max")?,
            lambda0: positive("lambda0")?,
            rho: positive("rho")?,
            inputs: get("inputs")
                .map(|v| v.split(',').map(|s| s.trim().to_string()).collect())
                .unwrap_or_default(),
            output,
        };
        if let (Some(l), Some(h)) = (&card.action_low, &card.action_high)
            && l.len() != h.len()
        {
            return Err(CardError::ActionBox);
        }
        Ok(card)
    }

    /// The observation length the model takes, if the card says.
    pub fn observation_len(&self) -> Option<usize> {
        self.observation.map(|l| l.dim()).or(self.observation_dim)
    }

    /// The action box as (v, w) bounds, if the card has a 2-dimensional one.
    pub fn velocity_box(&self) -> Option<([f64; 2], [f64; 2])> {
        match (self.action_low.as_deref(), self.action_high.as_deref()) {
            (Some(&[a, b]), Some(&[c, d])) => Some(([a, b], [c, d])),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn td3oe_card() -> ModelCard {
        ModelCard {
            expert: Some("dwa".into()),
            eps_max: Some(0.5),
            observation: Some(ObservationLayout::PAPER),
            action_low: Some(vec![decimal_of_f32(-0.2), decimal_of_f32(-1.5)]),
            action_high: Some(vec![decimal_of_f32(1.0), decimal_of_f32(1.5)]),
            training_steps: Some(100_000),
            updates: Some(95_000),
            g_max: Some(10.0),
            lambda0: Some(0.1),
            inputs: vec![INPUT_OBSERVATION.into()],
            ..ModelCard::new("td3oe", PolicyOutput::Command)
        }
    }

    fn read(meta: &[(String, String)]) -> Result<ModelCard, CardError> {
        let m: HashMap<String, String> = meta.iter().cloned().collect();
        ModelCard::from_metadata(|k| m.get(k).cloned())
    }

    #[test]
    fn a_card_round_trips_through_metadata_in_its_key_order() {
        let card = td3oe_card();
        let meta = card.to_metadata();
        let keys: Vec<&str> = meta.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(
            keys,
            [
                "method",
                "expert",
                "eps_max",
                "observation_layout",
                "observation_dim",
                "action_low",
                "action_high",
                "training_steps",
                "updates",
                "g_max",
                "lambda0",
                "inputs",
                "output"
            ]
        );
        assert_eq!(meta[5].1, "-0.2,-1.5", "f32 bounds print as their decimals");
        let mut back = read(&meta).unwrap();
        assert_eq!(back.observation_dim, Some(2885));
        back.observation_dim = None;
        assert_eq!(back, card);
        assert_eq!(back.velocity_box(), Some(([-0.2, -1.5], [1.0, 1.5])));
    }

    #[test]
    fn an_empty_card_is_an_unknown_command_policy() {
        let c = read(&[]).unwrap();
        assert_eq!(
            (c.method.as_str(), c.output),
            ("unknown", PolicyOutput::Command)
        );
        assert_eq!(c.eps_max, None);
    }

    #[test]
    fn malformed_values_are_refused_by_name() {
        let base = td3oe_card().to_metadata();
        for (key, value, says) in [
            ("eps_max", "abc", "eps_max"),
            ("eps_max", "-0.5", "positive"),
            (
                "output",
                "torque",
                "command, dwa_parameters or teb_parameters",
            ),
            ("observation_dim", "12", "does not match"),
            ("action_low", "0,x", "action_low"),
            ("action_high", "1,2,3", "differ in length"),
            ("observation_layout", "720 beams", "observation_layout"),
        ] {
            let meta: Vec<(String, String)> = base
                .iter()
                .map(|(k, v)| {
                    (
                        k.clone(),
                        if k == key {
                            value.to_string()
                        } else {
                            v.clone()
                        },
                    )
                })
                .collect();
            let e = read(&meta).unwrap_err().to_string();
            assert!(e.contains(says), "{key}={value}: {e}");
        }
    }
}
