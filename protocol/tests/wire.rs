//! Round trips, golden bytes, and every rejection the decoder promises.

use proptest::prelude::*;
use protocol::*;

fn request() -> Message {
    Message::ActRequest(ActRequest {
        request_id: 42,
        robot: "r1".into(),
        observation: vec![1.0, 2.5, 3.5],
        expert: [0.5, -0.25],
        velocity: [0.4, 0.0],
    })
}

fn reply() -> Message {
    Message::ActReply(ActReply {
        request_id: 42,
        status: ActStatus::Projected,
        reason: String::new(),
        model: "td3oe-dwa".into(),
        model_version: 3,
        certified: [0.75, 0.125],
        raw: [1.0, 0.5],
        deviation: 0.5,
        eps_max: 0.5,
    })
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// The byte layout is fixed: these files are what a client in any language must produce.
#[test]
fn golden_bytes() {
    for (name, m) in [("act_request", request()), ("act_reply", reply())] {
        let got = hex(&m.encode().unwrap());
        let path = format!("{}/tests/golden/{name}.hex", env!("CARGO_MANIFEST_DIR"));
        if std::env::var_os("TETHER_BLESS").is_some() {
            std::fs::write(&path, format!("{got}\n")).unwrap();
        }
        let want = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            got,
            want.trim(),
            "{name} encoding changed (TETHER_BLESS=1 rewrites the golden file)"
        );
        assert_eq!(Message::decode(&m.encode().unwrap()).unwrap(), m);
    }
}

#[test]
fn rejections_are_specific() {
    let good = request().encode().unwrap();
    let mut v = good.clone();
    v[4] = 9;
    assert_eq!(Message::decode(&v), Err(DecodeError::Version { found: 9 }));
    let mut v = good.clone();
    v[0] = b'X';
    assert!(matches!(Message::decode(&v), Err(DecodeError::BadMagic(_))));
    let mut v = good.clone();
    v[6] = 77;
    assert_eq!(Message::decode(&v), Err(DecodeError::UnknownKind(77)));
    assert!(matches!(
        Message::decode(&good[..good.len() - 1]),
        Err(DecodeError::Truncated { .. })
    ));
    let mut v = good.clone();
    v.push(0);
    assert_eq!(Message::decode(&v), Err(DecodeError::Trailing(1)));
    assert!(matches!(
        Message::decode(&[]),
        Err(DecodeError::Truncated { .. })
    ));
    // NaN in the observation.
    let m = Message::ActRequest(ActRequest {
        request_id: 1,
        robot: String::new(),
        observation: vec![0.0, f32::NAN],
        expert: [0.0; 2],
        velocity: [0.0; 2],
    });
    assert_eq!(
        Message::decode(&m.encode().unwrap()),
        Err(DecodeError::NonFinite {
            field: "observation"
        })
    );
    let m = Message::ActRequest(ActRequest {
        request_id: 1,
        robot: String::new(),
        observation: vec![0.0],
        expert: [f32::INFINITY, 0.0],
        velocity: [0.0; 2],
    });
    assert_eq!(
        Message::decode(&m.encode().unwrap()),
        Err(DecodeError::NonFinite { field: "expert" })
    );
    // A robot name that is not a name.
    let m = Message::ActRequest(ActRequest {
        request_id: 1,
        robot: "r 1/../x".into(),
        observation: vec![0.0],
        expert: [0.0; 2],
        velocity: [0.0; 2],
    });
    assert!(matches!(
        Message::decode(&m.encode().unwrap()),
        Err(DecodeError::Invalid(ref why)) if why.contains("robot name")
    ));
    // Every status the reply may carry, and no other.
    for s in ActStatus::ALL {
        let mut r = reply();
        if let Message::ActReply(a) = &mut r {
            a.status = s;
        }
        assert_eq!(Message::decode(&r.encode().unwrap()).unwrap(), r);
        assert_eq!(ActStatus::from_code(s as u8), Some(s));
    }
    assert_eq!(ActStatus::from_code(ActStatus::ALL.len() as u8), None);
    // A declared observation length far beyond the limit is refused before
    // allocating (header, request id, the robot's name "r1").
    let mut v = good[..20].to_vec();
    v.extend_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        Message::decode(&v),
        Err(DecodeError::TooLarge {
            field: "observation",
            ..
        })
    ));
    // A batch declaring more transitions than it carries.
    let mut w = Writer::new(Kind::TransitionBatch);
    w.string("w1");
    w.u32(0);
    w.u32(4000);
    w.u32(10);
    w.u32(2);
    let short = w.finish();
    assert!(matches!(
        Message::decode(&short),
        Err(DecodeError::Truncated { .. })
    ));
    // Its sender is read all the same (the hub's turn needs nothing else);
    // a batch cut inside the name's length or the name is not (the header
    // is 8 bytes, the length 2, the name 2).
    assert_eq!(TransitionBatch::peek_worker(&short).unwrap(), "w1");
    for cut in [9, 11] {
        assert!(matches!(
            TransitionBatch::peek_worker(&short[..cut]),
            Err(DecodeError::Truncated { .. })
        ));
    }
    // Unequal sizes inside one batch cannot be encoded.
    let t = |n: usize| WireTransition {
        observation: vec![0.0; n],
        action: vec![0.0; 2],
        expert: [0.0; 2],
        next_expert: [0.0; 2],
        reward: 0.0,
        next_observation: vec![0.0; n],
        done: false,
        truncated: true,
    };
    let b = Message::TransitionBatch(TransitionBatch {
        worker: "w".into(),
        actor_version: 1,
        transitions: vec![t(3), t(4)],
    });
    assert!(b.encode().is_err());
    // Invalid UTF-8 in a string.
    let mut w = Writer::new(Kind::ErrorReply);
    w.u64(1);
    w.u16(400);
    w.u16(2);
    w.u8(0xff);
    w.u8(0xfe);
    assert_eq!(
        Message::decode(&w.finish()),
        Err(DecodeError::Utf8 { field: "message" })
    );
}

/// What a robot's sensors may send wrong: NaN or negative ranges, a zero
/// range_max, NaN odometry, an unknown command source.
#[test]
fn robot_messages_reject_bad_sensor_values() {
    let scan = |ranges: Vec<f32>, range_max: f32| {
        Message::Scan(Scan {
            seq: 1,
            stamp_us: 0,
            range_max,
            ranges,
        })
        .encode()
        .unwrap()
    };
    assert_eq!(
        Message::decode(&scan(vec![1.0, f32::NAN], 3.5)),
        Err(DecodeError::NonFinite { field: "ranges" })
    );
    assert_eq!(
        Message::decode(&scan(vec![1.0, f32::INFINITY], 3.5)),
        Err(DecodeError::NonFinite { field: "ranges" })
    );
    assert!(matches!(
        Message::decode(&scan(vec![1.0, -0.5], 3.5)),
        Err(DecodeError::Invalid(m)) if m.contains("negative scan range")
    ));
    assert!(matches!(
        Message::decode(&scan(vec![1.0], 0.0)),
        Err(DecodeError::Invalid(m)) if m.contains("range_max")
    ));
    let odom = Message::Odometry(Odometry {
        seq: 1,
        stamp_us: 0,
        pose: [0.0, f64::NAN, 0.0],
        velocity: [0.0; 2],
    });
    assert_eq!(
        Message::decode(&odom.encode().unwrap()),
        Err(DecodeError::NonFinite { field: "pose" })
    );
    let mut twist = Message::Twist(Twist {
        seq: 1,
        stamp_us: 0,
        v: 0.1,
        w: 0.0,
        source: CommandSource::Policy,
        reason: String::new(),
    })
    .encode()
    .unwrap();
    twist[8 + 32] = 9; // the source byte
    assert!(matches!(
        Message::decode(&twist),
        Err(DecodeError::Invalid(m)) if m.contains("command source 9")
    ));
}

#[test]
fn key_expressions() {
    assert_eq!(keys::robot("r1", "cmd_vel"), "tether/robot/r1/cmd_vel");
    assert_eq!(keys::act("m1"), "tether/policy/m1/act");
    assert!(keys::valid_name("td3oe-dwa_v1.2"));
    assert!(!keys::valid_name("a/b") && !keys::valid_name("*") && !keys::valid_name(""));
}

fn finite() -> impl Strategy<Value = f32> {
    -1e6f32..1e6
}

proptest! {
    #[test]
    fn every_message_round_trips(
        id in any::<u64>(),
        obs in prop::collection::vec(finite(), 0..64),
        e in (finite(), finite()),
        n in 0usize..5,
        version in any::<u32>(),
        blob in prop::collection::vec(any::<u8>(), 0..100),
        name in "[a-z0-9_.-]{0,20}",
        flags in 0u8..4,
    ) {
        let t = WireTransition {
            observation: obs.clone(),
            action: vec![e.0, e.1],
            expert: [e.1, e.0],
            next_expert: [e.0, e.0],
            reward: e.1,
            next_observation: obs.iter().map(|x| x * 0.5).collect(),
            done: flags & 1 != 0,
            truncated: flags & 2 != 0,
        };
        let msgs = vec![
            Message::ActRequest(ActRequest { request_id: id, robot: name.clone(), observation: obs.clone(), expert: [e.0, e.1], velocity: [e.1, e.0] }),
            Message::ActReply(ActReply { request_id: id, status: ActStatus::Expert, reason: name.clone(), model: name.clone(), model_version: version, certified: [e.0 as f64, e.1 as f64], raw: [f64::NAN, f64::NAN], deviation: 0.0, eps_max: 0.5 }),
            Message::TransitionBatch(TransitionBatch { worker: name.clone(), actor_version: version, transitions: vec![t; n] }),
            Message::ActorVersion(ActorVersion { run: name.clone(), version, updates: id, onnx: blob }),
            Message::EpisodeRecord(EpisodeRecord { run: name.clone(), worker: name.clone(), episode: id, seed: id ^ 1, outcome: Outcome::from_code(flags).unwrap(), steps: version, episode_return: e.0 as f64, proximity_pct: 1.0, stuck_pct: 0.0, collisions: 3 }),
            Message::ErrorReply(ErrorReply { request_id: id, code: 400, message: name.clone() }),
            Message::TrainAck(TrainAck { accepted: version, buffered: id, capacity: id ^ 7, updates: id / 2, actor_version: version ^ 3, retry_after_ms: 50, reason: name.clone() }),
            Message::Scan(Scan { seq: id, stamp_us: id ^ 5, range_max: 3.5, ranges: obs.iter().map(|x| x.abs()).collect() }),
            Message::Odometry(Odometry { seq: id, stamp_us: 1, pose: [e.0 as f64, e.1 as f64, 0.5], velocity: [e.1 as f64, 0.0] }),
            Message::Waypoint(Waypoint { seq: id, stamp_us: 2, position: [e.0 as f64, e.1 as f64] }),
            Message::Twist(Twist { seq: id, stamp_us: 3, v: e.0 as f64, w: e.1 as f64, source: CommandSource::Fallback, reason: name }),
        ];
        for m in msgs {
            let bytes = m.encode().unwrap();
            let back = Message::decode(&bytes).unwrap();
            // A batch's sender is read without decoding the rest, and only
            // from a batch.
            match &back {
                Message::TransitionBatch(b) => {
                    prop_assert_eq!(TransitionBatch::peek_worker(&bytes).unwrap(), b.worker.clone())
                }
                _ => prop_assert!(TransitionBatch::peek_worker(&bytes).is_err()),
            }
            // NaN != NaN: compare re-encodings.
            prop_assert_eq!(back.encode().unwrap(), bytes);
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
        let _ = Message::decode(&bytes);
        let mut with_header = b"TTHR\x01\x00".to_vec();
        with_header.extend_from_slice(&bytes);
        let _ = Message::decode(&with_header);
    }
}

#[test]
fn a_message_larger_than_the_limit_is_refused_before_decoding() {
    let mut bytes = Message::Scan(Scan {
        seq: 1,
        stamp_us: 2,
        range_max: 3.5,
        ranges: vec![1.0; 4],
    })
    .encode()
    .unwrap();
    assert!(Message::decode(&bytes).is_ok());
    bytes.resize(protocol::MAX_MESSAGE + 1, 0);
    let err = Message::decode(&bytes).unwrap_err().to_string();
    assert!(err.contains("message"), "{err}");
}
