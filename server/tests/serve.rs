//! The policy server as a separate process on loopback: act queries answered
//! with certified actions, malformed and adversarial requests answered with
//! errors (never a crash), new model versions picked up, broken ones skipped.

use learner::agent::{Td3Oe, Td3OeConfig};
use learner::nets::NetConfig;
use protocol::{ActRequest, ActStatus, Kind, Message, Writer, keys};
use rand::{Rng, SeedableRng};
use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};
use zenoh::Wait;

struct Server(Child);
impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn write_model(dir: &Path, name: &str, version: u32, seed: u64) {
    let agent = Td3Oe::new(Td3OeConfig::default(), NetConfig::default(), seed).unwrap();
    artifacts::ModelRepository::new(dir)
        .store(
            name,
            version,
            &agent.export_onnx("td3oe", "dwa", 1).unwrap(),
            0,
        )
        .unwrap();
}

/// An actor that pushes forward at full speed whatever it sees: its last
/// layer's weights zero, its v bias saturating the tanh.
fn write_forward_model(dir: &Path, name: &str) {
    let agent = Td3Oe::new(Td3OeConfig::default(), NetConfig::default(), 1).unwrap();
    for (k, v) in agent.vars.data().lock().unwrap().iter() {
        if k.starts_with("actor.head.l3.") {
            let t = v.as_tensor();
            let new = if k.ends_with("bias") {
                candle_core::Tensor::new(&[20f32, 0.0], t.device()).unwrap()
            } else {
                t.zeros_like().unwrap()
            };
            v.set(&new).unwrap();
        }
    }
    artifacts::ModelRepository::new(dir)
        .store(name, 1, &agent.export_onnx("td3oe", "dwa", 1).unwrap(), 0)
        .unwrap();
}

fn ask(session: &zenoh::Session, model: &str, payload: Vec<u8>) -> Message {
    let replies = session
        .get(keys::act(model))
        .payload(payload)
        .timeout(Duration::from_secs(5))
        .wait()
        .unwrap();
    let reply = replies.recv().expect("a reply");
    let sample = reply.result().expect("an ok reply");
    Message::decode(&sample.payload().to_bytes()).expect("the server's replies decode")
}

fn request(id: u64, obs: Vec<f32>, expert: [f32; 2]) -> Vec<u8> {
    Message::ActRequest(ActRequest {
        request_id: id,
        robot: "r1".into(),
        observation: obs,
        expert,
        velocity: [0.0, 0.0],
    })
    .encode()
    .unwrap()
}

/// Asks `model` (every 200 ms, at most 30 s) until `accept` takes a reply:
/// the server may still be loading the model.
fn first_reply<T>(
    session: &zenoh::Session,
    model: &str,
    payload: Vec<u8>,
    mut accept: impl FnMut(Message) -> Option<T>,
) -> T {
    let t0 = Instant::now();
    loop {
        let replies = session
            .get(keys::act(model))
            .payload(payload.clone())
            .timeout(Duration::from_millis(500))
            .wait()
            .unwrap();
        if let Ok(r) = replies.recv()
            && let Ok(sample) = r.result()
            && let Some(v) = accept(Message::decode(&sample.payload().to_bytes()).unwrap())
        {
            return v;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no reply in 30 s");
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn the_server_certifies_every_reply_and_survives_bad_input() {
    let ort = std::env::var("ORT_DYLIB_PATH").unwrap_or_default();
    assert!(
        Path::new(&ort).exists(),
        "ORT_DYLIB_PATH must name libonnxruntime.so (use bash scripts/test.sh)"
    );
    let dir = std::env::temp_dir().join(format!("tether-serve-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    write_model(&dir, "rl_oe", 1, 1);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let _server = Server(
        Command::new(env!("CARGO_BIN_EXE_server"))
            .args(["serve", "--listen", &endpoint, "--models"])
            .arg(&dir)
            .args(["--duration-s", "120", "--http", "off"])
            .spawn()
            .unwrap(),
    );
    let session = node::open(&node::Endpoints::connect_to(&endpoint)).unwrap();
    let dim = NetConfig::default().obs_dim();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let obs = |rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f32> {
        (0..dim).map(|_| rng.random_range(0.1..3.5)).collect()
    };

    // Wait for the server to come up (bounded): any reply will do.
    first_reply(
        &session,
        "rl_oe",
        request(0, obs(&mut rng), [0.3, 0.0]),
        Some,
    );

    // Random and adversarial requests: every reply is within eps_max of the expert.
    let mut projected = 0;
    for i in 0..120u64 {
        let mut o = obs(&mut rng);
        if i % 3 == 0 {
            for x in o.iter_mut().take(50) {
                *x = 1e30; // huge but finite
            }
        }
        if i % 7 == 0 {
            o.iter_mut().for_each(|x| *x = 0.0);
        }
        let expert = [
            rng.random_range(-0.2..=1.0f32),
            rng.random_range(-1.5..=1.5f32),
        ];
        let Message::ActReply(r) = ask(&session, "rl_oe", request(i, o, expert)) else {
            panic!("expected an ActReply")
        };
        assert_eq!(r.request_id, i);
        assert_eq!(r.model_version, 1);
        let d = ((r.certified[0] - expert[0] as f64).powi(2)
            + (r.certified[1] - expert[1] as f64).powi(2))
        .sqrt();
        // Only the safety layer leaves the trust region, and it says so.
        if !matches!(r.status, ActStatus::ShieldedOutside | ActStatus::Brake) {
            assert!(
                d <= r.eps_max + 1e-9,
                "reply {i} is {d} from the expert: {r:?}"
            );
        }
        assert!((d - r.deviation).abs() < 1e-9);
        // The paper's actor outputs 2 tanh(.) on both commands: the region is the
        // eps ball inside the robot's limits, not inside the actor's box.
        assert!(r.certified[0] >= -0.2 - 1e-12 && r.certified[0] <= 1.0 + 1e-12);
        assert!(r.certified[1].abs() <= 1.5 + 1e-12);
        assert_eq!(r.eps_max, 1.0, "the paper preset's card certifies 1.0");
        projected += (r.status == ActStatus::Projected) as usize;
    }
    eprintln!("{projected} of 120 replies were projected");

    // Malformed: NaN in the observation, wrong size, garbage, wrong kind, unknown model.
    let mut w = Writer::new(Kind::ActRequest);
    w.u64(7);
    w.string("r1");
    let mut bad = vec![0.5f32; dim];
    bad[10] = f32::NAN;
    w.f32s(&bad);
    w.f32x2([0.3, 0.0]);
    w.f32x2([0.0, 0.0]);
    let cases: Vec<(String, Vec<u8>, u16, &str)> = vec![
        ("rl_oe".into(), w.finish(), 400, "non-finite"),
        (
            "rl_oe".into(),
            request(8, vec![0.5; 10], [0.3, 0.0]),
            409,
            "10 values",
        ),
        ("rl_oe".into(), b"hello".to_vec(), 400, "malformed"),
        (
            "rl_oe".into(),
            Message::ErrorReply(protocol::ErrorReply {
                request_id: 1,
                code: 1,
                message: "x".into(),
            })
            .encode()
            .unwrap(),
            400,
            "expected an ActRequest",
        ),
        (
            "nope".into(),
            request(9, obs(&mut rng), [0.3, 0.0]),
            404,
            "no model",
        ),
    ];
    for (model, bytes, code, text) in cases {
        match ask(&session, &model, bytes) {
            Message::ErrorReply(e) => {
                assert_eq!(e.code, code, "{e:?}");
                assert!(e.message.contains(text), "{e:?}");
            }
            other => panic!("expected an error reply, got {other:?}"),
        }
    }

    // A new version is picked up; a broken newer one is skipped, the last good keeps serving.
    write_model(&dir, "rl_oe", 2, 2);
    let t0 = Instant::now();
    loop {
        if let Message::ActReply(r) =
            ask(&session, "rl_oe", request(100, obs(&mut rng), [0.3, 0.0]))
            && r.model_version == 2
        {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "version 2 was not loaded"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let broken = dir.join("rl_oe").join("3");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(broken.join("model.onnx"), b"not onnx").unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    match ask(&session, "rl_oe", request(101, obs(&mut rng), [0.3, 0.0])) {
        Message::ActReply(r) => assert_eq!(r.model_version, 2),
        other => panic!("{other:?}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `serve --eps-max`: a tighter radius than the card's is what every reply
/// keeps; a looser one is refused for that model, with the reason in the log;
/// a radius that is not a positive number stops the server before it starts.
#[test]
fn an_eps_max_override_must_be_tighter_than_the_card() {
    use std::io::{BufRead, BufReader};
    let dir = std::env::temp_dir().join(format!("tether-serve-eps-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    write_model(&dir, "rl_oe", 1, 1); // its card: eps_max 1.0
    let serve = |eps: &str| {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let child = Command::new(env!("CARGO_BIN_EXE_server"))
            .args(["serve", "--listen", &endpoint, "--models"])
            .arg(&dir)
            .args(["--duration-s", "60", "--http", "off", "--eps-max", eps])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        (Server(child), endpoint)
    };

    let (_tight, endpoint) = serve("0.25");
    let session = node::open(&node::Endpoints::connect_to(&endpoint)).unwrap();
    let dim = NetConfig::default().obs_dim();
    let reply = first_reply(
        &session,
        "rl_oe",
        request(1, vec![1.0; dim], [0.3, 0.0]),
        |m| match m {
            Message::ActReply(a) => Some(a),
            _ => None,
        },
    );
    assert_eq!(reply.eps_max, 0.25);
    assert!(reply.deviation <= 0.25 + 1e-9, "{reply:?}");

    let (mut loose, _) = serve("2.0");
    let stderr = BufReader::new(loose.0.stderr.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in stderr.lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let refused = loop {
        match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(line) if line.contains("not loading rl_oe") => break line,
            Ok(_) => continue,
            Err(e) => panic!("no refusal logged in 30 s: {e}"),
        }
    };
    assert!(
        refused.contains("--eps-max 2 is looser than the 1 the model's card certifies"),
        "{refused}"
    );

    for bad in ["0", "-1", "NaN"] {
        let out = Command::new(env!("CARGO_BIN_EXE_server"))
            .args(["serve", "--models"])
            .arg(&dir)
            .args(["--http", "off", &format!("--eps-max={bad}")])
            .output()
            .unwrap();
        assert!(!out.status.success(), "--eps-max {bad} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("eps_max must be > 0"),
            "--eps-max {bad}: {err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `server serve` of one model `rl_oe` (version 1) in a fresh directory
/// named by `tag`, for 60 s, with `extra` arguments: the directory, the
/// endpoint and the process (killed on drop).
fn serve_one_model(tag: &str, extra: &[&str]) -> (std::path::PathBuf, String, Server) {
    serve_one_model_with(tag, extra, |_| {})
}

/// [`serve_one_model`], with the server's command adjusted first (its
/// environment).
fn serve_one_model_with(
    tag: &str,
    extra: &[&str],
    adjust: impl FnOnce(&mut Command),
) -> (std::path::PathBuf, String, Server) {
    let dir = std::env::temp_dir().join(format!("tether-serve-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    write_model(&dir, "rl_oe", 1, 1);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_server"));
    cmd.args(["serve", "--listen", &endpoint, "--models"])
        .arg(&dir)
        .args(["--duration-s", "60", "--http", "off"])
        .args(extra);
    adjust(&mut cmd);
    let server = Server(cmd.spawn().unwrap());
    (dir, endpoint, server)
}

/// An act query that waited longer than --act-max-age-ms when its batch runs
/// is answered 503 (stale) instead of being run; at 0 ms that is every query.
#[test]
fn stale_act_queries_are_answered_503_without_running() {
    let (dir, endpoint, _server) = serve_one_model("stale", &["--act-max-age-ms", "0"]);
    let session = node::open(&node::Endpoints::connect_to(&endpoint)).unwrap();
    let dim = NetConfig::default().obs_dim();
    let error = first_reply(
        &session,
        "rl_oe",
        request(7, vec![1.0; dim], [0.3, 0.0]),
        |m| match m {
            Message::ErrorReply(e) if e.code == 503 && e.message.starts_with("stale") => Some(e),
            Message::ErrorReply(e) if e.code == 404 => None, // not loaded yet
            other => panic!("a stale query was answered: {other:?}"),
        },
    );
    assert_eq!(error.request_id, 7);
    assert!(error.message.contains("more than 0 ms"), "{error:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Past `--act-queue` queries waiting for a model, a query is answered 503
/// (overloaded) at once instead of queueing without bound; the rest are
/// certified replies. Bursts from four sessions (300 gets) at a queue of 1,
/// batches of 4 and a 20 ms batching delay overflow it: what finds the model
/// busy queues, and the batch waiting to fill holds the queue.
#[test]
fn act_queries_past_the_queue_are_answered_503() {
    let (dir, endpoint, _server) = serve_one_model(
        "full",
        &[
            "--act-queue",
            "1",
            "--max-batch",
            "4",
            "--max-delay-us",
            "20000",
        ],
    );
    let sessions: Vec<_> = (0..4)
        .map(|_| node::open(&node::Endpoints::connect_to(&endpoint)).unwrap())
        .collect();
    let dim = NetConfig::default().obs_dim();
    first_reply(
        &sessions[0],
        "rl_oe",
        request(0, vec![1.0; dim], [0.3, 0.0]),
        |m| matches!(m, Message::ActReply(_)).then_some(()),
    );
    let pending: Vec<_> = (1..=300u64)
        .map(|id| {
            sessions[id as usize % 4]
                .get(keys::act("rl_oe"))
                .payload(request(id, vec![1.0; dim], [0.3, 0.0]))
                .timeout(Duration::from_secs(10))
                .wait()
                .unwrap()
        })
        .collect();
    let (mut acts, mut overloaded) = (0, 0);
    for replies in pending {
        let reply = replies.recv().expect("every query is answered");
        let sample = reply.result().expect("an ok reply");
        match Message::decode(&sample.payload().to_bytes()).unwrap() {
            Message::ActReply(_) => acts += 1,
            Message::ErrorReply(e) if e.code == 503 && e.message.contains("overloaded") => {
                overloaded += 1
            }
            other => panic!("unexpected reply: {other:?}"),
        }
    }
    assert_eq!(acts + overloaded, 300);
    assert!(
        overloaded >= 1 && acts >= 1,
        "{acts} certified, {overloaded} overloaded"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The batching delay applies only under load: with `--max-delay-us` at 5 s,
/// queries from one client, one after another, each find the model idle and
/// are answered at once (each get gives up after 2 s, so a held query fails).
#[test]
fn a_lone_client_is_not_held_for_the_batching_delay() {
    let (dir, endpoint, _server) = serve_one_model("lone", &["--max-delay-us", "5000000"]);
    let session = node::open(&node::Endpoints::connect_to(&endpoint)).unwrap();
    let dim = NetConfig::default().obs_dim();
    first_reply(
        &session,
        "rl_oe",
        request(0, vec![1.0; dim], [0.3, 0.0]),
        |m| matches!(m, Message::ActReply(_)).then_some(()),
    );
    for id in 1..=5u64 {
        let replies = session
            .get(keys::act("rl_oe"))
            .payload(request(id, vec![1.0; dim], [0.3, 0.0]))
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        let reply = replies.recv().expect("a reply within the get's 2 s");
        let sample = reply.result().expect("an ok reply, not a timeout");
        match Message::decode(&sample.payload().to_bytes()).unwrap() {
            Message::ActReply(a) => assert_eq!(a.request_id, id),
            other => panic!("unexpected reply: {other:?}"),
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The zenoh threads of a serving process, by name without the index
/// (`app`, `rx`, ...), after one act has been answered.
fn zenoh_threads(zenoh_runtime: Option<&str>) -> std::collections::BTreeSet<String> {
    let (dir, endpoint, server) = serve_one_model_with("rt", &[], |cmd| {
        cmd.env_remove("ZENOH_RUNTIME");
        if let Some(r) = zenoh_runtime {
            cmd.env("ZENOH_RUNTIME", r);
        }
    });
    let session = node::open(&node::Endpoints::connect_to(&endpoint)).unwrap();
    first_reply(
        &session,
        "rl_oe",
        request(0, vec![1.0; NetConfig::default().obs_dim()], [0.3, 0.0]),
        |m| matches!(m, Message::ActReply(_)).then_some(()),
    );
    let pid = server.0.id();
    let names = std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
        .filter_map(|c| Some(c.trim().rsplit_once('-')?.0.to_string()))
        .filter(|n| ["app", "rx", "tx", "acc", "net"].contains(&n.as_str()))
        .collect();
    drop(server);
    let _ = std::fs::remove_dir_all(&dir);
    names
}

/// The server receives on zenoh's app runtime and sends on its tx runtime
/// (`node::ZENOH_RUNTIME`), and an operator's `ZENOH_RUNTIME` wins over it.
#[test]
fn the_server_runs_zenoh_on_its_app_threads_unless_told_otherwise() {
    let ours = zenoh_threads(None);
    assert_eq!(
        ours,
        ["app".to_string(), "tx".to_string()].into(),
        "{ours:?}"
    );
    // `()`: zenoh's own defaults, with separate rx and tx runtimes.
    let theirs = zenoh_threads(Some("()"));
    assert!(theirs.contains("rx") && theirs.contains("tx"), "{theirs:?}");
}

/// An actor that always pushes forward, asked with a scan showing a wall
/// 0.3 m ahead while the robot moves at 0.5 m/s: the safety layer brakes and
/// the reply says so; with a clear road its push is served; with
/// `--no-shield` the wall is not looked at.
#[test]
fn a_policy_pushing_into_a_wall_is_braked_by_the_safety_layer() {
    let ask_with = |extra: &[&str], tag: &str| -> Vec<protocol::ActReply> {
        let dir = std::env::temp_dir().join(format!("tether-serve-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        write_forward_model(&dir, "push");
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let _server = Server(
            Command::new(env!("CARGO_BIN_EXE_server"))
                .args(["serve", "--listen", &endpoint, "--models"])
                .arg(&dir)
                .args(["--duration-s", "60", "--http", "off"])
                .args(extra)
                .spawn()
                .unwrap(),
        );
        let session = node::open(&node::Endpoints::connect_to(&endpoint)).unwrap();
        let layout = protocol::ObservationLayout::PAPER;
        // A wall across the path 0.3 m ahead in every scan of the window.
        let wall: Vec<f32> = (0..layout.beams)
            .map(|i| {
                let c = protocol::observation::beam_angle(i, layout.beams).cos();
                if c > 0.3 / 3.5 { (0.3 / c) as f32 } else { 3.5 }
            })
            .collect();
        let observation = |scan: &[f32]| -> Vec<f32> {
            let mut o: Vec<f32> = (0..layout.history).flat_map(|_| scan.to_vec()).collect();
            o.extend([0.5, 0.0, 0.0, 1.0, 3.0]);
            o
        };
        let open = vec![3.5f32; layout.beams];
        let req = |id: u64, scan: &[f32]| -> Vec<u8> {
            Message::ActRequest(ActRequest {
                request_id: id,
                robot: "r7".into(),
                observation: observation(scan),
                expert: [0.5, 0.0],
                velocity: [0.5, 0.0],
            })
            .encode()
            .unwrap()
        };
        first_reply(&session, "push", req(0, &open), Some);
        let out = [req(1, &wall), req(2, &open)]
            .into_iter()
            .map(|q| match ask(&session, "push", q) {
                Message::ActReply(r) => r,
                other => panic!("{other:?}"),
            })
            .collect();
        let _ = std::fs::remove_dir_all(&dir);
        out
    };
    let on = ask_with(&[], "push-on");
    // The stop is safe from 0.5 m/s with 0.08 m to spare: the layer serves
    // the safe command nearest the actor's push, a crawl that brakes (or the
    // stop itself, when nothing nearer is safe).
    assert!(
        matches!(on[0].status, ActStatus::Shielded | ActStatus::Brake),
        "{:?}",
        on[0]
    );
    assert!(
        (0.0..=0.02).contains(&on[0].certified[0]) && on[0].certified[1] == 0.0,
        "a braking command: {:?}",
        on[0]
    );
    assert!(on[0].reason.contains("off the scan"), "{}", on[0].reason);
    assert!(on[0].raw[0] > 1.9, "the actor pushed: {:?}", on[0].raw);
    assert_eq!(on[1].status, ActStatus::Projected, "{:?}", on[1]);
    assert_eq!(on[1].certified, [1.0, 0.0]);
    let off = ask_with(&["--no-shield"], "push-off");
    assert_eq!(off[0].status, ActStatus::Projected, "{:?}", off[0]);
    assert_eq!(off[0].certified, [1.0, 0.0]);
}
