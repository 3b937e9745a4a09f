//! The gradient penalty and the losses, checked against finite differences and
//! against candle's own first-order gradients.

use super::nets::{Actor, Mlp, NetConfig, TwinCritic};
use super::td3oe::*;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

fn small_cfg() -> NetConfig {
    NetConfig {
        beams: 72,
        sectors: 12,
        conv_channels: [4, 4],
        scan_features: 8,
        gru_hidden: 8,
        embed: 4,
        hidden: [16, 16],
        ..NetConfig::tether_v1()
    }
}

/// The 2-norm of every row of x [B, A].
fn row_norms(x: &Tensor) -> Vec<f32> {
    x.sqr()
        .unwrap()
        .sum(1)
        .unwrap()
        .sqrt()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// max |a - b| over all elements.
fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Every element of `x` within `rel` x max|y| of `y` (max|y| at least 1e-3).
fn assert_close_to(what: &str, x: &Tensor, y: &Tensor, rel: f32) {
    let x = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(x.len(), y.len(), "{what}: lengths");
    let scale = y.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
    for (p, q) in x.iter().zip(&y) {
        assert!((p - q).abs() <= rel * scale, "{what}: {p} vs {q}");
    }
}

/// Seeded uniform values in [lo, hi): tests never use candle's unseeded RNG.
fn seeded(shape: (usize, usize), lo: f32, hi: f32, seed: u64, dev: &Device) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..shape.0 * shape.1)
        .map(|_| rng.random_range(lo..hi))
        .collect();
    Tensor::from_vec(v, shape, dev).unwrap()
}

fn random_obs(cfg: &NetConfig, b: usize, dev: &Device) -> Tensor {
    let scans = seeded((b, cfg.history * cfg.beams), 0.0, 3.5, 41, dev);
    let rest = seeded((b, 5), -1.0, 1.0, 42, dev);
    Tensor::cat(&[&scans, &rest], 1).unwrap()
}

fn varmap_init(vm: &VarMap, seed: u64) {
    crate::agent::seeded_init(vm, seed).unwrap();
}

#[test]
fn mlp_input_gradient_matches_finite_differences_and_autograd() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let mlp = Mlp::new(6, [32, 32], 1, vb).unwrap();
    varmap_init(&vm, 3);
    let x = seeded((5, 6), -1.0, 1.0, 4, &dev);
    let trace = mlp.trace(&x).unwrap();
    let analytic = mlp
        .input_gradient(&trace, 4, 2)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    // candle's first-order gradient with respect to the input.
    let xv = Var::from_tensor(&x).unwrap();
    let grads = mlp
        .forward(xv.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let autograd = grads.get(xv.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
    // Central differences on the last two inputs (the "action").
    let xs = x.to_vec2::<f32>().unwrap();
    let eps = 1e-3f32;
    for b in 0..5 {
        for (k, col) in [4usize, 5].iter().enumerate() {
            assert_eq!(
                analytic[b][k], autograd[b][*col],
                "analytic vs autograd at {b},{col}"
            );
            let mut plus = xs.clone();
            let mut minus = xs.clone();
            plus[b][*col] += eps;
            minus[b][*col] -= eps;
            let f = |v: Vec<Vec<f32>>| {
                mlp.forward(&Tensor::new(v, &dev).unwrap())
                    .unwrap()
                    .to_vec2::<f32>()
                    .unwrap()[b][0]
            };
            let fd = (f(plus) - f(minus)) / (2.0 * eps);
            assert!(
                (fd - analytic[b][k]).abs() < 2e-3,
                "fd {fd} vs {}",
                analytic[b][k]
            );
        }
    }
}

/// The penalty's gradient with respect to a critic weight (a gradient of a
/// gradient) equals the finite difference of the penalty in that weight.
#[test]
fn gradient_penalty_backpropagates_into_the_weights() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let vm = VarMap::new();
    let critic = TwinCritic::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    varmap_init(&vm, 5);
    let obs = random_obs(&cfg, 8, &dev);
    let act = seeded((8, 2), -1.0, 1.0, 6, &dev);
    let feats = critic.features(&obs).unwrap().detach();
    let g_max = 0.0; // every sample active, so the hinge never hides the gradient
    let penalty = |c: &TwinCritic| {
        let e = c.eval_with_gradients(&feats, &act).unwrap();
        gradient_penalty(&e.grad1, &e.grad2, g_max, 1.0, PenaltyOn::TwinMean)
            .unwrap()
            .0
    };
    let p = penalty(&critic);
    let grads = p.backward().unwrap();
    let w = critic.q1.l2.weight();
    let g = grads
        .get(w)
        .expect("penalty reaches q1.l2")
        .to_vec2::<f32>()
        .unwrap();
    let var = {
        let data = vm.data().lock().unwrap();
        data.get("q1.l2.weight").unwrap().clone()
    };
    let w0 = var.as_tensor().to_vec2::<f32>().unwrap();
    let eps = 1e-3f32;
    let mut checked = 0;
    for (i, j) in [(0usize, 0usize), (3, 5), (7, 2), (15, 15)] {
        let mut plus = w0.clone();
        plus[i][j] += eps;
        var.set(&Tensor::new(plus, &dev).unwrap()).unwrap();
        let fp = penalty(&critic).to_scalar::<f32>().unwrap();
        let mut minus = w0.clone();
        minus[i][j] -= eps;
        var.set(&Tensor::new(minus, &dev).unwrap()).unwrap();
        let fm = penalty(&critic).to_scalar::<f32>().unwrap();
        var.set(&Tensor::new(w0.clone(), &dev).unwrap()).unwrap();
        let fd = (fp - fm) / (2.0 * eps);
        let tol = 2e-3 + 2e-2 * fd.abs();
        assert!(
            (fd - g[i][j]).abs() < tol,
            "w[{i}][{j}]: fd {fd} vs backprop {}",
            g[i][j]
        );
        checked += 1;
    }
    assert_eq!(checked, 4);
    // Below g_max nothing is penalised.
    let e = critic.eval_with_gradients(&feats, &act).unwrap();
    let (zero, _) = gradient_penalty(&e.grad1, &e.grad2, 1e6, 1.0, PenaltyOn::TwinMean).unwrap();
    assert_eq!(zero.to_scalar::<f32>().unwrap(), 0.0);
}

#[test]
fn gradient_penalty_formula_on_known_gradients() {
    let dev = Device::Cpu;
    // ||g1|| = 5, ||g2|| = 13 -> mean 9; g_max 4 -> hinge 5 -> 25; second row below g_max.
    let g1 = Tensor::new(&[[3f32, 4.0], [0.0, 1.0]], &dev).unwrap();
    let g2 = Tensor::new(&[[5f32, 12.0], [1.0, 0.0]], &dev).unwrap();
    let (p, norms) = gradient_penalty(&g1, &g2, 4.0, 0.5, PenaltyOn::TwinMean).unwrap();
    assert_eq!(norms.to_vec1::<f32>().unwrap(), vec![9.0, 1.0]);
    assert!((p.to_scalar::<f32>().unwrap() - 0.5 * 25.0 / 2.0).abs() < 1e-5);
    // On Q1 only (the authors' code): ||g1|| = 5 -> hinge 1 -> 1; Q2 ignored.
    let (p, norms) = gradient_penalty(&g1, &g2, 4.0, 0.5, PenaltyOn::Q1).unwrap();
    assert_eq!(norms.to_vec1::<f32>().unwrap(), vec![5.0, 1.0]);
    assert!((p.to_scalar::<f32>().unwrap() - 0.5 * 1.0 / 2.0).abs() < 1e-6);
    let g2_huge = (g2 * 100.0).unwrap();
    let (p2, _) = gradient_penalty(&g1, &g2_huge, 4.0, 0.5, PenaltyOn::Q1).unwrap();
    assert_eq!(
        p.to_scalar::<f32>().unwrap(),
        p2.to_scalar::<f32>().unwrap(),
        "Q2's gradient does not enter the Q1 penalty"
    );
}

/// The paper preset's critic step penalises Q1's action-gradient at the
/// buffer's actions: its penalty, recomputed by hand from Q1's gradient at
/// `b.action`, matches the update's, and moving the batch's actions changes it.
#[test]
fn the_paper_penalty_is_on_q1_at_the_buffer_actions() {
    let net = NetConfig {
        encoders: crate::nets::Encoders::Separate,
        ..small_cfg()
    };
    let cfg = crate::agent::Td3OeConfig {
        g_max: 0.01, // every sample above the cap, so the penalty is never zero
        beta_gp: 1.0,
        ..crate::agent::Td3OeConfig::paper()
    };
    use rand::SeedableRng;
    let mut agent = crate::agent::Td3Oe::new(cfg.clone(), net.clone(), 4).unwrap();
    let buf = agent_support::filled_buffer(&net, 64, 9);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let b = buf.sample(&mut rng, 16, &Device::Cpu).unwrap().unwrap();
    let f = agent.critic.features_pooled(&b.obs).unwrap();
    let e = agent.critic.eval_with_gradients(&f, &b.action).unwrap();
    let norms = row_norms(&e.grad1);
    let by_hand: f64 = norms
        .iter()
        .map(|n| (*n as f64 - cfg.g_max).max(0.0).powi(2))
        .sum::<f64>()
        / norms.len() as f64;
    let stats = agent.update(&b).unwrap();
    assert!(
        (stats.gradient_penalty - by_hand).abs() < 1e-4 * by_hand.max(1e-6),
        "update's penalty {} vs Q1 by hand {by_hand}",
        stats.gradient_penalty
    );
}

/// Eq. (4) on a fixed batch against a hand computation, with both
/// normalisations: the authors' F.mse_loss is half the squared norm for d = 2.
#[test]
fn imitation_term_normalisations_on_a_fixed_batch() {
    let dev = Device::Cpu;
    let q = Tensor::new(&[[1f32], [3.0]], &dev).unwrap();
    let pi = Tensor::new(&[[0.5f32, -1.0], [1.0, 1.0]], &dev).unwrap();
    let ae = Tensor::new(&[[0.0f32, 0.0], [1.0, -1.0]], &dev).unwrap();
    // ||pi - a_e||^2 = 0.25 + 1 = 1.25 and 0 + 4 = 4: squared norm mean 2.625,
    // element mean (F.mse_loss) 5.25 / 4 = 1.3125; rl = -0.1 * mean(1, 3) = -0.2.
    let (loss, imit) = actor_loss(&q, &pi, &ae, 0.1, Imitation::SquaredNorm).unwrap();
    assert!((imit.to_scalar::<f32>().unwrap() - 2.625).abs() < 1e-6);
    assert!((loss.to_scalar::<f32>().unwrap() - 2.425).abs() < 1e-6);
    let (loss, imit) = actor_loss(&q, &pi, &ae, 0.1, Imitation::MeanSquaredError).unwrap();
    assert!((imit.to_scalar::<f32>().unwrap() - 1.3125).abs() < 1e-6);
    assert!((loss.to_scalar::<f32>().unwrap() - 1.1125).abs() < 1e-6);
    assert_eq!(Imitation::MeanSquaredError.kappa(2), 0.5);
}

/// Theorem 1 for each normalisation, on a problem small enough to solve: a
/// fixed critic Q(s, a) = g . a with a known action-gradient g (||g|| = L),
/// and an actor that is a free action per state. Gradient descent on the
/// actor loss converges to the stationary point, whose deviation from a_e is
/// lambda~ L / (2 kappa): exactly the bound, which lambda0 makes eps_max.
#[test]
fn the_certificate_holds_at_a_stationary_point() {
    let dev = Device::Cpu;
    for imitation in [Imitation::SquaredNorm, Imitation::MeanSquaredError] {
        for (eps_max, g_max) in [(0.5, 10.0), (1.0, 10.0), (0.5, 2.0)] {
            let cfg = crate::agent::Td3OeConfig {
                eps_max,
                g_max,
                imitation,
                ..crate::agent::Td3OeConfig::paper()
            };
            let l0 = cfg.lambda0();
            // Q = g . a with ||g|| = g_max (the penalty's cap, L = g_max).
            let dir = [0.6f32, -0.8];
            let g = Tensor::new(&[[dir[0] * g_max as f32, dir[1] * g_max as f32]], &dev).unwrap();
            let ae = Tensor::new(&[[0.3f32, -0.2], [0.1, 0.5], [-0.4, 0.0]], &dev).unwrap();
            let var = candle_core::Var::from_tensor(&ae.zeros_like().unwrap()).unwrap();
            // lambda = alpha / mean|Q| is far above lambda0 here, so lambda~ = lambda0.
            for _ in 0..500 {
                let pi = var.as_tensor();
                let q = pi.broadcast_mul(&g).unwrap().sum_keepdim(1).unwrap(); // [B, 1]
                let (loss, _) = actor_loss(&q, pi, &ae, l0, imitation).unwrap();
                let grads = loss.backward().unwrap();
                let step = (grads.get(pi).unwrap() * 0.5).unwrap();
                var.set(&(pi - step).unwrap()).unwrap();
            }
            let dev_norm = row_norms(&(var.as_tensor() - &ae).unwrap());
            let bound = deviation_bound(l0, g_max, cfg.kappa());
            assert!(
                (bound - eps_max).abs() < 1e-12,
                "lambda0 makes the bound eps_max"
            );
            for d in dev_norm {
                assert!(
                    (d as f64 - eps_max).abs() < 1e-3,
                    "{imitation:?} eps {eps_max} g {g_max}: deviation {d} at the stationary point, bound {bound}"
                );
            }
        }
    }
    // The authors' numbers: lambda_0 = 0.1 with their mean certifies 1.0, not 0.5.
    let authors = crate::agent::Td3OeConfig::paper();
    assert_eq!(authors.lambda0(), 0.1);
    assert_eq!(deviation_bound(0.1, 10.0, authors.kappa()), 1.0);
    assert_eq!(
        deviation_bound(0.1, 10.0, Imitation::SquaredNorm.kappa(2)),
        0.5
    );
}

#[test]
fn lambda_is_capped_at_lambda0() {
    let dev = Device::Cpu;
    let l0 = lambda0(0.5, 10.0, 1.0);
    assert!((l0 - 0.1).abs() < 1e-12);
    // Large |Q|: lambda = 2.5 / 50 = 0.05 < lambda0: uncapped.
    let q = Tensor::new(&[[50f32], [-50.0]], &dev).unwrap();
    let (l, lt) = capped_lambda(&q, 2.5, l0).unwrap();
    assert!((l - 0.05).abs() < 1e-9 && (lt - 0.05).abs() < 1e-9);
    // Small |Q|: lambda = 2.5 / 0.5 = 5 > lambda0: capped.
    let q = Tensor::new(&[[0.5f32], [-0.5]], &dev).unwrap();
    let (l, lt) = capped_lambda(&q, 2.5, l0).unwrap();
    assert!((l - 5.0).abs() < 1e-6);
    assert_eq!(lt, l0);
    // Theorem 1 with L = g_max gives back eps_max.
    assert!((deviation_bound(l0, 10.0, 1.0) - 0.5).abs() < 1e-12);
}

#[test]
fn actor_loss_and_td_target_follow_the_equations() {
    let dev = Device::Cpu;
    let q = Tensor::new(&[[2f32], [4.0]], &dev).unwrap();
    let pi = Tensor::new(&[[1f32, 0.0], [0.0, 0.0]], &dev).unwrap();
    let ae = Tensor::new(&[[0f32, 0.0], [0.0, 2.0]], &dev).unwrap();
    let (loss, imit) = actor_loss(&q, &pi, &ae, 0.1, Imitation::SquaredNorm).unwrap();
    // imitation = mean(1, 4) = 2.5; rl = -0.1 * 3 = -0.3
    assert!((imit.to_scalar::<f32>().unwrap() - 2.5).abs() < 1e-6);
    assert!((loss.to_scalar::<f32>().unwrap() - 2.2).abs() < 1e-6);
    let r = Tensor::new(&[[1f32], [1.0]], &dev).unwrap();
    let done = Tensor::new(&[[0f32], [1.0]], &dev).unwrap();
    let q1 = Tensor::new(&[[10f32], [10.0]], &dev).unwrap();
    let q2 = Tensor::new(&[[8f32], [12.0]], &dev).unwrap();
    let y = td_target(&r, &done, &q1, &q2, 0.95)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    assert!(
        (y[0][0] - (1.0 + 0.95 * 8.0)).abs() < 1e-5,
        "bootstraps with the smaller Q"
    );
    assert_eq!(y[1][0], 1.0, "terminal: no bootstrap");
    let low = Tensor::new(&[[-0.2f32, -1.5]], &dev).unwrap();
    let high = Tensor::new(&[[1.0f32, 1.5]], &dev).unwrap();
    let clip = Tensor::new(&[[0.5f32, 0.75]], &dev).unwrap();
    let pi_next = Tensor::new(&[[0.9f32, 0.0]], &dev).unwrap();
    let noise = Tensor::new(&[[0.3f32, -2.0]], &dev).unwrap();
    let a = smoothed_target_action(&pi_next, &noise, &clip, &low, &high)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    assert_eq!(a[0], vec![1.0, -0.75]);
}

#[test]
fn networks_have_the_documented_shapes() {
    let dev = Device::Cpu;
    let cfg = NetConfig::default();
    cfg.validate().unwrap();
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let actor = Actor::new(&cfg, vb.pp("actor")).unwrap();
    let critic = TwinCritic::new(&cfg, vb.pp("critic")).unwrap();
    varmap_init(&vm, 8);
    let obs = random_obs(&cfg, 3, &dev);
    assert_eq!(obs.dims(), &[3, cfg.obs_dim()]);
    let a = actor.forward(&obs).unwrap();
    assert_eq!(a.dims(), &[3, 2]);
    for row in a.to_vec2::<f32>().unwrap() {
        assert!(row[0] >= cfg.action_low[0] && row[0] <= cfg.action_high[0]);
        assert!(row[1] >= cfg.action_low[1] && row[1] <= cfg.action_high[1]);
    }
    // The paper's networks: an encoder per critic, so (Q1's | Q2's) features.
    let f = critic.features(&obs).unwrap();
    assert_eq!(f.dims(), &[3, 2 * cfg.feature_dim()]);
    let shared = NetConfig::tether_v1();
    let vm2 = VarMap::new();
    let one = TwinCritic::new(&shared, VarBuilder::from_varmap(&vm2, DType::F32, &dev)).unwrap();
    assert_eq!(
        one.features(&obs).unwrap().dims(),
        &[3, shared.feature_dim()]
    );
    let e = critic.eval_with_gradients(&f, &a).unwrap();
    assert_eq!(e.q1.dims(), &[3, 1]);
    assert_eq!(e.grad2.dims(), &[3, 2]);
    assert!(
        NetConfig {
            sectors: 7,
            ..NetConfig::default()
        }
        .validate()
        .is_err()
    );
}

/// The hand-written layers against candle_nn's: `dense` is `Linear::forward`, and
/// the encoder's GRU is `candle_nn::GRU` (PyTorch's equations) on the same weights,
/// values and gradients.
#[test]
fn dense_and_gru_equal_candle_nn_layers() {
    use crate::nets::{Encoder, dense};
    use candle_core::Module;
    use candle_nn::rnn::{GRUConfig, RNN};
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let enc = Encoder::new(&cfg, vb.pp("enc")).unwrap();
    // Built on the encoder's variables (same names): the same weights.
    let reference = candle_nn::gru(
        cfg.scan_features,
        cfg.gru_hidden,
        GRUConfig::default(),
        vb.pp("enc").pp("gru"),
    )
    .unwrap();
    varmap_init(&vm, 5);
    let b = 6;
    let x = Var::from_tensor(&seeded(
        (b * cfg.history, cfg.scan_features),
        -1.0,
        1.0,
        8,
        &dev,
    ))
    .unwrap();
    let ours = enc.gru_last_state(x.as_tensor(), b).unwrap();
    let unfused = enc.gru_last_state_unfused(x.as_tensor(), b).unwrap();
    let seq = x
        .as_tensor()
        .reshape((b, cfg.history, cfg.scan_features))
        .unwrap();
    let states = reference.seq(&seq).unwrap();
    let theirs = states.last().unwrap().h().clone();
    assert!(max_abs_diff(&ours, &theirs) < 1e-6, "GRU values");
    assert!(max_abs_diff(&unfused, &theirs) < 1e-6, "unfused GRU values");
    let (w_ih, w_hh, b_ih, b_hh) = enc.gru_weights().unwrap();
    // A weighting of the outputs so every output's gradient differs.
    let mix = seeded((b, cfg.gru_hidden), -1.0, 1.0, 10, &dev);
    let loss = |h: &Tensor| (h.sqr().unwrap() * &mix).unwrap().sum_all().unwrap();
    let g_ours = loss(&ours).backward().unwrap();
    let g_unfused = loss(&unfused).backward().unwrap();
    let g_theirs = loss(&theirs).backward().unwrap();
    for (name, t) in [
        ("W_ih", &w_ih),
        ("W_hh", &w_hh),
        ("b_ih", &b_ih),
        ("b_hh", &b_hh),
        ("x", x.as_tensor()),
    ] {
        let reference = g_theirs.get(t).unwrap();
        let scale = reference
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(scale > 1e-4, "{name}: zero gradient");
        for (what, g) in [("fused", &g_ours), ("unfused", &g_unfused)] {
            let d = max_abs_diff(g.get(t).unwrap(), reference);
            assert!(
                d < 1e-5 * scale.max(1.0),
                "{what} GRU gradient of {name}: {d}"
            );
        }
    }
    let layer = enc.proj();
    let xs = Var::from_tensor(&seeded(
        (5, layer.weight().dim(1).unwrap()),
        -1.0,
        1.0,
        9,
        &dev,
    ))
    .unwrap();
    let a = dense(layer, xs.as_tensor()).unwrap();
    let c = layer.forward(xs.as_tensor()).unwrap();
    assert!(max_abs_diff(&a, &c) < 1e-6, "dense values");
    let ga = a.sum_all().unwrap().backward().unwrap();
    let gc = c.sum_all().unwrap().backward().unwrap();
    for t in [layer.weight(), layer.bias().unwrap(), xs.as_tensor()] {
        assert!(
            max_abs_diff(ga.get(t).unwrap(), gc.get(t).unwrap()) < 1e-5,
            "dense gradients"
        );
    }
}

/// The fused convolution op against the same layers written with candle ops:
/// values, and gradients of the weights and biases through candle's backward.
#[test]
fn fused_scan_convolutions_equal_the_candle_formulation() {
    use crate::nets::Encoder;
    let dev = Device::Cpu;
    for cfg in [small_cfg(), NetConfig::default()] {
        let vm = VarMap::new();
        let enc = Encoder::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        varmap_init(&vm, 12);
        let m = 4 * cfg.history;
        let x = seeded((m, cfg.sectors), 0.0, 1.0, 13, &dev);
        // A weighting of the outputs so every output's gradient differs.
        let mix = |y: &Tensor| -> Tensor {
            let w = seeded(y.dims2().unwrap(), -1.0, 1.0, 14, &dev);
            (y * w).unwrap().sum_all().unwrap()
        };
        let fused = enc.conv_stage(&x).unwrap();
        let reference = enc.conv_stage_unfused(&x).unwrap();
        assert_eq!(fused.dims(), reference.dims());
        let diff = max_abs_diff(&fused, &reference);
        assert!(diff < 1e-5, "values differ by {diff}");
        let positive = fused
            .gt(0f64)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            positive > 0.05 && positive < 0.95,
            "ReLU active on {positive}"
        );
        let gf = mix(&fused).backward().unwrap();
        let gr = mix(&reference).backward().unwrap();
        for layer in [enc.conv1(), enc.conv2()] {
            for t in [layer.weight(), layer.bias().unwrap()] {
                let (a, b) = (gf.get(t).unwrap(), gr.get(t).unwrap());
                let nonzero = b
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(nonzero > 0.0, "zero gradient");
                assert_close_to("conv gradient", a, b, 1e-5);
            }
        }
    }
}

#[test]
fn fused_twin_heads_equal_the_candle_formulation() {
    let dev = Device::Cpu;
    // Shared encoder (one input for both heads) and an encoder per critic (each
    // head its own features).
    for cfg in [small_cfg(), NetConfig::tether_v1(), NetConfig::paper()] {
        let vm = VarMap::new();
        let critic = TwinCritic::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        varmap_init(&vm, 21);
        let b = 37;
        let width = match critic.encoder_q2 {
            Some(_) => 2 * cfg.feature_dim(),
            None => cfg.feature_dim(),
        };
        // Features and actions as variables: the op's input gradient is checked too.
        let f = Var::from_tensor(&seeded((b, width), 0.0, 1.5, 22, &dev)).unwrap();
        let a = Var::from_tensor(&seeded((b, 2), -1.0, 1.0, 23, &dev)).unwrap();
        // A weighting of every output so every output's gradient differs.
        let mix = |t: &Tensor, seed: u64| -> Tensor {
            let w = seeded(t.dims2().unwrap(), -1.0, 1.0, seed, &dev);
            (t * w).unwrap().sum_all().unwrap()
        };
        let loss = |e: &super::nets::CriticEval| -> Tensor {
            let terms = [
                mix(&e.q1, 24),
                mix(&e.q2, 25),
                (mix(&e.grad1, 26) * 10.0).unwrap(),
                (mix(&e.grad2, 27) * 10.0).unwrap(),
            ];
            terms
                .iter()
                .fold(Tensor::new(0f32, &dev).unwrap(), |acc, t| {
                    (acc + t).unwrap()
                })
        };
        let fused = critic
            .eval_with_gradients(f.as_tensor(), a.as_tensor())
            .unwrap();
        let reference = critic
            .eval_with_gradients_unfused(f.as_tensor(), a.as_tensor())
            .unwrap();
        for (x, y) in [
            (&fused.q1, &reference.q1),
            (&fused.q2, &reference.q2),
            (&fused.grad1, &reference.grad1),
            (&fused.grad2, &reference.grad2),
        ] {
            assert_eq!(x.dims(), y.dims());
            assert!(
                max_abs_diff(x, y) < 1e-5,
                "values differ by {}",
                max_abs_diff(x, y)
            );
        }
        // The values-only form (the target critic, Residual RL) gives the same Q.
        let (q1, q2) = critic.q(f.as_tensor(), a.as_tensor()).unwrap();
        assert!(max_abs_diff(&q1, &reference.q1) < 1e-5 && max_abs_diff(&q2, &reference.q2) < 1e-5);
        let gf = loss(&fused).backward().unwrap();
        let gr = loss(&reference).backward().unwrap();
        let gq = (mix(&q1, 24) + mix(&q2, 25)).unwrap().backward().unwrap();
        let gq_ref = (mix(&reference.q1, 24) + mix(&reference.q2, 25))
            .unwrap()
            .backward()
            .unwrap();
        let mut tensors: Vec<(String, Tensor)> = vec![
            ("features".into(), f.as_tensor().clone()),
            ("action".into(), a.as_tensor().clone()),
        ];
        for (name, head) in [("q1", &critic.q1), ("q2", &critic.q2)] {
            for (l, layer) in [&head.l1, &head.l2, &head.l3].iter().enumerate() {
                tensors.push((format!("{name}.l{}.weight", l + 1), layer.weight().clone()));
                tensors.push((
                    format!("{name}.l{}.bias", l + 1),
                    layer.bias().unwrap().clone(),
                ));
            }
        }
        for (stores, what) in [
            ((&gf, &gr), "with action-gradients"),
            ((&gq, &gq_ref), "values only"),
        ] {
            for (name, t) in &tensors {
                let x = stores
                    .0
                    .get(t)
                    .unwrap_or_else(|| panic!("{what}: {name}: no fused gradient"));
                let y = stores
                    .1
                    .get(t)
                    .unwrap_or_else(|| panic!("{what}: {name}: no reference gradient"));
                let nonzero = y
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(nonzero > 0.0, "{what}: {name}: zero gradient");
                assert_close_to(&format!("{what}: {name}"), x, y, 1e-5);
            }
        }
    }
}

mod agent_support {
    use super::*;
    use crate::nets::pool_observation;
    use crate::replay::{ReplayBuffer, Transition};
    use rand::SeedableRng;

    pub fn filled_buffer(cfg: &NetConfig, n: usize, seed: u64) -> ReplayBuffer {
        use rand::Rng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut buf = ReplayBuffer::new(cfg.pooled_dim(), 2, 1000);
        for _ in 0..n {
            let obs: Vec<f32> = (0..cfg.obs_dim())
                .map(|_| rng.random_range(0.0..3.5))
                .collect();
            let next: Vec<f32> = (0..cfg.obs_dim())
                .map(|_| rng.random_range(0.0..3.5))
                .collect();
            let (po, pn) = (pool_observation(cfg, &obs), pool_observation(cfg, &next));
            let t = Transition {
                obs: &po,
                action: &[rng.random_range(-0.2..1.0), rng.random_range(-1.5..1.5)],
                expert: [rng.random_range(0.0..0.55), rng.random_range(-1.0..1.0)],
                next_expert: [rng.random_range(0.0..0.55), rng.random_range(-1.0..1.0)],
                reward: rng.random_range(-1.0..0.5),
                next_obs: &pn,
                done: rng.random_bool(0.05),
            };
            buf.push(&t).unwrap();
        }
        buf
    }
}

mod agent {
    use super::agent_support::filled_buffer;
    use super::*;
    use crate::agent::{Td3Oe, Td3OeConfig};
    use crate::nets::pool_observation;
    use crate::replay::{ReplayBuffer, ReplayError, Transition};
    use rand::SeedableRng;

    #[test]
    fn pooled_path_equals_full_observation_path() {
        let dev = Device::Cpu;
        let cfg = small_cfg();
        let vm = VarMap::new();
        let actor = Actor::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        varmap_init(&vm, 9);
        let obs = random_obs(&cfg, 4, &dev);
        let full = actor.forward(&obs).unwrap().to_vec2::<f32>().unwrap();
        let rows: Vec<Vec<f32>> = obs.to_vec2::<f32>().unwrap();
        let pooled: Vec<f32> = rows
            .iter()
            .flat_map(|r| pool_observation(&cfg, r))
            .collect();
        let pooled = Tensor::from_vec(pooled, (4, cfg.pooled_dim()), &dev).unwrap();
        let via_pool = actor
            .forward_pooled(&pooled)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (a, b) in full.iter().flatten().zip(via_pool.iter().flatten()) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn replay_buffer_rejects_bad_transitions_and_wraps() {
        let mut buf = ReplayBuffer::new(3, 2, 2);
        let ok = [0.0f32, 1.0, 2.0];
        let t = |obs: &'static [f32], reward: f32| Transition {
            obs,
            action: &[0.0, 0.0],
            expert: [0.0, 0.0],
            next_expert: [0.0, 0.0],
            reward,
            next_obs: &[0.0, 0.0, 0.0],
            done: false,
        };
        assert_eq!(
            buf.push(&t(&[0.0, 1.0], 0.0)),
            Err(ReplayError::WrongSize {
                expected: 3,
                got: 2
            })
        );
        assert_eq!(
            buf.push(&t(&[0.0, f32::NAN, 1.0], 0.0)),
            Err(ReplayError::NonFinite { field: "obs" })
        );
        assert_eq!(
            buf.push(&t(&[0.0, 0.0, 1.0], f32::INFINITY)),
            Err(ReplayError::NonFinite { field: "reward" })
        );
        assert!(buf.is_empty());
        let _ = ok;
        for r in [1.0, 2.0, 3.0] {
            buf.push(&t(&[0.0, 0.0, 0.0], r)).unwrap();
        }
        assert_eq!(buf.len(), 2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let b = buf.sample(&mut rng, 64, &Device::Cpu).unwrap().unwrap();
        let rewards = b.reward.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            rewards.iter().all(|r| *r == 2.0 || *r == 3.0),
            "the oldest was overwritten"
        );
        assert!(
            ReplayBuffer::new(3, 2, 2)
                .sample(&mut rng, 1, &Device::Cpu)
                .is_err()
        );
    }

    #[test]
    fn bad_config_is_a_clear_error() {
        for cfg in [
            Td3OeConfig {
                eps_max: 0.0,
                ..Default::default()
            },
            Td3OeConfig {
                g_max: -1.0,
                ..Default::default()
            },
            Td3OeConfig {
                eps_max: f64::NAN,
                ..Default::default()
            },
        ] {
            let e = Td3Oe::new(cfg, small_cfg(), 1).err().expect("rejected");
            assert!(e.to_string().contains("must be > 0"), "{e}");
        }
    }

    #[test]
    fn update_follows_algorithm_one() {
        let cfg = small_cfg();
        let buf = filled_buffer(&cfg, 300, 3);
        let tcfg = Td3OeConfig {
            batch: 32,
            ..Default::default()
        };
        let mut agent = Td3Oe::new(tcfg.clone(), cfg.clone(), 7).unwrap();
        let snapshot = |vm: &VarMap, name: &str| {
            vm.data().lock().unwrap()[name]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let a0 = snapshot(&agent.vars, "actor.head.l3.weight");
        let c0 = snapshot(&agent.vars, "critic.q1.l3.weight");
        let t0 = snapshot(&agent.target_vars, "critic.q1.l3.weight");
        assert_eq!(c0, t0, "targets start as copies");
        let mut brng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let b = buf.sample(&mut brng, 32, agent.device()).unwrap().unwrap();
        let s1 = agent.update(&b).unwrap();
        assert!(
            s1.actor.is_none(),
            "policy delay 2: no actor update on the first step"
        );
        assert_eq!(snapshot(&agent.vars, "actor.head.l3.weight"), a0);
        assert_ne!(snapshot(&agent.vars, "critic.q1.l3.weight"), c0);
        assert_eq!(
            snapshot(&agent.target_vars, "critic.q1.l3.weight"),
            t0,
            "targets move with the actor"
        );
        let s2 = agent.update(&b).unwrap();
        // The optimiser state holds values, not graphs: moments that tracked ops
        // chained every update's graph to the next (a leak found in a long run).
        for opt in [&agent.actor_opt, &agent.critic_opt] {
            assert!(opt.m.iter().chain(&opt.v).all(|t| !t.track_op()));
        }
        let a = s2.actor.expect("actor update on the second step");
        assert!(a.lambda_tilde <= tcfg.lambda0() + 1e-12);
        assert_eq!(a.lambda_tilde, a.lambda.min(tcfg.lambda0()));
        assert!(a.deviation_max >= a.deviation_mean && a.deviation_mean > 0.0);
        assert_ne!(snapshot(&agent.vars, "actor.head.l3.weight"), a0);
        // Soft update: target moved by tau towards the online weights.
        let c2 = snapshot(&agent.vars, "critic.q1.l3.weight");
        let t2 = snapshot(&agent.target_vars, "critic.q1.l3.weight");
        for ((t_new, t_old), c) in t2.iter().zip(&t0).zip(&c2) {
            let expect = tcfg.tau as f32 * c + (1.0 - tcfg.tau as f32) * t_old;
            assert!((t_new - expect).abs() < 1e-6);
        }
        for v in [
            s2.critic_loss,
            s2.td_loss,
            s2.gradient_penalty,
            s2.action_grad_mean,
            a.actor_loss,
        ] {
            assert!(v.is_finite());
        }
        // Same seed, same batch: the same numbers.
        let mut again = Td3Oe::new(tcfg, cfg, 7).unwrap();
        let r1 = again.update(&b).unwrap();
        assert_eq!(r1.critic_loss, s1.critic_loss);
    }

    /// The update's critic step runs on two halves of the batch (two threads);
    /// their weighted gradients must be the gradient of the whole batch's loss.
    /// The sharded and the whole-batch gradient of every variable `opt` updates
    /// agree to 1e-4 relative; returns how many variables were compared.
    fn assert_same_gradients(
        opt: &crate::adam::Adam,
        sharded: &candle_core::backprop::GradStore,
        full: &candle_core::backprop::GradStore,
    ) -> usize {
        let mut checked = 0;
        for (name, var) in &opt.vars {
            let (Some(x), Some(y)) = (sharded.get(var), full.get(var)) else {
                panic!("{name}: no gradient");
            };
            assert_close_to(name, x, y, 1e-4);
            checked += 1;
        }
        checked
    }

    #[test]
    fn sharded_critic_gradient_equals_the_full_batch_gradient() {
        for cfg in both_structures() {
            sharded_critic_gradient_matches(cfg);
        }
    }

    /// The small networks with a shared encoder and with one per network.
    fn both_structures() -> [NetConfig; 2] {
        [
            small_cfg(),
            NetConfig {
                encoders: crate::nets::Encoders::Separate,
                ..small_cfg()
            },
        ]
    }

    fn sharded_critic_gradient_matches(cfg: NetConfig) {
        use crate::agent::merge_gradients;
        let buf = filled_buffer(&cfg, 200, 4);
        let mut agent = Td3Oe::new(Td3OeConfig::default(), cfg, 3).unwrap();
        let mut brng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let n = 30;
        let b = buf.sample(&mut brng, n, agent.device()).unwrap().unwrap();
        let noise = agent.noise(n, 0.2).unwrap();
        let (g_full, full) = agent.critic_shard(&b, &noise, 0, n).unwrap();
        let (g_a, a) = agent.critic_shard(&b, &noise, 0, 11).unwrap();
        let (g_b, bb) = agent.critic_shard(&b, &noise, 11, n - 11).unwrap();
        let w = [11.0 / n as f64, (n - 11) as f64 / n as f64];
        let loss = w[0] * a.loss + w[1] * bb.loss;
        assert!(
            (loss - full.loss).abs() < 1e-5 * full.loss.abs().max(1.0),
            "{loss} vs {}",
            full.loss
        );
        assert!(full.gp >= 0.0 && full.td > 0.0);
        let merged = merge_gradients(&agent.critic_opt, vec![g_a, g_b], &w).unwrap();
        let checked = assert_same_gradients(&agent.critic_opt, &merged, &g_full);
        assert!(checked >= 20, "every critic variable ({checked})");
    }

    #[test]
    fn sharded_actor_gradient_equals_the_full_batch_gradient() {
        for cfg in both_structures() {
            sharded_actor_gradient_matches(cfg);
        }
    }

    fn sharded_actor_gradient_matches(cfg: NetConfig) {
        let buf = filled_buffer(&cfg, 200, 4);
        // Capped lambda (the default), uncapped (a tiny g_max makes lambda0 large,
        // so lambda~ depends on the whole batch's mean |Q1|), and plain TD3.
        let configs = [
            Td3OeConfig::default(),
            Td3OeConfig {
                g_max: 1e-3,
                ..Default::default()
            },
            Td3OeConfig {
                expert_term: false,
                ..Default::default()
            },
        ];
        for td3 in configs {
            let agent = Td3Oe::new(td3.clone(), cfg.clone(), 3).unwrap();
            let mut brng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
            let n = 30;
            let b = buf.sample(&mut brng, n, agent.device()).unwrap().unwrap();
            let f = agent.critic.features_pooled(&b.obs).unwrap().detach();
            let (g_full, full) = agent
                .actor_gradients(&[&f], &b.obs, &b.expert, &[(0, n)])
                .unwrap();
            let (fa, fb) = (
                f.narrow(0, 0, 11).unwrap(),
                f.narrow(0, 11, n - 11).unwrap(),
            );
            let (g_sh, sh) = agent
                .actor_gradients(&[&fa, &fb], &b.obs, &b.expert, &[(0, 11), (11, n - 11)])
                .unwrap();
            assert!(
                (sh.lambda - full.lambda).abs() <= 1e-5 * full.lambda,
                "lambda"
            );
            assert!(
                (sh.lambda_tilde - full.lambda_tilde).abs() <= 1e-5 * full.lambda_tilde,
                "lambda~"
            );
            if td3.expert_term && td3.g_max < 1.0 {
                assert!(full.lambda_tilde < td3.lambda0(), "uncapped case");
            }
            assert!(
                (sh.loss - full.loss).abs() < 1e-5 * full.loss.abs().max(1.0),
                "{} vs {}",
                sh.loss,
                full.loss
            );
            assert!(max_abs_diff(&sh.pi, &full.pi) < 1e-6);
            let checked = assert_same_gradients(&agent.actor_opt, &g_sh, &g_full);
            assert!(checked >= 6, "every actor head variable ({checked})");
        }
    }

    #[test]
    fn critic_fits_a_fixed_batch() {
        let cfg = small_cfg();
        let buf = filled_buffer(&cfg, 64, 5);
        let mut agent = Td3Oe::new(
            Td3OeConfig {
                batch: 64,
                critic_lr: 1e-3,
                ..Default::default()
            },
            cfg,
            2,
        )
        .unwrap();
        let mut brng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let b = buf.sample(&mut brng, 64, agent.device()).unwrap().unwrap();
        let first = agent.update(&b).unwrap().td_loss;
        let mut last = first;
        for _ in 0..150 {
            last = agent.update(&b).unwrap().td_loss;
        }
        assert!(last < 0.5 * first, "TD loss {first} -> {last}");
    }
}

mod checkpoints {
    use super::agent_support::*;
    use crate::agent::{Td3Oe, Td3OeConfig};
    use crate::checkpoint::CheckpointError;
    use rand::SeedableRng;

    /// `n` seeded minibatches of 16.
    fn sample_batches(
        buf: &crate::replay::ReplayBuffer,
        n: usize,
        seed: u64,
    ) -> Vec<crate::replay::Batch> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                buf.sample(&mut rng, 16, &candle_core::Device::Cpu)
                    .unwrap()
                    .unwrap()
            })
            .collect()
    }

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("tether-ckpt-{}-{name}", std::process::id()));
        std::fs::remove_dir_all(&d).ok();
        d
    }

    #[test]
    fn a_resumed_run_continues_exactly() {
        let cfg = super::small_cfg();
        let buf = filled_buffer(&cfg, 200, 4);
        let tcfg = Td3OeConfig {
            batch: 16,
            ..Default::default()
        };
        let batches = sample_batches(&buf, 8, 3);
        // Uninterrupted: 8 updates.
        let mut straight = Td3Oe::new(tcfg.clone(), cfg.clone(), 5).unwrap();
        let mut expected = Vec::new();
        for b in &batches {
            expected.push(straight.update(b).unwrap().critic_loss);
        }
        // Interrupted after 3 (an odd count: the next update is an actor step).
        let dir = tmp("resume");
        let mut first = Td3Oe::new(tcfg, cfg.clone(), 5).unwrap();
        for b in &batches[..3] {
            first.update(b).unwrap();
        }
        first
            .save_checkpoint(
                &dir,
                serde_json::json!({"env_steps": 1234}),
                &crate::checkpoint::no_contents,
            )
            .unwrap();
        drop(first);
        let (mut resumed, extra) = Td3Oe::load_checkpoint(&dir, Some(&cfg)).unwrap();
        assert_eq!(extra["env_steps"], 1234);
        assert_eq!(resumed.updates, 3);
        let got: Vec<f64> = batches[3..]
            .iter()
            .map(|b| resumed.update(b).unwrap().critic_loss)
            .collect();
        assert_eq!(got, expected[3..].to_vec());
        // A second save replaces the first in place.
        resumed
            .save_checkpoint(
                &dir,
                serde_json::Value::Null,
                &crate::checkpoint::no_contents,
            )
            .unwrap();
        assert_eq!(Td3Oe::load_checkpoint(&dir, None).unwrap().0.updates, 8);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_run_checkpoint_holds_learner_buffer_and_progress_and_survives_an_interrupted_swap() {
        use crate::method::{Learner, Method, Resumed};
        use crate::replay::{ReplayBuffer, Transition};
        use planners::PlannerKind;
        let cfg = crate::config::TrainConfig {
            net: super::small_cfg(),
            ..Default::default()
        };
        let net = cfg.net_for(Method::Td3oe, PlannerKind::Dwa);
        let learner = Learner::new(Method::Td3oe, PlannerKind::Dwa, &cfg, 3).unwrap();
        let mut buffer = ReplayBuffer::new(net.pooled_dim(), 2, 16);
        let obs = vec![0.25f32; net.pooled_dim()];
        buffer
            .push(&Transition {
                obs: &obs,
                action: &[0.1, 0.2],
                expert: [0.0, 0.0],
                next_expert: [0.0, 0.0],
                reward: 1.0,
                next_obs: &obs,
                done: false,
            })
            .unwrap();
        let run = artifacts::RunDir::create(tmp("run")).unwrap();
        let writer = crate::run::RunWriter::open(
            run.clone(),
            &cfg,
            &artifacts::RunManifest {
                method: "td3oe".into(),
                expert: "dwa".into(),
                seed: 3,
                target: 10,
                source: "zenoh".into(),
                created_ms: 0,
            },
            false,
        )
        .unwrap();
        let at = Resumed {
            env_steps: 1,
            episodes: 0,
            journal: 17,
            owed: 5,
            by_worker: [("w1".to_string(), 640), ("w2".to_string(), 3)].into(),
        };
        writer.checkpoint(&learner, &buffer, at.clone()).unwrap();
        // The buffer is inside the checkpoint directory: replaced with it.
        assert!(run.replay().starts_with(run.checkpoint()));
        let (_, back) = Learner::load_checkpoint(Method::Td3oe, &run.checkpoint(), &net).unwrap();
        assert_eq!(back, at);
        assert_eq!(
            ReplayBuffer::load(&run.replay(), net.pooled_dim(), 2)
                .unwrap()
                .len(),
            1
        );
        // Killed between the swap's two renames: only checkpoint.old is left,
        // and it is put back.
        std::fs::rename(run.checkpoint(), run.checkpoint().with_extension("old")).unwrap();
        assert!(crate::train::has_checkpoint(&run).unwrap());
        assert_eq!(
            ReplayBuffer::load(&run.replay(), net.pooled_dim(), 2)
                .unwrap()
                .len(),
            1
        );
        // A run checkpointed before the buffer moved into checkpoint/.
        std::fs::rename(run.replay(), run.file(artifacts::RunDir::REPLAY)).unwrap();
        let (_, old_layout, at_old) =
            crate::train::starting_point(Method::Td3oe, PlannerKind::Dwa, &cfg, 3, &run, true)
                .unwrap();
        assert_eq!((old_layout.len(), at_old), (1, at));
        std::fs::remove_dir_all(&run.path).ok();
    }

    #[test]
    fn another_layout_or_a_broken_checkpoint_is_refused() {
        let cfg = super::small_cfg();
        let dir = tmp("layout");
        Td3Oe::new(Td3OeConfig::default(), cfg.clone(), 1)
            .unwrap()
            .save_checkpoint(
                &dir,
                serde_json::Value::Null,
                &crate::checkpoint::no_contents,
            )
            .unwrap();
        let other = crate::nets::NetConfig {
            gru_hidden: 16,
            ..cfg.clone()
        };
        let e = Td3Oe::load_checkpoint(&dir, Some(&other)).err().unwrap();
        assert!(matches!(e, CheckpointError::Layout { .. }), "{e}");
        // Weights of another shape behind a matching meta.json.
        let dir2 = tmp("layout2");
        Td3Oe::new(Td3OeConfig::default(), other, 1)
            .unwrap()
            .save_checkpoint(
                &dir2,
                serde_json::Value::Null,
                &crate::checkpoint::no_contents,
            )
            .unwrap();
        std::fs::copy(dir.join("meta.json"), dir2.join("meta.json")).unwrap();
        let e = Td3Oe::load_checkpoint(&dir2, None).err().unwrap();
        assert!(e.to_string().contains("expected"), "{e}");
        // Corrupt metadata and a wrong format version.
        std::fs::write(dir.join("meta.json"), "{ not json").unwrap();
        assert!(matches!(
            Td3Oe::load_checkpoint(&dir, None),
            Err(CheckpointError::Meta { .. })
        ));
        std::fs::write(dir.join("meta.json"), "{\"format\": 99}").unwrap();
        assert!(matches!(
            Td3Oe::load_checkpoint(&dir, None),
            Err(CheckpointError::Version { found: 99, .. })
        ));
        assert!(matches!(
            Td3Oe::load_checkpoint(&tmp("nothing"), None),
            Err(CheckpointError::Io { .. })
        ));
        std::fs::remove_dir_all(&dir).ok();
        std::fs::remove_dir_all(&dir2).ok();
    }

    /// Residual RL's checkpoint: weights, targets, three optimisers (actor,
    /// critic, temperature), update count and RNG; a resumed learner continues
    /// with the same losses and temperature as one never stopped.
    #[test]
    fn a_resumed_residual_learner_continues_exactly() {
        use crate::residual::{ResidualConfig, ResidualSac};
        let cfg = super::small_cfg();
        let buf = filled_buffer(&cfg, 200, 6);
        let tcfg = Td3OeConfig {
            batch: 16,
            ..Default::default()
        };
        let batches = sample_batches(&buf, 7, 8);
        let new = || ResidualSac::new(tcfg.clone(), ResidualConfig::default(), cfg.clone(), 9);
        let mut straight = new().unwrap();
        let expected: Vec<(f64, f64)> = batches
            .iter()
            .map(|b| {
                let s = straight.update(b).unwrap();
                (s.critic_loss, s.temperature)
            })
            .collect();
        let dir = tmp("resume-residual");
        let mut first = new().unwrap();
        for b in &batches[..3] {
            first.update(b).unwrap();
        }
        first
            .save_checkpoint(
                &dir,
                serde_json::json!({"env_steps": 77}),
                &crate::checkpoint::no_contents,
            )
            .unwrap();
        drop(first);
        let (mut resumed, extra) = ResidualSac::load_checkpoint(&dir, Some(&cfg)).unwrap();
        assert_eq!(extra["env_steps"], 77);
        assert_eq!(resumed.updates, 3);
        let got: Vec<(f64, f64)> = batches[3..]
            .iter()
            .map(|b| {
                let s = resumed.update(b).unwrap();
                (s.critic_loss, s.temperature)
            })
            .collect();
        assert_eq!(got, expected[3..].to_vec());
        // The two kinds of checkpoint are not mistaken for each other.
        let e = Td3Oe::load_checkpoint(&dir, None).err().expect("refused");
        assert!(e.to_string().contains("Residual RL checkpoint"), "{e}");
        let td3_dir = tmp("resume-residual-td3");
        Td3Oe::new(tcfg.clone(), cfg.clone(), 1)
            .unwrap()
            .save_checkpoint(
                &td3_dir,
                serde_json::Value::Null,
                &crate::checkpoint::no_contents,
            )
            .unwrap();
        let e = ResidualSac::load_checkpoint(&td3_dir, None)
            .err()
            .expect("refused");
        assert!(e.to_string().contains("not Residual RL's"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
        std::fs::remove_dir_all(&td3_dir).ok();
    }
}

mod residual {
    use super::*;
    use crate::agent::Td3OeConfig;
    use crate::residual::*;

    #[test]
    fn residual_stays_within_rho_eq10_and_log_prob_matches_the_density() {
        let dev = Device::Cpu;
        let rho = 0.5;
        let mu = seeded((64, 2), -4.0, 4.0, 1, &dev);
        let log_std = seeded((64, 2), -2.0, 1.5, 2, &dev);
        let xi = seeded((64, 2), -3.0, 3.0, 3, &dev);
        let expert = seeded((64, 2), -0.2, 1.0, 4, &dev);
        let low = Tensor::new(&[[-0.2f32, -1.5]], &dev).unwrap();
        let high = Tensor::new(&[[1.0f32, 1.5]], &dev).unwrap();
        let (u, r) = squashed_residual(&mu, &log_std, &xi, rho).unwrap();
        let a = composed_action(&expert, &r, &low, &high).unwrap();
        // Eq. (10): ||a - pi_E||_inf <= ||pi_R||_inf <= rho.
        let d = (a - &expert).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() <= rho as f32 + 1e-6);
        let rmax = r
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(rmax <= rho as f32);
        // log-density against a direct f64 evaluation of the change of variables.
        let lp = residual_log_prob(&u, &log_std, &xi, rho)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let (uu, ls, xx) = (
            u.to_vec2::<f32>().unwrap(),
            log_std.to_vec2::<f32>().unwrap(),
            xi.to_vec2::<f32>().unwrap(),
        );
        for i in 0..64 {
            let mut want = 0.0f64;
            for j in 0..2 {
                let (u, s, x) = (uu[i][j] as f64, (ls[i][j] as f64).exp(), xx[i][j] as f64);
                let gauss = -0.5 * x * x - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
                // log(rho (1 - tanh^2 u)) = log rho + log(4) - 2|u| - 2 log(1 + e^{-2|u|}), in f64.
                let log_jac =
                    rho.ln() + 4f64.ln() - 2.0 * u.abs() - 2.0 * (-2.0 * u.abs()).exp().ln_1p();
                want += gauss - log_jac;
            }
            assert!(
                (lp[i][0] as f64 - want).abs() < 1e-3 * want.abs().max(1.0),
                "{} vs {want}",
                lp[i][0]
            );
        }
    }

    #[test]
    fn residual_mean_starts_at_zero_and_an_update_runs() {
        let cfg = small_cfg();
        let sac = ResidualSac::new(
            Td3OeConfig::default(),
            ResidualConfig::default(),
            cfg.clone(),
            4,
        )
        .unwrap();
        let buf = super::agent_support::filled_buffer(&cfg, 64, 5);
        let obs: Vec<f32> = (0..cfg.pooled_dim())
            .map(|i| (i % 7) as f32 / 7.0)
            .collect();
        // Zero-initialised mean: the deterministic action is the expert's.
        let a = sac.act_pooled(&obs, [0.3, -0.2], None).unwrap();
        assert!(
            (a[0] - 0.3).abs() < 1e-6 && (a[1] + 0.2).abs() < 1e-6,
            "{a:?}"
        );
        let mut sac = sac;
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(6);
        let t0 = sac.temperature().unwrap();
        for _ in 0..5 {
            let b = buf.sample(&mut rng, 32, &Device::Cpu).unwrap().unwrap();
            let s = sac.update(&b).unwrap();
            assert!(s.critic_loss.is_finite() && s.actor_loss.is_finite());
            assert!(s.deviation_inf_max <= 0.5 + 1e-6);
        }
        assert_ne!(sac.temperature().unwrap(), t0, "the temperature is learned");
        assert!(
            ResidualSac::new(
                Td3OeConfig {
                    eps_max: -1.0,
                    ..Default::default()
                },
                ResidualConfig::default(),
                cfg,
                1
            )
            .is_err()
        );
    }
}
