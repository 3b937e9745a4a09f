//! The study's storage, the same checks on SQLite and on PostgreSQL.
//! `#[sqlx::test]` gives each test a fresh database with the migrations run
//! (PostgreSQL through DATABASE_URL, which scripts/test.sh sets up).

use sqlx::{PgPool, SqlitePool};
use survey::store::{NewStudy, Pool, Store, StoreError, Study, Video, now_ms};

async fn video(store: &Store, n: u8) -> String {
    let sha = format!("{n:064x}");
    store
        .insert_video(&Video {
            sha256: sha.clone(),
            media_type: "video/webm".into(),
            bytes: 1000,
            original_name: format!("v{n}.webm"),
            uploaded_ms: now_ms(),
            duration_ms: Some(0),
        })
        .await
        .unwrap();
    sha
}

async fn two_by_two(store: &Store) -> Study {
    let mut conds = Vec::new();
    let cells = [
        ("dwa", "corridor"),
        ("dwa", "doorway"),
        ("td3oe", "corridor"),
        ("td3oe", "doorway"),
    ];
    for (i, (m, s)) in cells.iter().enumerate() {
        conds.push((m.to_string(), s.to_string(), video(store, i as u8).await));
    }
    store
        .create_study(&NewStudy {
            name: "pilot".into(),
            seed: 7,
            baseline: "dwa".into(),
            attention_check: false,
            conditions: conds,
        })
        .await
        .unwrap()
}

async fn study_orders_ratings_and_export(store: Store) {
    let study = two_by_two(&store).await;
    let conds = store.conditions(&study.id).await.unwrap();
    assert_eq!(conds.len(), 4);
    assert_eq!(store.methods(&study.id).await.unwrap(), ["dwa", "td3oe"]);

    // Counterbalancing: over the design's 4 rows, each video is in each position once.
    let parts = store.add_participants(&study.id, 4).await.unwrap();
    let more = store.add_participants(&study.id, 2).await.unwrap();
    assert_eq!(more[0].number, 4, "numbers continue");
    let mut seen = vec![vec![0; 4]; 4];
    for p in &parts {
        let order = p.order();
        assert_eq!(order.len(), 4);
        for (pos, id) in order.iter().enumerate() {
            let c = conds.iter().position(|c| &c.id == id).unwrap();
            seen[c][pos] += 1;
        }
    }
    assert!(seen.iter().flatten().all(|&n| n == 1), "{seen:?}");
    assert_eq!(more[0].order(), parts[0].order(), "row 4 is row 0 again");
    assert!(parts.iter().all(|p| p.token.len() == 48));

    // One rating per participant, video and item: a resubmission updates.
    let p = &parts[0];
    let c0 = &p.order()[0];
    let first = vec![
        ("comfort".to_string(), 3u8),
        ("perceived_safety".to_string(), 4u8),
    ];
    let s = store.submit_ratings(&p.token, c0, 0, &first).await.unwrap();
    assert_eq!((s.inserted, s.updated), (2, 0));
    let again = vec![("comfort".to_string(), 5u8)];
    let s = store.submit_ratings(&p.token, c0, 0, &again).await.unwrap();
    assert_eq!((s.inserted, s.updated), (0, 1));
    let rows = store.export(&study.id).await.unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    let comfort = rows.iter().find(|r| r.item == "comfort").unwrap();
    assert_eq!((comfort.rating, comfort.revisions), (5, 1));
    assert!(comfort.updated_ms >= comfort.first_ms);
    assert_eq!(comfort.order_position, 0);

    // Out-of-scale ratings and unknown participants are refused; nothing is stored.
    let bad = vec![("comfort".to_string(), 6u8)];
    assert!(matches!(
        store.submit_ratings(&p.token, c0, 0, &bad).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        store.submit_ratings("nobody", c0, 0, &first).await,
        Err(StoreError::NotFound(_))
    ));
    // A completed participant cannot change anything.
    store.complete(&p.token).await.unwrap();
    assert!(matches!(
        store.submit_ratings(&p.token, c0, 0, &first).await,
        Err(StoreError::Conflict(_))
    ));
    assert_eq!(store.export(&study.id).await.unwrap().len(), 2);
    let (ratings, excluded) = store.ratings_for_results(&study).await.unwrap();
    assert_eq!((ratings.len(), excluded), (2, 0));
}

/// A participant who fails the attention check is left out of the results.
async fn failed_attention_checks_are_excluded(store: Store) {
    let v = video(&store, 9).await;
    let study = store
        .create_study(&NewStudy {
            name: "attention".into(),
            seed: 2,
            baseline: "dwa".into(),
            attention_check: true,
            conditions: vec![("dwa".into(), "corridor".into(), v)],
        })
        .await
        .unwrap();
    let parts = store.add_participants(&study.id, 2).await.unwrap();
    let c = &parts[0].order()[0];
    for (p, attention) in parts.iter().zip([4u8, 2]) {
        let mut form = vec![("comfort".to_string(), 5u8)];
        form.push((survey::store::ATTENTION_ITEM.to_string(), attention));
        store.submit_ratings(&p.token, c, 0, &form).await.unwrap();
    }
    let (ratings, excluded) = store.ratings_for_results(&study).await.unwrap();
    assert_eq!(excluded, 1);
    assert_eq!(
        ratings.len(),
        1,
        "the passing participant's comfort rating only"
    );
    assert_eq!(ratings[0].participant, parts[0].token);
}

async fn bad_studies_are_refused(store: Store) {
    let v = video(&store, 1).await;
    let mk = |baseline: &str, conds: Vec<(String, String, String)>| NewStudy {
        name: "x".into(),
        seed: 1,
        baseline: baseline.into(),
        attention_check: true,
        conditions: conds,
    };
    let c = |m: &str, s: &str, v: &str| (m.to_string(), s.to_string(), v.to_string());
    for (study, why) in [
        (mk("dwa", vec![]), "needs at least one video"),
        (mk("teb", vec![c("dwa", "a", &v)]), "baseline"),
        (
            mk("dwa", vec![c("dwa", "a", &v), c("dwa", "a", &v)]),
            "twice",
        ),
        (
            mk("dwa", vec![c("dwa", "a", &"f".repeat(64))]),
            "unknown video",
        ),
    ] {
        let e = store.create_study(&study).await.unwrap_err().to_string();
        assert!(e.contains(why), "{e}");
    }
    assert!(
        store.studies().await.unwrap().is_empty(),
        "nothing half-created"
    );
    assert!(store.add_participants("nope", 1).await.is_err());
}

async fn the_schema_refuses_duplicates_and_bad_ratings(
    store: Store,
    raw: impl AsyncFn(&str) -> bool,
) {
    let study = two_by_two(&store).await;
    let p = &store.add_participants(&study.id, 1).await.unwrap()[0];
    let c = &p.order()[0];
    store
        .submit_ratings(&p.token, c, 0, &[("comfort".to_string(), 2)])
        .await
        .unwrap();
    // Written past the store's own checks: the schema itself refuses.
    let row = |item: &str, rating: i64| {
        format!(
            "INSERT INTO ratings VALUES ('{}', '{c}', '{item}', {rating}, 0, 0, 0, 0)",
            p.token
        )
    };
    assert!(
        !raw(&row("comfort", 3)).await,
        "a duplicate (participant, video, item) is refused"
    );
    assert!(!raw(&row("predictability", 6)).await, "a 6 is refused");
    assert!(!raw(&row("predictability", 0)).await, "a 0 is refused");
    assert!(
        raw(&row("predictability", 5)).await,
        "a valid row goes in (so the statements above were well-formed)"
    );
    assert_eq!(store.export(&study.id).await.unwrap().len(), 2);
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_study_orders_ratings_and_export(pool: SqlitePool) {
    study_orders_ratings_and_export(Store::from_pool(Pool::Sqlite(pool))).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn postgres_study_orders_ratings_and_export(pool: PgPool) {
    study_orders_ratings_and_export(Store::from_pool(Pool::Postgres(pool))).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_bad_studies_are_refused(pool: SqlitePool) {
    bad_studies_are_refused(Store::from_pool(Pool::Sqlite(pool))).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn postgres_bad_studies_are_refused(pool: PgPool) {
    bad_studies_are_refused(Store::from_pool(Pool::Postgres(pool))).await
}

/// Runs a statement straight on the pool (past the store's checks).
async fn raw_ok(pool: &Pool, q: &str) -> bool {
    let q = sqlx::AssertSqlSafe(q.to_string());
    match pool {
        Pool::Sqlite(p) => sqlx::query(q).execute(p).await.is_ok(),
        Pool::Postgres(p) => sqlx::query(q).execute(p).await.is_ok(),
    }
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_schema_refuses_duplicates_and_bad_ratings(pool: SqlitePool) {
    let pool = Pool::Sqlite(pool);
    let store = Store::from_pool(pool.clone());
    the_schema_refuses_duplicates_and_bad_ratings(store, async |q: &str| raw_ok(&pool, q).await)
        .await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn postgres_schema_refuses_duplicates_and_bad_ratings(pool: PgPool) {
    let pool = Pool::Postgres(pool);
    let store = Store::from_pool(pool.clone());
    the_schema_refuses_duplicates_and_bad_ratings(store, async |q: &str| raw_ok(&pool, q).await)
        .await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_failed_attention_checks_are_excluded(pool: SqlitePool) {
    failed_attention_checks_are_excluded(Store::from_pool(Pool::Sqlite(pool))).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn postgres_failed_attention_checks_are_excluded(pool: PgPool) {
    failed_attention_checks_are_excluded(Store::from_pool(Pool::Postgres(pool))).await
}

/// Serving a participant a video's page three times leaves one record: the
/// first serve stays (the watch-time rule's clock), the last moves, the
/// serves are counted; the export carries all three.
async fn one_view_per_participant_and_video(store: Store) {
    let study = two_by_two(&store).await;
    let p = &store.add_participants(&study.id, 1).await.unwrap()[0];
    let c0 = &p.order()[0];
    assert_eq!(store.view(&p.token, c0).await.unwrap(), None);
    store.record_view(&p.token, c0).await.unwrap();
    let first = store.view(&p.token, c0).await.unwrap().unwrap();
    assert_eq!(first.serves, 1);
    assert_eq!(first.last_served_ms, Some(first.first_served_ms));
    for _ in 0..2 {
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        store.record_view(&p.token, c0).await.unwrap();
    }
    let v = store.view(&p.token, c0).await.unwrap().unwrap();
    assert_eq!(v.serves, 3);
    assert_eq!(v.first_served_ms, first.first_served_ms);
    assert!(
        v.last_served_ms.unwrap() >= first.first_served_ms + 10,
        "{v:?}"
    );
    let (served, _) = store.watch_times(&p.token, c0).await.unwrap();
    assert_eq!(served, Some(first.first_served_ms));
    // Another video of the same participant is its own record.
    store.record_view(&p.token, &p.order()[1]).await.unwrap();
    assert_eq!(store.view(&p.token, c0).await.unwrap().unwrap().serves, 3);
    store
        .submit_ratings(&p.token, c0, 0, &[("comfort".to_string(), 3u8)])
        .await
        .unwrap();
    let row = &store.export(&study.id).await.unwrap()[0];
    assert_eq!(row.video_served_ms, Some(v.first_served_ms));
    assert_eq!(row.video_last_served_ms, v.last_served_ms);
    assert_eq!(row.video_serves, Some(3));
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_one_view_per_participant_and_video(pool: SqlitePool) {
    one_view_per_participant_and_video(Store::from_pool(Pool::Sqlite(pool))).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn postgres_one_view_per_participant_and_video(pool: PgPool) {
    one_view_per_participant_and_video(Store::from_pool(Pool::Postgres(pool))).await
}

/// The wait the page shows is exactly when the server's rule starts to hold.
#[test]
fn the_wait_ends_when_the_watch_time_rule_holds() {
    use survey::store::{watch_wait_ms, watched_enough};
    assert_eq!(watch_wait_ms(None, Some(1000), 5), None);
    for (served, duration, now) in [
        (1000, Some(2000), 1000),
        (1000, Some(2000), 2200),
        (1000, Some(2000), 9000),
        (1000, None, 1000),
        (0, Some(400), 0),
    ] {
        let wait = watch_wait_ms(Some(served), duration, now).unwrap();
        assert!(wait >= 0);
        assert!(watched_enough(Some(served), duration, now + wait));
        if wait > 0 {
            assert!(!watched_enough(Some(served), duration, now + wait - 1));
        }
    }
}
