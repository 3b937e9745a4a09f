//! The group-commit writer (what `Store::connect` uses for rating
//! submissions) on both backends: many forms at once, one of them refused
//! (its participant has completed the study) in the same groups as the
//! others — the refused one changes nothing, every other one is stored.

use survey::store::{NewStudy, SqliteSync, Store, StoreError, Video, now_ms};

async fn many_forms_at_once_one_refused(store: Store) {
    let sha = "ab".repeat(32);
    store
        .insert_video(&Video {
            sha256: sha.clone(),
            media_type: "video/mp4".into(),
            bytes: 1,
            original_name: "v.mp4".into(),
            uploaded_ms: now_ms(),
            duration_ms: Some(0),
        })
        .await
        .unwrap();
    let study = store
        .create_study(&NewStudy {
            name: "group commit".into(),
            seed: 1,
            baseline: "dwa".into(),
            attention_check: false,
            conditions: vec![("dwa".into(), "corridor".into(), sha)],
        })
        .await
        .unwrap();
    let parts = store.add_participants(&study.id, 64).await.unwrap();
    let cond = parts[0].order()[0].clone();
    store.complete(&parts[7].token).await.unwrap();
    let mut tasks = tokio::task::JoinSet::new();
    for (k, p) in parts.iter().enumerate() {
        let (store, token, cond) = (store.clone(), p.token.clone(), cond.clone());
        tasks.spawn(async move {
            let form = vec![("comfort".to_string(), (k % 5 + 1) as u8)];
            (k, store.submit_ratings(&token, &cond, 0, &form).await)
        });
    }
    while let Some(r) = tasks.join_next().await {
        let (k, r) = r.unwrap();
        match (k, r) {
            (7, Err(StoreError::Conflict(_))) => {}
            (7, other) => panic!("the completed participant's form: {other:?}"),
            (_, Ok(s)) => assert_eq!((s.inserted, s.updated), (1, 0)),
            (k, Err(e)) => panic!("form {k}: {e}"),
        }
    }
    let rows = store.export(&study.id).await.unwrap();
    assert_eq!(rows.len(), 63);
    for r in &rows {
        let k = parts.iter().position(|p| p.token == r.participant).unwrap();
        assert_ne!(k, 7);
        assert_eq!(r.rating, (k % 5 + 1) as i64);
    }
    store.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_group_commit() {
    let dir = std::env::temp_dir().join(format!("tether-gc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let url = format!("sqlite://{}", dir.join("gc.db").display());
    many_forms_at_once_one_refused(Store::connect(&url, SqliteSync::Full).await.unwrap()).await;
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_group_commit() {
    let admin = std::env::var("DATABASE_URL")
        .expect("DATABASE_URL (a PostgreSQL server; bash scripts/test.sh starts one)");
    let name = format!("tether_gc_{}", survey::store::random_token(4));
    let pool = sqlx::PgPool::connect(&admin).await.unwrap();
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .execute(&pool)
        .await
        .unwrap();
    let base = admin.rsplit_once('/').unwrap().0;
    let store = Store::connect(&format!("{base}/{name}"), SqliteSync::Full)
        .await
        .unwrap();
    many_forms_at_once_one_refused(store).await;
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "DROP DATABASE {name} WITH (FORCE)"
    )))
    .execute(&pool)
    .await
    .unwrap();
}
