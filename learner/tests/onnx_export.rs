//! The exported actor runs in onnxruntime (through `ort`, and from Python) and
//! matches candle's forward pass; the graph passes onnx.checker.
//!
//! Needs libonnxruntime: `ORT_DYLIB_PATH`, as `scripts/test.sh` sets it from the
//! project's venv (pip package onnxruntime==1.31.1).

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use learner::agent::{Td3Oe, Td3OeConfig, seeded_init};
use learner::export::{INPUT, OUTPUT, export_actor};
use learner::nets::{Actor, NetConfig};
use ort::session::Session;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;

fn onnxruntime_library() -> PathBuf {
    let path = std::env::var("ORT_DYLIB_PATH").unwrap_or_default();
    assert!(
        !path.is_empty() && std::path::Path::new(&path).exists(),
        "ORT_DYLIB_PATH must name libonnxruntime.so (run the tests with `bash scripts/test.sh`, which installs the \
         onnxruntime wheel into .venv); got {path:?}"
    );
    PathBuf::from(path)
}

/// One onnxruntime environment per process (onnxruntime allows no more), shared
/// with sim_worker's policy runtime.
fn environment() -> &'static ort::environment::Environment {
    onnxruntime_library();
    sim_worker::policy::environment().unwrap()
}

fn trained_like_actor(cfg: &NetConfig, seed: u64) -> Actor {
    let vm = VarMap::new();
    let actor = Actor::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    seeded_init(&vm, seed).unwrap();
    actor
}

fn observations(cfg: &NetConfig, n: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .flat_map(|_| {
            let mut row: Vec<f32> = (0..cfg.history * cfg.beams)
                .map(|_| rng.random_range(0.05..3.5))
                .collect();
            row.extend((0..5).map(|_| rng.random_range(-1.0..1.0f32)));
            row
        })
        .collect()
}

#[test]
fn exported_actor_matches_candle_in_onnxruntime() {
    let cfg = NetConfig::default();
    let actor = trained_like_actor(&cfg, 21);
    let meta = vec![
        ("method".to_string(), "td3oe".to_string()),
        ("eps_max".to_string(), "0.5".to_string()),
    ];
    let bytes = export_actor(&actor, &cfg, &meta).unwrap();

    let n = 16;
    let obs = observations(&cfg, n, 5);
    let expected = actor
        .forward(&Tensor::from_vec(obs.clone(), (n, cfg.obs_dim()), &Device::Cpu).unwrap())
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();

    let env = environment();
    let mut session = Session::builder(env)
        .unwrap()
        .commit_from_memory(&bytes)
        .unwrap();
    let input = ort::value::Tensor::from_array(([n, cfg.obs_dim()], obs.clone())).unwrap();
    let outputs = session.run(ort::inputs![INPUT => input]).unwrap();
    let (shape, got) = outputs[OUTPUT].try_extract_tensor::<f32>().unwrap();
    assert_eq!(
        shape.iter().copied().collect::<Vec<i64>>(),
        vec![n as i64, 2]
    );
    let mut max_diff = 0f32;
    for (i, row) in expected.iter().enumerate() {
        for j in 0..2 {
            max_diff = max_diff.max((row[j] - got[i * 2 + j]).abs());
        }
    }
    eprintln!("max abs difference candle vs onnxruntime over {n} observations: {max_diff:e}");
    assert!(max_diff <= 1e-5, "max |candle - onnxruntime| = {max_diff}");

    // The same file through Python's onnx.checker and onnxruntime.
    let dir = std::env::temp_dir().join(format!("tether-onnx-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = dir.join("actor.onnx");
    std::fs::write(&model, &bytes).unwrap();
    let input_file = dir.join("obs.f32");
    std::fs::write(
        &input_file,
        obs.iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    let python = std::env::var("TETHER_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = format!(
        "import onnx, onnxruntime as ort, numpy as np\n\
         m = onnx.load('{m}'); onnx.checker.check_model(m, full_check=True)\n\
         props = {{p.key: p.value for p in m.metadata_props}}; assert props['method'] == 'td3oe', props\n\
         x = np.fromfile('{x}', dtype=np.float32).reshape({n}, {d})\n\
         y = ort.InferenceSession('{m}').run(['{out}'], {{'{inp}': x}})[0]\n\
         np.save('{y}', y)\n",
        m = model.display(),
        x = input_file.display(),
        n = n,
        d = cfg.obs_dim(),
        out = OUTPUT,
        inp = INPUT,
        y = dir.join("y.npy").display()
    );
    let out = std::process::Command::new(&python)
        .args(["-c", &script])
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "python onnx check failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // .npy: a header then little-endian f32s; compare the tail.
    let npy = std::fs::read(dir.join("y.npy")).unwrap();
    let data: Vec<f32> = npy[npy.len() - n * 2 * 4..]
        .chunks(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    for (a, b) in data.iter().zip(got.iter()) {
        assert_eq!(
            a.to_bits(),
            b.to_bits(),
            "Rust and Python onnxruntime agree bit for bit"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn learner_export_carries_the_certificate_metadata() {
    use learner::agent::{Td3Oe, Td3OeConfig};
    // The paper preset: its card certifies 1.0 (lambda0 0.1 with the authors'
    // mean imitation term), its box the actor's 2 tanh(.).
    let cfg = NetConfig::default();
    let agent = Td3Oe::new(Td3OeConfig::default(), cfg.clone(), 3).unwrap();
    let bytes = agent.export_onnx("td3oe", "dwa", 12345).unwrap();
    let env = environment();
    let session = Session::builder(env)
        .unwrap()
        .commit_from_memory(&bytes)
        .unwrap();
    let meta = session.metadata().unwrap();
    let get = |k: &str| {
        meta.custom(k)
            .unwrap_or_else(|| panic!("metadata {k} missing"))
    };
    assert_eq!(get("method"), "td3oe");
    assert_eq!(get("expert"), "dwa");
    assert_eq!(get("eps_max"), "1");
    assert_eq!(get("g_max"), "10");
    assert_eq!(get("lambda0"), "0.1");
    assert_eq!(get("training_steps"), "12345");
    assert_eq!(get("observation_dim"), cfg.obs_dim().to_string());
    assert!(get("observation_layout").contains("720 beams"));
    assert_eq!(get("action_low"), "-2,-2");
    assert_eq!(session.inputs()[0].name(), INPUT);
    assert_eq!(session.outputs()[0].name(), OUTPUT);
    // Every loader reads the same card back: its layout is the world's.
    let card = protocol::ModelCard::from_metadata(|k| meta.custom(k)).unwrap();
    assert_eq!(
        card.observation,
        Some(sim_worker::world::WorldConfig::default().observation_layout())
    );
    assert_eq!(card.eps_max, Some(1.0));
    assert_eq!(card.lambda0, Some(0.1));
    assert_eq!(card.velocity_box(), Some(([-2.0, -2.0], [2.0, 2.0])));
    // The three numbers agree: the card's radius is the one lambda0 certifies.
    let td3 = Td3OeConfig::default();
    assert_eq!(
        learner::td3oe::deviation_bound(td3.lambda0(), td3.g_max, td3.kappa()),
        card.eps_max.unwrap()
    );

    // tether-v1: 0.5 certified by the same lambda0 under Eq. (4)'s squared
    // norm, the box the robot's velocity limits (what the server projects inside).
    let v1 = Td3Oe::new(Td3OeConfig::tether_v1(), NetConfig::tether_v1(), 3).unwrap();
    let bytes = v1.export_onnx("td3oe", "dwa", 1).unwrap();
    let session = Session::builder(env)
        .unwrap()
        .commit_from_memory(&bytes)
        .unwrap();
    let meta = session.metadata().unwrap();
    let card = protocol::ModelCard::from_metadata(|k| meta.custom(k)).unwrap();
    assert_eq!(card.eps_max, Some(0.5));
    assert_eq!(card.lambda0, Some(0.1));
    let limits = sim_worker::robot::RobotConfig::default().limits();
    assert_eq!(card.velocity_box(), Some((limits.low, limits.high)));
    assert_eq!(limits, protocol::VelocityLimits::PAPER);
}

#[test]
fn residual_and_applr_exports_match_candle() {
    use learner::residual::{ResidualConfig, ResidualSac};
    // The residual reads its critic's features: one shared encoder.
    let cfg = NetConfig::tether_v1();
    let env = environment();
    let n = 8;
    let obs = observations(&cfg, n, 9);
    let pooled: Vec<Vec<f32>> = obs
        .chunks(cfg.obs_dim())
        .map(|o| learner::nets::pool_observation(&cfg, o))
        .collect();

    // Residual: a trained-like (non-zero) mean, inputs obs and expert.
    let sac = ResidualSac::new(
        Td3OeConfig::default(),
        ResidualConfig::default(),
        cfg.clone(),
        11,
    )
    .unwrap();
    seeded_init(&sac.vars, 12).unwrap();
    let experts: Vec<[f32; 2]> = (0..n)
        .map(|i| [0.1 * i as f32, 0.3 - 0.1 * i as f32])
        .collect();
    let bytes = sac.export_onnx("dwa", 77).unwrap();
    let mut s = Session::builder(env)
        .unwrap()
        .commit_from_memory(&bytes)
        .unwrap();
    assert_eq!(
        s.metadata().unwrap().custom("method").as_deref(),
        Some("residual")
    );
    // ||a - a_e||_inf <= rho, so its card certifies sqrt(2) rho in 2-norm.
    let card = {
        let meta = s.metadata().unwrap();
        protocol::ModelCard::from_metadata(|k| meta.custom(k)).unwrap()
    };
    assert_eq!(card.rho, Some(0.5));
    assert_eq!(card.eps_max, Some(std::f64::consts::SQRT_2 * 0.5));
    let x = ort::value::Tensor::from_array(([n, cfg.obs_dim()], obs.clone())).unwrap();
    let e = ort::value::Tensor::from_array((
        [n, 2usize],
        experts.iter().flatten().copied().collect::<Vec<f32>>(),
    ))
    .unwrap();
    let out = s.run(ort::inputs![INPUT => x, "expert" => e]).unwrap();
    let (_, got) = out[OUTPUT].try_extract_tensor::<f32>().unwrap();
    let mut max_diff = 0f32;
    for i in 0..n {
        let want = sac.act_pooled(&pooled[i], experts[i], None).unwrap();
        for j in 0..2 {
            max_diff = max_diff.max((want[j] - got[2 * i + j]).abs());
            assert!((got[2 * i + j] - experts[i][j]).abs() <= 0.5 + 1e-6);
        }
    }
    assert!(max_diff <= 1e-5, "residual max diff {max_diff}");

    // APPLR: 8 parameters of DWA or of TEB out, within their ranges, the
    // card saying which.
    use planners::PlannerKind;
    let mut net8 = cfg.clone();
    for (planner, output) in [
        (PlannerKind::Dwa, "dwa_parameters"),
        (PlannerKind::Teb, "teb_parameters"),
    ] {
        net8.action_low = planners::applr::applr_low(planner);
        net8.action_high = planners::applr::applr_high(planner);
        let cfg8 = Td3OeConfig {
            expert_term: false,
            ..Default::default()
        };
        let agent = Td3Oe::new(cfg8, net8.clone(), 13).unwrap();
        let bytes = agent.export_onnx("applr", planner.name(), 5).unwrap();
        let mut s = Session::builder(env)
            .unwrap()
            .commit_from_memory(&bytes)
            .unwrap();
        assert_eq!(
            s.metadata().unwrap().custom("output").as_deref(),
            Some(output)
        );
        let x = ort::value::Tensor::from_array(([n, cfg.obs_dim()], obs.clone())).unwrap();
        let out = s.run(ort::inputs![INPUT => x]).unwrap();
        let (shape, got) = out[OUTPUT].try_extract_tensor::<f32>().unwrap();
        assert_eq!(
            shape.iter().copied().collect::<Vec<i64>>(),
            vec![n as i64, 8]
        );
        for i in 0..n {
            let want = agent.act_pooled(&pooled[i]).unwrap();
            for j in 0..8 {
                assert!((want[j] - got[8 * i + j]).abs() <= 1e-5 * want[j].abs().max(1.0));
                assert!(
                    got[8 * i + j] >= net8.action_low[j] - 1e-6
                        && got[8 * i + j] <= net8.action_high[j] + 1e-6
                );
            }
        }
    }
    // An 8-output actor cannot carry the expert term (it compares commands).
    assert!(Td3Oe::new(Td3OeConfig::default(), net8, 1).is_err());
}

#[test]
fn sim_worker_runs_exported_policies_and_refuses_mismatched_models() {
    use planners::PlannerKind;
    use sim_worker::eval::{Controller, run_episode};
    use sim_worker::policy::{OnnxPolicy, PolicyController};
    use sim_worker::world::{World, WorldConfig};
    // ORT_DYLIB_PATH is what sim_worker's runtime reads too.
    onnxruntime_library();
    let cfg = NetConfig::default();
    let agent = Td3Oe::new(Td3OeConfig::default(), cfg.clone(), 3).unwrap();
    let dir = std::env::temp_dir().join(format!("tether-policy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.onnx");
    std::fs::write(&path, agent.export_onnx("td3oe", "dwa", 1).unwrap()).unwrap();
    let wc = WorldConfig::default();
    let policy = OnnxPolicy::load("rl_oe", &path, wc.observation_layout()).unwrap();
    assert_eq!(policy.card.method, "td3oe");
    let map = std::sync::Arc::new(sim_worker::map::Map::hospital());
    let spec = sim_worker::scenario::EpisodeSpec::random(&map, 3, 4, wc.robot.radius).unwrap();
    let mut world = World::new(map.clone(), wc.clone()).unwrap();
    let mut c = PolicyController::new(&policy, &wc.planners, PlannerKind::Dwa).unwrap();
    let mut reference = PlannerKind::Dwa.build();
    let mut log = sim_worker::eval::EpisodeLog::default();
    let m = run_episode(
        &mut world,
        &spec,
        0,
        &mut c as &mut dyn Controller,
        reference.as_mut(),
        PlannerKind::Dwa,
        &mut log,
        None,
    )
    .unwrap();
    let signals = log.signals;
    assert_eq!(m.method, "rl_oe");
    assert!(m.steps > 0 && !signals.is_empty());
    // The commands executed are the model's (candle gives the same for the first step).
    let first = &signals[0];
    let obs0 = {
        let mut w = World::new(map, wc.clone()).unwrap();
        w.reset(&spec).unwrap().to_vec()
    };
    let pooled = learner::nets::pool_observation(&cfg, &obs0);
    let want = agent.act_pooled(&pooled).unwrap();
    assert!(
        (first.cmd_v - want[0] as f64).abs() < 1e-4 && (first.cmd_w - want[1] as f64).abs() < 1e-4,
        "{first:?} vs {want:?}"
    );

    // A model for another observation size is refused at load, with the reason.
    let small = NetConfig {
        beams: 72,
        sectors: 12,
        ..NetConfig::default()
    };
    let other = Td3Oe::new(Td3OeConfig::default(), small, 1).unwrap();
    let p2 = dir.join("small.onnx");
    std::fs::write(&p2, other.export_onnx("td3oe", "dwa", 1).unwrap()).unwrap();
    let err = OnnxPolicy::load("x", &p2, wc.observation_layout())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains(
            "reads 4 scans of 72 beams to 3.5 m, this world produces 4 scans of 720 beams"
        ),
        "{err}"
    );
    // The card's layout is checked, not only its length: 8 scans of 360 beams
    // are as many values as 4 of 720.
    let same_length = NetConfig {
        beams: 360,
        history: 8,
        ..NetConfig::default()
    };
    assert_eq!(same_length.obs_dim(), wc.observation_dim());
    let other = Td3Oe::new(Td3OeConfig::default(), same_length, 1).unwrap();
    let p4 = dir.join("same_length.onnx");
    std::fs::write(&p4, other.export_onnx("td3oe", "dwa", 1).unwrap()).unwrap();
    let err = OnnxPolicy::load("x", &p4, wc.observation_layout())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("reads 8 scans of 360 beams"), "{err}");
    // Not an ONNX file at all.
    let p3 = dir.join("junk.onnx");
    std::fs::write(&p3, b"not a model").unwrap();
    assert!(OnnxPolicy::load("x", &p3, wc.observation_layout()).is_err());
    let _ = std::fs::remove_dir_all(dir);
}
