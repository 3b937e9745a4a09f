//! A property test over the network: random and adversarial act requests (NaN,
//! infinities, huge values, wrong sizes, truncated and random bytes, experts far
//! outside the velocity limits) sent to a real server process. Every reply
//! decodes; every `ActReply` is within eps_max (+1e-9) of the expert it was
//! asked about (and inside the velocity limits when the expert is); everything
//! else is an
//! `ErrorReply`; and the server is still running at the end.
//!
//! CI runs 200 cases; `TETHER_ADVERSARIAL_CASES=100000 cargo test -p
//! system_tests --test adversarial -- --nocapture` runs the long version (the
//! same seeded case stream, longer).

use proptest::prelude::*;
use protocol::{ActRequest, Kind, Message, Writer, keys};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;
use system_tests::*;

const OBS: usize = 4 * 720 + 5;

/// How many cases: 200, or `TETHER_ADVERSARIAL_CASES`.
fn cases() -> u32 {
    match std::env::var("TETHER_ADVERSARIAL_CASES") {
        Ok(v) => v
            .parse()
            .unwrap_or_else(|_| panic!("TETHER_ADVERSARIAL_CASES={v:?}: expected a count")),
        Err(_) => 200,
    }
}

struct Live {
    _server: std::sync::Mutex<Proc>,
    session: zenoh::Session,
}

fn live() -> &'static Live {
    static LIVE: OnceLock<Live> = OnceLock::new();
    LIVE.get_or_init(|| {
        let ort = ort_dylib();
        let dir = temp_dir("adversarial");
        write_model(&dir.join("models"), "m", 9);
        let ep = format!("tcp/127.0.0.1:{}", free_port());
        let server = Proc::spawn(
            "server",
            Command::new(bin("server"))
                .env("ORT_DYLIB_PATH", &ort)
                .args(["serve", "--listen", &ep, "--http", "off", "--models"])
                .arg(dir.join("models"))
                // Long enough for the case count at well under 1 ms each.
                .args(["--duration-s", &(120 + cases() / 50).to_string()]),
            &dir,
        );
        let session = node::open(&node::Endpoints::connect_to(&ep)).unwrap();
        let good = encode(1, vec![1.0; OBS], [0.3, 0.0]);
        wait_for("the server to answer", Duration::from_secs(60), || {
            matches!(try_ask(&session, good.clone()), Some(Message::ActReply(_))).then_some(())
        });
        Live {
            _server: std::sync::Mutex::new(server),
            session,
        }
    })
}

fn encode(id: u64, observation: Vec<f32>, expert: [f32; 2]) -> Vec<u8> {
    // Writer, not Message::encode: it must be possible to send what no
    // well-behaved client would (NaN included).
    let mut w = Writer::new(Kind::ActRequest);
    w.u64(id);
    w.string("");
    w.f32s(&observation);
    w.f32(expert[0]);
    w.f32(expert[1]);
    w.f32x2([0.0, 0.0]);
    let bytes = w.finish();
    if observation.iter().chain(&expert).all(|x| x.is_finite()) {
        // Same bytes as the library's encoder for valid requests.
        let m = Message::ActRequest(ActRequest {
            request_id: id,
            robot: String::new(),
            observation,
            expert,
            velocity: [0.0, 0.0],
        });
        assert_eq!(m.encode().unwrap(), bytes);
    }
    bytes
}

fn try_ask(session: &zenoh::Session, payload: Vec<u8>) -> Option<Message> {
    let bytes = node::query(session, &keys::act("m"), payload, Duration::from_secs(10)).ok()?;
    Some(Message::decode(&bytes).expect("server replies decode"))
}

fn value() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => 0.0f32..3.5,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(-f32::INFINITY),
        1 => Just(1e30f32),
        1 => Just(-1e30f32),
        1 => any::<f32>(),
    ]
}

fn expert_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => -1.5f32..1.5,
        1 => Just(f32::NAN),
        1 => Just(1e30f32),
        1 => Just(-3.0f32),
        1 => any::<f32>(),
    ]
}

#[derive(Debug, Clone)]
enum Case {
    Request {
        obs: Vec<(usize, f32)>,
        len: usize,
        expert: [f32; 2],
    },
    Truncated(usize),
    Bytes(Vec<u8>),
}

fn case() -> impl Strategy<Value = Case> {
    prop_oneof![
        6 => (
            prop::collection::vec((0..OBS, value()), 0..8),
            prop_oneof![8 => Just(OBS), 1 => 0..OBS + 10],
            (expert_value(), expert_value())
        )
            .prop_map(|(obs, len, e)| Case::Request { obs, len, expert: [e.0, e.1] }),
        1 => (0..100usize).prop_map(Case::Truncated),
        1 => prop::collection::vec(any::<u8>(), 0..64).prop_map(Case::Bytes),
    ]
}

/// One case: send it, check the reply. Returns whether it was an ActReply.
fn check(c: &Case, id: u64) -> Result<bool, TestCaseError> {
    let live = live();
    let (payload, expert) = match c {
        Case::Request { obs, len, expert } => {
            let mut o = vec![1.0f32; *len];
            for (i, v) in obs {
                if *i < *len {
                    o[*i] = *v;
                }
            }
            (encode(id, o, *expert), Some(*expert))
        }
        Case::Truncated(n) => {
            let full = encode(id, vec![1.0; OBS], [0.3, 0.0]);
            (full[..(*n).min(full.len() - 1)].to_vec(), None)
        }
        Case::Bytes(b) => (b.clone(), None),
    };
    let reply = try_ask(&live.session, payload);
    prop_assert!(reply.is_some(), "no reply to {c:?}");
    let act = match reply.unwrap() {
        Message::ActReply(r) => {
            let e = expert.expect("only well-formed requests get an ActReply");
            prop_assert_eq!(r.request_id, id);
            let d = ((r.certified[0] - e[0] as f64).powi(2)
                + (r.certified[1] - e[1] as f64).powi(2))
            .sqrt();
            prop_assert!(d <= r.eps_max + 1e-9, "{d} > eps_max for {c:?}: {r:?}");
            prop_assert!(r.certified.iter().all(|x| x.is_finite()));
            let inside = |a: [f64; 2]| (-0.2..=1.0).contains(&a[0]) && (-1.5..=1.5).contains(&a[1]);
            if inside([e[0] as f64, e[1] as f64]) {
                prop_assert!(inside(r.certified), "{r:?}");
            }
            true
        }
        Message::ErrorReply(e) => {
            prop_assert!([400, 404, 409, 422, 503].contains(&e.code), "{e:?}");
            prop_assert!(!e.message.is_empty());
            false
        }
        other => {
            prop_assert!(false, "unexpected {other:?}");
            false
        }
    };
    let mut server = live._server.lock().unwrap();
    prop_assert!(server.alive(), "the server died: {}", server.log_text());
    Ok(act)
}

#[test]
fn every_reply_is_certified_or_an_error() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let (acts, errors) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let config = ProptestConfig {
        cases: cases(),
        ..ProptestConfig::default()
    };
    // A fixed seed: the same cases every run.
    let rng = proptest::test_runner::TestRng::deterministic_rng(config.rng_algorithm);
    let t0 = std::time::Instant::now();
    let mut runner = proptest::test_runner::TestRunner::new_with_rng(config, rng);
    let result = runner.run(&(case(), 1u64..1_000_000), |(c, id)| {
        let act = check(&c, id)?;
        if act { &acts } else { &errors }.fetch_add(1, Ordering::Relaxed);
        Ok(())
    });
    // The server lives in a static (no Drop at exit): stop it here, pass or fail.
    live()._server.lock().unwrap().kill();
    if let Err(e) = result {
        panic!("{e}");
    }
    let (a, e) = (acts.into_inner(), errors.into_inner());
    eprintln!(
        "{} cases: {a} certified replies, {e} error replies, {:.1} s",
        a + e,
        t0.elapsed().as_secs_f64()
    );
    // Both kinds were exercised (a test that only ever saw errors would prove nothing).
    assert!(a >= 40 && e >= 20, "{a} act replies, {e} errors");
}
