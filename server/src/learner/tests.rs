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
        ..NetConfig::default()
    }
}

fn random_obs(cfg: &NetConfig, b: usize, dev: &Device) -> Tensor {
    let scans = (Tensor::rand(0f32, 3.5, (b, cfg.history * cfg.beams), dev).unwrap()).clone();
    let rest = Tensor::randn(0f32, 1.0, (b, 5), dev).unwrap();
    Tensor::cat(&[&scans, &rest], 1).unwrap()
}

#[test]
fn mlp_input_gradient_matches_finite_differences_and_autograd() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let mlp = Mlp::new(6, [32, 32], 1, vb).unwrap();
    let x = Tensor::randn(0f32, 1.0, (5, 6), &dev).unwrap();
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
    let eps = 1e-2f32;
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
    let obs = random_obs(&cfg, 8, &dev);
    let act = Tensor::randn(0f32, 1.0, (8, 2), &dev).unwrap();
    let feats = critic.features(&obs).unwrap().detach();
    let g_max = 0.0; // every sample active, so the hinge never hides the gradient
    let penalty = |c: &TwinCritic| {
        let e = c.eval_with_gradients(&feats, &act).unwrap();
        gradient_penalty(&e.grad1, &e.grad2, g_max, 1.0).unwrap().0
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
    let (zero, _) = gradient_penalty(&e.grad1, &e.grad2, 1e6, 1.0).unwrap();
    assert_eq!(zero.to_scalar::<f32>().unwrap(), 0.0);
}

#[test]
fn gradient_penalty_formula_on_known_gradients() {
    let dev = Device::Cpu;
    // ||g1|| = 5, ||g2|| = 13 -> mean 9; g_max 4 -> hinge 5 -> 25; second row below g_max.
    let g1 = Tensor::new(&[[3f32, 4.0], [0.0, 1.0]], &dev).unwrap();
    let g2 = Tensor::new(&[[5f32, 12.0], [1.0, 0.0]], &dev).unwrap();
    let (p, norms) = gradient_penalty(&g1, &g2, 4.0, 0.5).unwrap();
    assert_eq!(norms.to_vec1::<f32>().unwrap(), vec![9.0, 1.0]);
    assert!((p.to_scalar::<f32>().unwrap() - 0.5 * 25.0 / 2.0).abs() < 1e-5);
}

#[test]
fn lambda_is_capped_at_lambda0() {
    let dev = Device::Cpu;
    let l0 = lambda0(0.5, 10.0);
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
    assert!((deviation_bound(l0, 10.0) - 0.5).abs() < 1e-12);
}

#[test]
fn actor_loss_and_td_target_follow_the_equations() {
    let dev = Device::Cpu;
    let q = Tensor::new(&[[2f32], [4.0]], &dev).unwrap();
    let pi = Tensor::new(&[[1f32, 0.0], [0.0, 0.0]], &dev).unwrap();
    let ae = Tensor::new(&[[0f32, 0.0], [0.0, 2.0]], &dev).unwrap();
    let (loss, imit) = actor_loss(&q, &pi, &ae, 0.1).unwrap();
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
    let obs = random_obs(&cfg, 3, &dev);
    assert_eq!(obs.dims(), &[3, cfg.obs_dim()]);
    let a = actor.forward(&obs).unwrap();
    assert_eq!(a.dims(), &[3, 2]);
    for row in a.to_vec2::<f32>().unwrap() {
        assert!(row[0] >= cfg.action_low[0] && row[0] <= cfg.action_high[0]);
        assert!(row[1] >= cfg.action_low[1] && row[1] <= cfg.action_high[1]);
    }
    let f = critic.features(&obs).unwrap();
    assert_eq!(f.dims(), &[3, cfg.feature_dim()]);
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
