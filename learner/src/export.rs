//! ONNX export of a trained actor, written from Rust with standard ONNX ops only
//! (opset 17): observation [N, H*beams + 5] in, action [N, 2] out. The sector
//! min-pool, the unfolded convolutions, the GRU (ONNX's GRU operator), the
//! embeddings and the tanh-scaled head are spelled out node by node, so the file
//! runs in onnxruntime from Rust (`ort`) or Python unchanged.
//!
//! The protobuf messages come from the `onnx-protobuf` crate (generated code, no
//! `protoc` needed at build time).

use super::nets::{Actor, Encoder, NetConfig};
use candle_core::Tensor;
use onnx_protobuf::{
    AttributeProto, GraphProto, Message, ModelProto, NodeProto, OperatorSetIdProto,
    StringStringEntryProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto,
};
use planners::PlannerKind;
use planners::applr;
use protocol::model_card::{ModelCard, PolicyOutput, decimal_of_f32};

pub const OPSET: i64 = 17;
/// The graph's inputs and output (the model card names them).
pub use protocol::model_card::{
    INPUT_EXPERT as EXPERT_INPUT, INPUT_OBSERVATION as INPUT, OUTPUT_ACTION as OUTPUT,
};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("cannot encode the ONNX model: {0}")]
    Encode(String),
}

/// Builder of one graph: nodes, initializers, fresh names.
struct Graph {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
    next: usize,
}

fn attr_int(name: &str, v: i64) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.into();
    a.type_ = AttributeType::INT.into();
    a.i = v;
    a
}

fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.into();
    a.type_ = AttributeType::INTS.into();
    a.ints = v.to_vec();
    a
}

impl Graph {
    fn new() -> Graph {
        Graph {
            nodes: Vec::new(),
            inits: Vec::new(),
            next: 0,
        }
    }

    fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        attrs: Vec<AttributeProto>,
        hint: &str,
    ) -> String {
        let out = self.fresh(hint);
        let mut n = NodeProto::new();
        n.op_type = op.into();
        n.name = format!("{op}_{}", self.next);
        n.input = inputs.iter().map(|s| s.to_string()).collect();
        n.output = vec![out.clone()];
        n.attribute = attrs;
        self.nodes.push(n);
        out
    }

    fn f32_init(&mut self, hint: &str, dims: &[usize], data: &[f32]) -> String {
        let name = self.fresh(hint);
        let mut t = TensorProto::new();
        t.name = name.clone();
        t.data_type = DataType::FLOAT as i32;
        t.dims = dims.iter().map(|d| *d as i64).collect();
        t.raw_data = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.inits.push(t);
        name
    }

    fn i64_init(&mut self, hint: &str, data: &[i64]) -> String {
        let name = self.fresh(hint);
        let mut t = TensorProto::new();
        t.name = name.clone();
        t.data_type = DataType::INT64 as i32;
        t.dims = vec![data.len() as i64];
        t.raw_data = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.inits.push(t);
        name
    }

    fn tensor_init(&mut self, hint: &str, t: &Tensor) -> Result<String, ExportError> {
        let dims = t.dims().to_vec();
        let data = t.flatten_all()?.to_vec1::<f32>()?;
        Ok(self.f32_init(hint, &dims, &data))
    }

    /// Slice x[:, start..end] along axis 1.
    fn slice1(&mut self, x: &str, start: usize, end: usize) -> String {
        let s = self.i64_init("start", &[start as i64]);
        let e = self.i64_init("end", &[end as i64]);
        let a = self.i64_init("axis", &[1]);
        self.node("Slice", &[x, &s, &e, &a], vec![], "slice")
    }

    fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.i64_init("shape", shape);
        self.node("Reshape", &[x, &s], vec![], "reshape")
    }

    /// y = x W^T + b, as torch/candle's Linear (Gemm with transB = 1).
    fn linear(
        &mut self,
        x: &str,
        l: &candle_nn::Linear,
        hint: &str,
    ) -> Result<String, ExportError> {
        let w = self.tensor_init(&format!("{hint}_w"), l.weight())?;
        let b = l.bias().expect("Tether's linear layers have biases");
        let b = self.tensor_init(&format!("{hint}_b"), b)?;
        Ok(self.node("Gemm", &[x, &w, &b], vec![attr_int("transB", 1)], hint))
    }

    fn relu(&mut self, x: &str) -> String {
        self.node("Relu", &[x], vec![], "relu")
    }
}

fn value_info(name: &str, dims: &[Option<i64>], batch: &str) -> ValueInfoProto {
    let mut shape = TensorShapeProto::new();
    for d in dims {
        let mut dim = tensor_shape_proto::Dimension::new();
        dim.value = Some(match d {
            Some(v) => tensor_shape_proto::dimension::Value::DimValue(*v),
            None => tensor_shape_proto::dimension::Value::DimParam(batch.into()),
        });
        shape.dim.push(dim);
    }
    let mut tt = type_proto::Tensor::new();
    tt.elem_type = DataType::FLOAT as i32;
    tt.shape = Some(shape).into();
    let mut tp = TypeProto::new();
    tp.value = Some(type_proto::Value::TensorType(tt));
    let mut vi = ValueInfoProto::new();
    vi.name = name.into();
    vi.type_ = Some(tp).into();
    vi
}

/// The encoder's graph from the observation input to [h_t, embeddings]; returns
/// the name of the features value [N, F].
fn encoder_graph(g: &mut Graph, enc: &Encoder, cfg: &NetConfig) -> Result<String, ExportError> {
    let h = cfg.history as i64;
    let n_scan = cfg.history * cfg.beams;
    let [c1, c2] = cfg.conv_channels;

    // Split the observation.
    let scans = g.slice1(INPUT, 0, n_scan); // [N, H*beams]
    let vel = g.slice1(INPUT, n_scan, n_scan + 2); // [N, 2]
    let wp = g.slice1(INPUT, n_scan + 2, n_scan + 5); // [N, 3]

    // Sector min-pool, scaled to [0, 1]: [N*H, S].
    let x = g.reshape(
        &scans,
        &[-1, cfg.sectors as i64, (cfg.beams / cfg.sectors) as i64],
    );
    let x = g.node(
        "ReduceMin",
        &[&x],
        vec![attr_ints("axes", &[2]), attr_int("keepdims", 0)],
        "pool",
    );
    let scale = g.f32_init("inv_range", &[1], &[1.0 / cfg.max_range]);
    let pooled = g.node("Mul", &[&x, &scale], vec![], "pooled");

    // conv1: Gather windows, Gemm, Relu -> [N*H, L1, c1].
    let (idx1, l1) = enc.unfold_indices(0)?;
    let i1 = g.i64_init("unfold1", &idx1);
    let x = g.node("Gather", &[&pooled, &i1], vec![attr_int("axis", 1)], "win1");
    let x = g.reshape(&x, &[-1, 5]);
    let x = g.linear(&x, enc.conv1(), "conv1")?;
    let x = g.relu(&x);
    let x = g.reshape(&x, &[-1, l1 as i64, c1 as i64]);
    // conv2 -> [N*H, L2*c2].
    let (idx2, l2) = enc.unfold_indices(1)?;
    let i2 = g.i64_init("unfold2", &idx2);
    let x = g.node("Gather", &[&x, &i2], vec![attr_int("axis", 1)], "win2");
    let x = g.reshape(&x, &[-1, 3 * c1 as i64]);
    let x = g.linear(&x, enc.conv2(), "conv2")?;
    let x = g.relu(&x);
    let x = g.reshape(&x, &[-1, (l2 * c2) as i64]);
    let x = g.linear(&x, enc.proj(), "proj")?;
    let x = g.relu(&x);
    let seq = g.reshape(&x, &[-1, h, cfg.scan_features as i64]); // [N, H, F]

    // The GRU as ONNX's one GRU node (a single kernel in onnxruntime, where
    // unrolled it was ~15 nodes per frame, each paying the runtime's per-node
    // cost). candle's GRU is n = tanh(W_in x + b_in + r * (W_hn h + b_hn)),
    // ONNX's `linear_before_reset = 1`; h' = z h + (1 - z) n in both. ONNX
    // orders the gates (z, r, h) where candle has (r, z, n): the weight rows
    // and biases are reordered.
    let (w_ih, w_hh, b_ih, b_hh) = enc.gru_weights()?;
    let hid = cfg.gru_hidden;
    let zrn = |t: &Tensor| -> Result<Vec<f32>, ExportError> {
        let v = t.flatten_all()?.to_vec1::<f32>()?;
        let rows = v.len() / (3 * hid); // values per gate
        let gate = |k: usize| v[k * rows * hid..(k + 1) * rows * hid].to_vec();
        Ok([gate(1), gate(0), gate(2)].concat())
    };
    let features = cfg.scan_features;
    let w = g.f32_init("gru_w", &[1, 3 * hid, features], &zrn(&w_ih)?);
    let r = g.f32_init("gru_r", &[1, 3 * hid, hid], &zrn(&w_hh)?);
    let bias = [zrn(&b_ih)?, zrn(&b_hh)?].concat();
    let bias = g.f32_init("gru_b", &[1, 6 * hid], &bias);
    let seq_t = g.node(
        "Transpose",
        &[&seq],
        vec![attr_ints("perm", &[1, 0, 2])],
        "seq_first",
    ); // [H, N, F]
    let mut gru = NodeProto::new();
    gru.op_type = "GRU".into();
    gru.name = g.fresh("gru");
    gru.input = vec![seq_t, w, r, bias];
    let h_last = g.fresh("gru_h");
    // Y (every step's state) is not needed: only Y_h, the last.
    gru.output = vec![String::new(), h_last.clone()];
    gru.attribute = vec![
        attr_int("hidden_size", hid as i64),
        attr_int("linear_before_reset", 1),
    ];
    g.nodes.push(gru);
    let h_t = g.reshape(&h_last, &[-1, hid as i64]); // [1, N, G] -> [N, G]

    // Embeddings and the head.
    let v = g.linear(&vel, enc.vel(), "vel")?;
    let v = g.relu(&v);
    let w = g.linear(&wp, enc.wp(), "wp")?;
    let w = g.relu(&w);
    Ok(g.node(
        "Concat",
        &[&h_t, &v, &w],
        vec![attr_int("axis", 1)],
        "features",
    ))
}

/// A head: Gemm + Relu, Gemm + Relu, Gemm (no output activation).
fn mlp_graph(g: &mut Graph, x: &str, head: &super::nets::Mlp) -> Result<String, ExportError> {
    let x = g.linear(x, &head.l1, "head1")?;
    let x = g.relu(&x);
    let x = g.linear(&x, &head.l2, "head2")?;
    let x = g.relu(&x);
    g.linear(&x, &head.l3, "head3")
}

/// Export `actor` as an ONNX model; `metadata` become the model's metadata_props.
pub fn export_actor(
    actor: &Actor,
    cfg: &NetConfig,
    metadata: &[(String, String)],
) -> Result<Vec<u8>, ExportError> {
    let mut g = Graph::new();
    let f = encoder_graph(&mut g, &actor.encoder, cfg)?;
    let x = mlp_graph(&mut g, &f, &actor.head)?;
    let t = g.node("Tanh", &[&x], vec![], "tanh");
    // low + (t + 1)/2 * span
    let a_dim = cfg.action_dim();
    let span: Vec<f32> = (0..a_dim)
        .map(|i| (cfg.action_high[i] - cfg.action_low[i]) / 2.0)
        .collect();
    let half_span = g.f32_init("half_span", &[1, a_dim], &span);
    let mid: Vec<f32> = (0..a_dim).map(|i| cfg.action_low[i] + span[i]).collect();
    let mid = g.f32_init("mid", &[1, a_dim], &mid);
    let scaled = g.node("Mul", &[&t, &half_span], vec![], "scaled");
    let mut last = NodeProto::new();
    last.op_type = "Add".into();
    last.name = "action_out".into();
    last.input = vec![scaled, mid];
    last.output = vec![OUTPUT.into()];
    g.nodes.push(last);

    let inputs = vec![value_info(
        INPUT,
        &[None, Some(cfg.obs_dim() as i64)],
        "batch",
    )];
    finish_model(g, inputs, cfg.action_dim(), metadata)
}

/// Export the Residual policy's deterministic action clip(a_e + rho tanh(mu(s, a_e)))
/// (paper Eq. 7, 9 at the mean): inputs `observation` and `expert` [N, 2].
pub fn export_residual(
    encoder: &Encoder,
    head: &super::nets::Mlp,
    rho: f64,
    cfg: &NetConfig,
    metadata: &[(String, String)],
) -> Result<Vec<u8>, ExportError> {
    let mut g = Graph::new();
    let f = encoder_graph(&mut g, encoder, cfg)?;
    let x = g.node(
        "Concat",
        &[&f, EXPERT_INPUT],
        vec![attr_int("axis", 1)],
        "with_expert",
    );
    let x = mlp_graph(&mut g, &x, head)?;
    let mu = g.slice1(&x, 0, 2);
    let t = g.node("Tanh", &[&mu], vec![], "tanh");
    let rho_c = g.f32_init("rho", &[1], &[rho as f32]);
    let r = g.node("Mul", &[&t, &rho_c], vec![], "residual");
    let a = g.node("Add", &[EXPERT_INPUT, &r], vec![], "composed");
    let low = g.f32_init("low", &[1, 2], &cfg.action_low);
    let high = g.f32_init("high", &[1, 2], &cfg.action_high);
    let a = g.node("Max", &[&a, &low], vec![], "clip_low");
    let mut last = NodeProto::new();
    last.op_type = "Min".into();
    last.name = "action_out".into();
    last.input = vec![a, high];
    last.output = vec![OUTPUT.into()];
    g.nodes.push(last);
    let inputs = vec![
        value_info(INPUT, &[None, Some(cfg.obs_dim() as i64)], "batch"),
        value_info(EXPERT_INPUT, &[None, Some(2)], "batch"),
    ];
    finish_model(g, inputs, 2, metadata)
}

fn finish_model(
    g: Graph,
    inputs: Vec<ValueInfoProto>,
    action_dim: usize,
    metadata: &[(String, String)],
) -> Result<Vec<u8>, ExportError> {
    let mut graph = GraphProto::new();
    graph.name = "tether_actor".into();
    graph.node = g.nodes;
    graph.initializer = g.inits;
    graph.input = inputs;
    graph.output = vec![value_info(
        OUTPUT,
        &[None, Some(action_dim as i64)],
        "batch",
    )];
    let mut model = ModelProto::new();
    model.ir_version = 8;
    model.producer_name = "tether".into();
    model.producer_version = env!("CARGO_PKG_VERSION").into();
    let mut opset = OperatorSetIdProto::new();
    opset.domain = String::new();
    opset.version = OPSET;
    model.opset_import = vec![opset];
    model.graph = Some(graph).into();
    model.metadata_props = metadata
        .iter()
        .map(|(k, v)| {
            let mut e = StringStringEntryProto::new();
            e.key = k.clone();
            e.value = v.clone();
            e
        })
        .collect();
    model
        .write_to_bytes()
        .map_err(|e| ExportError::Encode(e.to_string()))
}

/// The card every exported policy carries (the server checks it at load).
fn common_card(
    n: &NetConfig,
    method: &str,
    expert: &str,
    output: PolicyOutput,
    eps_max: f64,
    training_steps: u64,
    updates: usize,
) -> ModelCard {
    let bounds = |v: &[f32]| Some(v.iter().map(|x| decimal_of_f32(*x)).collect());
    ModelCard {
        expert: Some(expert.to_string()),
        eps_max: Some(eps_max),
        observation: Some(n.layout()),
        action_low: bounds(&n.action_low),
        action_high: bounds(&n.action_high),
        training_steps: Some(training_steps),
        updates: Some(updates as u64),
        ..ModelCard::new(method, output)
    }
}

impl super::agent::Td3Oe {
    /// Export the current actor with the metadata the server checks at load:
    /// method, expert, eps_max, g_max, lambda0, observation layout, action limits
    /// and training steps.
    pub fn export_onnx(
        &self,
        method: &str,
        expert: &str,
        training_steps: u64,
    ) -> Result<Vec<u8>, ExportError> {
        let c = &self.cfg;
        let n = &self.net;
        // A policy of more than (v, w) is APPLR's, tuning the expert's parameters.
        let output = if n.action_dim() == 2 {
            PolicyOutput::Command
        } else {
            <PlannerKind as clap::ValueEnum>::from_str(expert, true)
                .map_or(PolicyOutput::DwaParameters, applr::output_for)
        };
        let card = ModelCard {
            g_max: Some(c.g_max),
            lambda0: Some(c.lambda0()),
            inputs: vec![INPUT.to_string()],
            ..common_card(
                n,
                method,
                expert,
                output,
                c.eps_max,
                training_steps,
                self.updates,
            )
        };
        export_actor(&self.actor, n, &card.to_metadata())
    }
}

impl super::residual::ResidualSac {
    /// Export the deterministic Residual policy (inputs: observation and a_e).
    pub fn export_onnx(&self, expert: &str, training_steps: u64) -> Result<Vec<u8>, ExportError> {
        let n = &self.net;
        let card = ModelCard {
            rho: Some(self.rho()),
            inputs: vec![INPUT.to_string(), EXPERT_INPUT.to_string()],
            ..common_card(
                n,
                "residual",
                expert,
                PolicyOutput::Command,
                self.certified_radius(),
                training_steps,
                self.updates,
            )
        };
        export_residual(
            &self.critic.encoder,
            &self.actor.head,
            self.rho(),
            n,
            &card.to_metadata(),
        )
    }
}
