//! The portal process is SIGKILLed while participants are submitting; after a
//! restart on the same SQLite file every acknowledged rating (a 303 received)
//! is there with the acknowledged value.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use survey::questionnaire::Item;
use survey::store::{NewStudy, SqliteSync, Store, Video, now_ms};
use system_tests::{Proc, free_port, portal_command, temp_dir, wait_for_portal};

/// (participant token, video position) -> the six values acknowledged.
type Acked = BTreeMap<(String, usize), Vec<u8>>;

const PARTICIPANTS: usize = 40;
const VIDEOS: usize = 12;

fn portal(dir: &std::path::Path, port: u16, tag: &str) -> Proc {
    let p = Proc::spawn(
        tag,
        &mut portal_command(dir, port, "kill-test-password"),
        dir,
    );
    wait_for_portal(port);
    p
}

#[test]
fn acknowledged_ratings_survive_a_killed_server() {
    let dir = temp_dir("portal-kill");
    let db = format!("sqlite://{}", dir.join("portal.db").display());
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    // The study, written before the server starts.
    let (study_id, parts) = rt.block_on(async {
        let store = Store::connect(&db, SqliteSync::Full).await.unwrap();
        let mut conditions = Vec::new();
        for i in 0..VIDEOS {
            let sha = format!("{i:064x}");
            store
                .insert_video(&Video {
                    sha256: sha.clone(),
                    media_type: "video/webm".into(),
                    bytes: 1,
                    original_name: "x.webm".into(),
                    uploaded_ms: now_ms(),
                    duration_ms: Some(0),
                })
                .await
                .unwrap();
            conditions.push((format!("m{}", i % 3), format!("s{i}"), sha));
        }
        let study = store
            .create_study(&NewStudy {
                name: "kill".into(),
                seed: 5,
                baseline: "m0".into(),
                attention_check: false,
                conditions,
            })
            .await
            .unwrap();
        let parts = store
            .add_participants(&study.id, PARTICIPANTS)
            .await
            .unwrap();
        // Consented, and every video's page served (a duration of 0): the
        // watch-time rule lets each form through.
        let conditions = store.conditions(&study.id).await.unwrap();
        for p in &parts {
            store.consent(&p.token).await.unwrap();
            for c in &conditions {
                store.record_view(&p.token, &c.id).await.unwrap();
            }
        }
        store.close().await;
        (study.id, parts)
    });

    let port = free_port();
    let mut server = portal(&dir, port, "portal-1");
    let acked: Arc<Mutex<Acked>> = Arc::default();
    let killed_after = rt.block_on(async {
        let client = reqwest::Client::builder()
            .redirect(reqwest::redirect::Policy::none())
            .timeout(Duration::from_secs(10))
            .build()
            .unwrap();
        let mut tasks = tokio::task::JoinSet::new();
        for (k, p) in parts.iter().enumerate() {
            let (client, acked) = (client.clone(), acked.clone());
            let (token, csrf) = (p.token.clone(), p.csrf.clone());
            tasks.spawn(async move {
                for pos in 0..VIDEOS {
                    let values: Vec<u8> = (0..6).map(|j| ((k + pos + j) % 5 + 1) as u8).collect();
                    let mut form = vec![("csrf".to_string(), csrf.clone())];
                    for (item, v) in Item::ALL.iter().zip(&values) {
                        form.push((item.key().to_string(), v.to_string()));
                    }
                    let res = client
                        .post(format!("http://127.0.0.1:{port}/s/{token}/v/{pos}"))
                        .form(&form)
                        .send()
                        .await;
                    match res {
                        Ok(r) if r.status() == reqwest::StatusCode::SEE_OTHER => {
                            acked.lock().unwrap().insert((token.clone(), pos), values);
                        }
                        // The server died mid-request: not acknowledged.
                        _ => return,
                    }
                }
            });
        }
        // Kill once a good share is acknowledged, while the rest are in flight.
        let target = PARTICIPANTS * VIDEOS / 3;
        let t0 = std::time::Instant::now();
        while acked.lock().unwrap().len() < target {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "submissions too slow"
            );
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        server.kill();
        let n = acked.lock().unwrap().len();
        while tasks.join_next().await.is_some() {}
        n
    });
    let acked = acked.lock().unwrap().clone();
    eprintln!(
        "killed after {killed_after} acknowledged forms; {} acknowledged in all (of {})",
        acked.len(),
        PARTICIPANTS * VIDEOS
    );
    assert!(
        acked.len() < PARTICIPANTS * VIDEOS,
        "the kill came after everything was done: the test proved nothing"
    );

    // Restart on the same file: it opens (WAL recovery) and serves again.
    let _server = portal(&dir, port, "portal-2");
    rt.block_on(async {
        let store = Store::connect(&db, SqliteSync::Full).await.unwrap();
        let rows = store.export(&study_id).await.unwrap();
        let mut stored: BTreeMap<(String, usize), BTreeMap<String, i64>> = BTreeMap::new();
        for r in rows {
            stored
                .entry((r.participant, r.order_position as usize))
                .or_default()
                .insert(r.item, r.rating);
        }
        for ((token, pos), values) in &acked {
            let got = stored
                .get(&(token.clone(), *pos))
                .unwrap_or_else(|| panic!("an acknowledged form is missing: {token} video {pos}"));
            for (item, v) in Item::ALL.iter().zip(values) {
                assert_eq!(
                    got.get(item.key()),
                    Some(&(*v as i64)),
                    "{token} {pos} {item:?}"
                );
            }
        }
        // Forms are all-or-nothing: no video has some of its items only.
        assert!(stored.values().all(|m| m.len() == 6));
        store.close().await;
    });
    let _ = std::fs::remove_dir_all(&dir);
}
