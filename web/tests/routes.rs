//! Route tests: the whole portal router driven with `tower::ServiceExt::oneshot`
//! on a fresh database per test from `#[sqlx::test]` (SQLite and PostgreSQL):
//! login, CSRF, uploads (type, size), Range serving, path traversal, study
//! creation, the participant flow, bad ratings, resubmission, results and CSV.

use axum::body::Body;
use axum::http::{HeaderMap, Request, StatusCode, header};
use http_body_util::BodyExt;
use sqlx::{PgPool, SqlitePool};
use survey::store::{Pool, Store};
use tower::ServiceExt;
use web::{AppState, PortalConfig, router};

const PASSWORD: &str = "correct horse battery";

struct Portal {
    state: AppState,
    _media: TempDir,
}

struct TempDir(std::path::PathBuf);
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

struct Res {
    status: StatusCode,
    headers: HeaderMap,
    body: String,
    bytes: Vec<u8>,
}

impl Res {
    fn location(&self) -> &str {
        self.headers
            .get(header::LOCATION)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
    }
    /// The value of `name=` from Set-Cookie headers.
    fn cookie(&self, name: &str) -> Option<(String, String)> {
        self.headers
            .get_all(header::SET_COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .find(|c| c.starts_with(&format!("{name}=")))
            .map(|c| {
                let v = c[name.len() + 1..].split(';').next().unwrap().to_string();
                (v, c.to_string())
            })
    }
    /// The first hidden csrf field's value in the page.
    fn csrf(&self) -> String {
        let at = self
            .body
            .find("name=\"csrf\" value=\"")
            .expect("a csrf field");
        let rest = &self.body[at + 19..];
        rest[..rest.find('"').unwrap()].to_string()
    }
}

impl Portal {
    async fn new(store: Store) -> Portal {
        Portal::with(store, |_| {}).await
    }

    /// A portal whose configuration `tweak` changes from the tests' defaults.
    async fn with(store: Store, tweak: impl FnOnce(&mut PortalConfig)) -> Portal {
        let dir =
            std::env::temp_dir().join(format!("tether-routes-{}", survey::store::random_token(6)));
        let mut cfg = PortalConfig::new(dir.join("media"));
        cfg.max_upload_bytes = 4096;
        // The doubling delay after wrong passwords, kept short here.
        cfg.login_base_delay = std::time::Duration::from_millis(1);
        tweak(&mut cfg);
        web::auth::ensure_admin_password(&store, Some(PASSWORD))
            .await
            .unwrap();
        Portal {
            state: AppState::new(store, cfg).unwrap(),
            _media: TempDir(dir),
        }
    }

    async fn send(&self, req: Request<Body>) -> Res {
        let res = router(self.state.clone()).oneshot(req).await.unwrap();
        let (parts, body) = res.into_parts();
        let bytes = body.collect().await.unwrap().to_bytes().to_vec();
        Res {
            status: parts.status,
            headers: parts.headers,
            body: String::from_utf8_lossy(&bytes).into_owned(),
            bytes,
        }
    }

    async fn get(&self, uri: &str, cookie: &str) -> Res {
        let req = Request::get(uri).header(header::COOKIE, cookie);
        self.send(req.body(Body::empty()).unwrap()).await
    }

    async fn post_form(&self, uri: &str, cookie: &str, form: &[(&str, &str)]) -> Res {
        let body = serde_urlencoded::to_string(form).unwrap();
        let req = Request::post(uri)
            .header(header::COOKIE, cookie)
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded");
        self.send(req.body(Body::from(body)).unwrap()).await
    }

    async fn upload(&self, cookie: &str, csrf: Option<&str>, name: &str, data: &[u8]) -> Res {
        let b = "XBOUNDARYX";
        let mut body = Vec::new();
        if let Some(c) = csrf {
            body.extend_from_slice(
                format!("--{b}\r\nContent-Disposition: form-data; name=\"csrf\"\r\n\r\n{c}\r\n")
                    .as_bytes(),
            );
        }
        body.extend_from_slice(
            format!(
                "--{b}\r\nContent-Disposition: form-data; name=\"video\"; filename=\"{name}\"\r\n\
                 Content-Type: video/webm\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(data);
        body.extend_from_slice(format!("\r\n--{b}--\r\n").as_bytes());
        let req = Request::post("/admin/videos")
            .header(header::COOKIE, cookie)
            .header(
                header::CONTENT_TYPE,
                format!("multipart/form-data; boundary={b}"),
            );
        self.send(req.body(Body::from(body)).unwrap()).await
    }

    /// Logs in; returns the Cookie header value and the session's CSRF token.
    async fn login(&self) -> (String, String) {
        self.login_with(PASSWORD).await
    }

    async fn login_with(&self, password: &str) -> (String, String) {
        let page = self.get("/admin/login", "").await;
        let (login_csrf, _) = page.cookie("tether_login_csrf").unwrap();
        let cookie = format!("tether_login_csrf={login_csrf}");
        let res = self
            .post_form(
                "/admin/login",
                &cookie,
                &[("csrf", &page.csrf()), ("password", password)],
            )
            .await;
        assert_eq!(res.status, StatusCode::SEE_OTHER, "{}", res.body);
        let (session, _) = res.cookie("tether_session").unwrap();
        let cookie = format!("tether_session={session}");
        let home = self.get("/admin", &cookie).await;
        assert_eq!(home.status, StatusCode::OK);
        (cookie, home.csrf())
    }
}

/// A WebM file of 1 ms (see [`webm_of`]).
fn webm(tag: u8) -> Vec<u8> {
    webm_of(tag, 1.0)
}

/// The smallest WebM the portal takes: the EBML header (doctype "webm"),
/// then a Segment holding its Info (TimestampScale 1 ms, Duration
/// `duration_ms`) and a Void element carrying `tag` (one file per tag).
fn webm_of(tag: u8, duration_ms: f64) -> Vec<u8> {
    let mut v = vec![0x1A, 0x45, 0xDF, 0xA3, 0x87, 0x42, 0x82, 0x84];
    v.extend_from_slice(b"webm");
    v.extend_from_slice(&[0x18, 0x53, 0x80, 0x67, 0x9A]); // Segment, 26 bytes
    v.extend_from_slice(&[0x15, 0x49, 0xA9, 0x66, 0x92]); // Info, 18 bytes
    v.extend_from_slice(&[0x2A, 0xD7, 0xB1, 0x83, 0x0F, 0x42, 0x40]); // 1e6 ns
    v.extend_from_slice(&[0x44, 0x89, 0x88]); // Duration, f64
    v.extend_from_slice(&duration_ms.to_be_bytes());
    v.extend_from_slice(&[0xEC, 0x81, tag]); // Void
    v
}

/// The form of one video, every item rated 3.
fn all_threes(csrf: &str) -> Vec<(&'static str, String)> {
    let mut form = vec![("csrf", csrf.to_string())];
    form.extend(survey::questionnaire::Item::ALL.map(|i| (i.key(), "3".to_string())));
    form
}

async fn login_and_csrf_are_enforced(p: Portal) {
    // Admin pages redirect to the login form without a session.
    let res = p.get("/admin", "").await;
    assert_eq!(res.status, StatusCode::SEE_OTHER);
    assert_eq!(res.location(), "/admin/login");
    assert_eq!(
        p.get("/admin", "tether_session=forged").await.status,
        StatusCode::SEE_OTHER
    );

    let page = p.get("/admin/login", "").await;
    let (login_csrf, _) = page.cookie("tether_login_csrf").unwrap();
    let cookie = format!("tether_login_csrf={login_csrf}");
    // No CSRF token, a wrong one, a wrong password.
    let res = p
        .post_form("/admin/login", &cookie, &[("password", PASSWORD)])
        .await;
    assert_eq!(res.status, StatusCode::FORBIDDEN);
    let res = p
        .post_form(
            "/admin/login",
            &cookie,
            &[("csrf", "0000"), ("password", PASSWORD)],
        )
        .await;
    assert_eq!(res.status, StatusCode::FORBIDDEN);
    let res = p
        .post_form(
            "/admin/login",
            &cookie,
            &[("csrf", &page.csrf()), ("password", "wrong password")],
        )
        .await;
    assert_eq!(res.status, StatusCode::UNAUTHORIZED);
    assert!(res.body.contains("wrong password"));
    assert!(res.cookie("tether_session").is_none());

    let res = p
        .post_form(
            "/admin/login",
            &cookie,
            &[("csrf", &page.csrf()), ("password", PASSWORD)],
        )
        .await;
    assert_eq!(res.status, StatusCode::SEE_OTHER);
    let (_, raw) = res.cookie("tether_session").unwrap();
    for attr in ["HttpOnly", "Secure", "SameSite=Strict", "Path=/"] {
        assert!(raw.contains(attr), "{raw}");
    }

    // Admin POSTs need the session's CSRF token.
    let (cookie, csrf) = p.login().await;
    let res = p
        .post_form(
            "/admin/studies",
            &cookie,
            &[("name", "x"), ("videos", ""), ("baseline", "dwa")],
        )
        .await;
    assert_eq!(res.status, StatusCode::FORBIDDEN);
    let res = p
        .post_form("/admin/logout", &cookie, &[("csrf", &csrf)])
        .await;
    assert_eq!(res.status, StatusCode::SEE_OTHER);
    assert_eq!(
        p.get("/admin", &cookie).await.status,
        StatusCode::SEE_OTHER,
        "logged out"
    );
}

async fn uploads_media_and_the_study_flow(p: Portal) {
    let (cookie, csrf) = p.login().await;

    // Uploads: checked by content and size, CSRF first.
    let res = p.upload(&cookie, None, "a.webm", &webm(1)).await;
    assert_eq!(res.status, StatusCode::FORBIDDEN);
    let res = p
        .upload(
            &cookie,
            Some(&csrf),
            "evil.webm",
            b"<html><script>alert(1)</script>",
        )
        .await;
    assert_eq!(
        res.status,
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "{}",
        res.body
    );
    let res = p
        .upload(&cookie, Some(&csrf), "big.webm", &vec![0x1A; 5000])
        .await;
    assert_eq!(res.status, StatusCode::PAYLOAD_TOO_LARGE, "{}", res.body);
    for tag in [1u8, 2] {
        let res = p
            .upload(
                &cookie,
                Some(&csrf),
                &format!("../../v{tag}.webm"),
                &webm(tag),
            )
            .await;
        assert_eq!(res.status, StatusCode::SEE_OTHER, "{}", res.body);
    }
    let videos = p.state.store.videos().await.unwrap();
    assert_eq!(videos.len(), 2);
    assert!(videos.iter().all(|v| !v.original_name.contains('/')));
    let files: Vec<String> = std::fs::read_dir(&p.state.config.media_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(files.len(), 2, "no temporary files left: {files:?}");

    // Serving: whole, ranges, bad names.
    let name = videos[0].file_name();
    let res = p.get(&format!("/media/{name}"), "").await;
    assert_eq!(res.status, StatusCode::OK);
    assert_eq!(res.bytes.len(), videos[0].bytes as usize);
    assert_eq!(res.headers[header::CONTENT_TYPE], "video/webm");
    let req = Request::get(format!("/media/{name}"))
        .header(header::RANGE, "bytes=4-13")
        .body(Body::empty())
        .unwrap();
    let res = p.send(req).await;
    assert_eq!(res.status, StatusCode::PARTIAL_CONTENT);
    assert_eq!(res.bytes.len(), 10);
    assert_eq!(
        res.headers[header::CONTENT_RANGE],
        format!("bytes 4-13/{}", videos[0].bytes)
    );
    for (uri, code) in [
        ("/media/..%2F..%2Fetc%2Fpasswd", StatusCode::BAD_REQUEST),
        ("/media/portal.db", StatusCode::BAD_REQUEST),
        (
            &format!("/media/{}.webm", "0".repeat(64)) as &str,
            StatusCode::NOT_FOUND,
        ),
        (
            &format!("/media/{}.mp4", videos[0].sha256),
            StatusCode::NOT_FOUND,
        ),
    ] {
        assert_eq!(p.get(uri, "").await.status, code, "{uri}");
    }

    // A study whose name would be markup if not escaped.
    let lines = format!(
        "dwa, corridor, {}\ntd3oe, corridor, {}",
        &videos[0].sha256[..10],
        &videos[1].sha256[..10]
    );
    let res = p
        .post_form(
            "/admin/studies",
            &cookie,
            &[
                ("csrf", &csrf),
                ("name", "<script>alert(1)</script>"),
                ("videos", &lines),
                ("baseline", "dwa"),
                ("seed", "3"),
            ],
        )
        .await;
    assert_eq!(res.status, StatusCode::SEE_OTHER, "{}", res.body);
    let study_url = res.location().to_string();
    let study_id = study_url.rsplit('/').next().unwrap().to_string();
    let res = p
        .post_form(
            "/admin/studies",
            &cookie,
            &[
                ("csrf", &csrf),
                ("name", "bad"),
                ("videos", "dwa, corridor"),
                ("baseline", "dwa"),
            ],
        )
        .await;
    assert_eq!(res.status, StatusCode::BAD_REQUEST);
    assert!(res.body.contains("expected `method, scenario, video`"));

    let add = format!("{study_url}/participants");
    let res = p
        .post_form(&add, &cookie, &[("csrf", &csrf), ("count", "lots")])
        .await;
    assert_eq!(res.status, StatusCode::BAD_REQUEST);
    let res = p
        .post_form(&add, &cookie, &[("csrf", &csrf), ("count", "2")])
        .await;
    assert_eq!(res.status, StatusCode::SEE_OTHER);
    let page = p.get(&study_url, &cookie).await;
    assert!(
        page.body.contains("&#60;script&#62;alert(1)"),
        "{}",
        page.body
    );
    assert!(!page.body.contains("<script>alert(1)"));
    let parts = p.state.store.participants(&study_id).await.unwrap();
    assert_eq!(parts.len(), 2);

    // Participants: bad and missing tokens.
    assert_eq!(p.get("/s/nope", "").await.status, StatusCode::NOT_FOUND);
    assert_eq!(
        p.get(&format!("/s/{}", "a".repeat(48)), "").await.status,
        StatusCode::NOT_FOUND
    );
    assert_eq!(p.get("/s/", "").await.status, StatusCode::NOT_FOUND);

    // Two participants rate both videos; the first resubmits one form.
    let ratings = [
        [[4, 4, 5, 3, 4, 5], [2, 3, 2, 2, 3, 2]],
        [[5, 4, 4, 4, 5, 5], [3, 3, 2, 1, 2, 3]],
    ];
    let items = survey::questionnaire::Item::ALL.map(|i| i.key());
    for (k, part) in parts.iter().enumerate() {
        let t = &part.token;
        let consent = p.get(&format!("/s/{t}"), "").await;
        assert_eq!(consent.status, StatusCode::OK);
        assert!(consent.body.contains("&#60;script&#62;"));
        let c = consent.csrf();
        assert_eq!(
            p.post_form(&format!("/s/{t}/consent"), "", &[("consent", "yes")])
                .await
                .status,
            StatusCode::FORBIDDEN
        );
        let res = p
            .post_form(
                &format!("/s/{t}/consent"),
                "",
                &[("csrf", &c), ("consent", "yes")],
            )
            .await;
        assert_eq!(res.location(), format!("/s/{t}/v/0"));
        // Skipping ahead is redirected back, and refused by POST.
        assert_eq!(
            p.get(&format!("/s/{t}/v/1"), "").await.location(),
            format!("/s/{t}/v/0")
        );
        let mut ahead: Vec<(&str, &str)> = vec![("csrf", &c)];
        ahead.extend(items.iter().map(|i| (*i, "3")));
        let res = p.post_form(&format!("/s/{t}/v/1"), "", &ahead).await;
        assert_eq!(res.status, StatusCode::CONFLICT);
        assert!(res.body.contains("in order"));
        let order = part.order();
        for (pos, condition) in order.iter().enumerate() {
            let page = p.get(&format!("/s/{t}/v/{pos}"), "").await;
            assert_eq!(page.status, StatusCode::OK);
            assert!(page.body.contains("Robot "), "blinded label");
            assert!(!page.body.contains("td3oe") && !page.body.contains(">dwa<"));
            assert!(page.body.contains(&format!("Video {} of 2", pos + 1)));
            assert!(page.body.contains("id=\"questions\" disabled"));
            let method = &p
                .state
                .store
                .conditions(&study_id)
                .await
                .unwrap()
                .into_iter()
                .find(|c| &c.id == condition)
                .unwrap()
                .method;
            let values = ratings[k][usize::from(method == "td3oe")];
            let mut form: Vec<(&str, String)> = vec![("csrf", c.clone())];
            form.extend(items.iter().zip(values).map(|(i, v)| (*i, v.to_string())));
            // A 6, a missing item: 400, nothing stored.
            let mut bad = form.clone();
            bad[1].1 = "6".into();
            let bad: Vec<(&str, &str)> = bad.iter().map(|(a, b)| (*a, b.as_str())).collect();
            let res = p.post_form(&format!("/s/{t}/v/{pos}"), "", &bad).await;
            assert_eq!(res.status, StatusCode::BAD_REQUEST);
            assert!(res.body.contains("outside the 1-5 scale"), "{}", res.body);
            let short: Vec<(&str, &str)> =
                form[..4].iter().map(|(a, b)| (*a, b.as_str())).collect();
            let res = p.post_form(&format!("/s/{t}/v/{pos}"), "", &short).await;
            assert_eq!(res.status, StatusCode::BAD_REQUEST);
            if k == 0 && pos == 0 {
                // A first answer, changed before moving on: updated, not duplicated.
                let mut first = form.clone();
                first[1].1 = "1".into();
                let first: Vec<(&str, &str)> =
                    first.iter().map(|(a, b)| (*a, b.as_str())).collect();
                let res = p.post_form(&format!("/s/{t}/v/{pos}"), "", &first).await;
                assert_eq!(res.status, StatusCode::SEE_OTHER);
                // Resuming: the link now leads to the next video.
                assert_eq!(
                    p.get(&format!("/s/{t}"), "").await.location(),
                    format!("/s/{t}/v/1")
                );
            }
            let good: Vec<(&str, &str)> = form.iter().map(|(a, b)| (*a, b.as_str())).collect();
            let res = p.post_form(&format!("/s/{t}/v/{pos}"), "", &good).await;
            assert_eq!(res.status, StatusCode::SEE_OTHER, "{}", res.body);
            let next = if pos == 0 {
                format!("/s/{t}/v/1")
            } else {
                format!("/s/{t}/done")
            };
            assert_eq!(res.location(), next);
        }
        assert_eq!(
            p.get(&format!("/s/{t}/done"), "").await.status,
            StatusCode::OK
        );
        // Completed: changes are refused clearly.
        let res = p.post_form(&format!("/s/{t}/v/0"), "", &ahead).await;
        assert_eq!(res.status, StatusCode::CONFLICT);
        assert!(res.body.contains("completed the study"), "{}", res.body);
    }

    // Results: MOS of exactly these ratings; CSV has every rating once.
    let res = p.get(&format!("{study_url}/results.json"), &cookie).await;
    assert_eq!(res.status, StatusCode::OK, "{}", res.body);
    let json: serde_json::Value = serde_json::from_str(&res.body).unwrap();
    let mos = |method: &str, item: &str| {
        json["mos"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["method"] == method && c["item"] == item)
            .map(|c| c["cell"]["mos"].as_f64().unwrap())
            .unwrap()
    };
    for (j, item) in items.iter().enumerate() {
        let dwa = (ratings[0][0][j] + ratings[1][0][j]) as f64 / 2.0;
        let td3oe = (ratings[0][1][j] + ratings[1][1][j]) as f64 / 2.0;
        assert!((mos("dwa", item) - dwa).abs() < 1e-12, "{item}");
        assert!((mos("td3oe", item) - td3oe).abs() < 1e-12, "{item}");
    }
    assert_eq!(json["participants_in_results"], 2);
    let page = p.get(&format!("{study_url}/results"), &cookie).await;
    assert_eq!(page.status, StatusCode::OK);
    assert!(page.body.contains("4.50 ["), "dwa perceived safety 4.5");
    assert_eq!(
        p.get(&format!("{study_url}/results?baseline=nope"), &cookie)
            .await
            .status,
        StatusCode::BAD_REQUEST
    );
    let csv = p.get(&format!("{study_url}/ratings.csv"), &cookie).await;
    assert_eq!(csv.status, StatusCode::OK);
    let lines: Vec<&str> = csv.body.lines().collect();
    assert_eq!(lines.len(), 1 + 2 * 2 * 6, "header + every rating once");
    assert!(lines[0].starts_with("participant,participant_number,video_sha256"));
    let header: Vec<&str> = lines[0].split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let cells = |l: &&str| l.split(',').map(str::to_string).collect::<Vec<_>>();
    let revised = lines[1..]
        .iter()
        .filter(|l| cells(l)[col("revisions")] == "1")
        .count();
    assert!(
        lines[1..]
            .iter()
            .all(|l| cells(l)[col("early")] == "false"
                && !cells(l)[col("video_served_ms")].is_empty()),
        "every rating came after its page was served: {}",
        csv.body
    );
    assert_eq!(
        revised, 6,
        "the resubmitted form's six ratings have one revision"
    );
    assert_eq!(
        p.get(&format!("{study_url}/ratings.csv"), "").await.status,
        StatusCode::SEE_OTHER
    );
}

async fn oversized_forms_are_refused(p: Portal) {
    let (cookie, csrf) = p.login().await;
    let big = "x".repeat(web::FORM_BODY_LIMIT + 10);
    let res = p
        .post_form(
            "/admin/studies",
            &cookie,
            &[
                ("csrf", &csrf),
                ("name", &big),
                ("videos", ""),
                ("baseline", "dwa"),
            ],
        )
        .await;
    assert_eq!(res.status, StatusCode::PAYLOAD_TOO_LARGE);
}

fn sqlite(pool: SqlitePool) -> Store {
    Store::from_pool(Pool::Sqlite(pool))
}
fn postgres(pool: PgPool) -> Store {
    Store::from_pool(Pool::Postgres(pool))
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_login_and_csrf_are_enforced(pool: SqlitePool) {
    login_and_csrf_are_enforced(Portal::new(sqlite(pool)).await).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_uploads_media_and_the_study_flow(pool: SqlitePool) {
    uploads_media_and_the_study_flow(Portal::new(sqlite(pool)).await).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn postgres_uploads_media_and_the_study_flow(pool: PgPool) {
    uploads_media_and_the_study_flow(Portal::new(postgres(pool)).await).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_oversized_forms_are_refused(pool: SqlitePool) {
    oversized_forms_are_refused(Portal::new(sqlite(pool)).await).await
}

/// Every response has the security headers; the portal's scripts are files
/// (the policy allows no inline script, and no template has one).
async fn responses_are_hardened(p: Portal) {
    for uri in ["/admin/login", "/nonexistent", "/static/video.js"] {
        let r = p.get(uri, "").await;
        let csp = r.headers[header::CONTENT_SECURITY_POLICY].to_str().unwrap();
        assert!(
            csp.contains("script-src 'self'") && !csp.contains("script-src 'self' 'unsafe-inline'"),
            "{uri}: {csp}"
        );
        assert!(csp.contains("frame-ancestors 'none'"), "{csp}");
        assert_eq!(
            r.headers[header::X_CONTENT_TYPE_OPTIONS],
            "nosniff",
            "{uri}"
        );
        assert_eq!(r.headers[header::REFERRER_POLICY], "same-origin", "{uri}");
        assert_eq!(r.headers[header::X_FRAME_OPTIONS], "DENY", "{uri}");
    }
    let js = p.get("/static/video.js", "").await;
    assert_eq!(js.status, StatusCode::OK);
    assert!(
        js.headers[header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with("text/javascript")
    );
    assert!(js.body.contains("'ended'"), "{}", js.body);
    assert_eq!(
        p.get("/static/../Cargo.toml", "").await.status,
        StatusCode::NOT_FOUND
    );
    let templates = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("templates");
    for e in std::fs::read_dir(templates).unwrap().flatten() {
        let text = std::fs::read_to_string(e.path()).unwrap();
        for (i, _) in text.match_indices("<script") {
            let tag = &text[i..i + text[i..].find('>').unwrap()];
            assert!(
                tag.contains("src=\"/static/"),
                "inline script in {}: {tag}",
                e.path().display()
            );
        }
    }
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_responses_are_hardened(pool: SqlitePool) {
    responses_are_hardened(Portal::new(sqlite(pool)).await).await
}

/// `/` goes to the admin login, or, with a welcome configured, says what
/// the portal shows (escaped, paragraph by paragraph), publicly.
#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn the_front_page_is_the_login_or_the_welcome(pool: SqlitePool) {
    let p = Portal::new(sqlite(pool.clone())).await;
    let r = p.get("/", "").await;
    assert_eq!(r.status, StatusCode::SEE_OTHER);
    assert_eq!(r.location(), "/admin");
    drop(p);
    let p = Portal::with(sqlite(pool), |c| {
        c.welcome = Some("Table I compares DWA\nwith <b>RL+OE</b>.\n\nThe second paragraph.".into())
    })
    .await;
    let r = p.get("/", "").await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(
        r.body
            .contains("<p>Table I compares DWA with &#60;b&#62;RL+OE&#60;/b&#62;.</p>"),
        "{}",
        r.body
    );
    assert!(
        r.body.contains("<p>The second paragraph.</p>"),
        "{}",
        r.body
    );
}

/// A server error's details go to the log, not to the client.
#[test]
fn a_server_error_page_tells_no_internals() {
    use axum::response::IntoResponse;
    let res =
        web::AppError::Internal("error returned from database: no such table: secrets".into())
            .into_response();
    assert_eq!(res.status(), StatusCode::INTERNAL_SERVER_ERROR);
    let body = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap()
        .block_on(res.into_body().collect())
        .unwrap()
        .to_bytes();
    let body = String::from_utf8_lossy(&body);
    assert!(
        !body.contains("secrets") && !body.contains("database"),
        "{body}"
    );
    assert!(body.contains("reference"), "{body}");
}

/// Past the burst of attempts, a login is refused with 429 before the
/// password is checked, the right one too.
async fn login_attempts_are_limited(p: Portal) {
    let page = p.get("/admin/login", "").await;
    let (csrf, _) = page.cookie("tether_login_csrf").unwrap();
    let cookie = format!("tether_login_csrf={csrf}");
    let attempt = |password: &'static str| {
        let (cookie, csrf) = (cookie.clone(), csrf.clone());
        let p = &p;
        async move {
            p.post_form(
                "/admin/login",
                &cookie,
                &[("csrf", &csrf), ("password", password)],
            )
            .await
        }
    };
    for _ in 0..5 {
        assert_eq!(attempt("wrong").await.status, StatusCode::UNAUTHORIZED);
    }
    let r = attempt("wrong").await;
    assert_eq!(r.status, StatusCode::TOO_MANY_REQUESTS, "{}", r.body);
    let retry: u64 = r.headers[header::RETRY_AFTER]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=60).contains(&retry), "{retry}");
    assert_eq!(
        attempt(PASSWORD).await.status,
        StatusCode::TOO_MANY_REQUESTS
    );
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_login_attempts_are_limited(pool: SqlitePool) {
    login_attempts_are_limited(Portal::new(sqlite(pool)).await).await
}

/// A session ends after the idle timeout without a request, and every
/// session ends when the password changes (the changer gets a new one).
async fn sessions_idle_out_and_end_with_the_password(p: Portal) {
    let (a, _) = p.login().await;
    assert_eq!(p.get("/admin", &a).await.status, StatusCode::OK);
    // Requests keep it alive past the timeout...
    for _ in 0..4 {
        tokio::time::sleep(std::time::Duration::from_millis(300)).await;
        assert_eq!(p.get("/admin", &a).await.status, StatusCode::OK);
    }
    // ...silence ends it.
    tokio::time::sleep(std::time::Duration::from_millis(1300)).await;
    let res = p.get("/admin", &a).await;
    assert_eq!(res.status, StatusCode::SEE_OTHER);
    assert_eq!(res.location(), "/admin/login");

    let (a, csrf_a) = p.login().await;
    let (b, _) = p.login().await;
    let change = |current: &'static str, new: &'static str, confirm: &'static str| {
        let (a, csrf_a) = (a.clone(), csrf_a.clone());
        let p = &p;
        async move {
            p.post_form(
                "/admin/password",
                &a,
                &[
                    ("csrf", &csrf_a),
                    ("current", current),
                    ("new", new),
                    ("confirm", confirm),
                ],
            )
            .await
        }
    };
    const NEW: &str = "a new long passphrase";
    let r = change("wrong", NEW, NEW).await;
    assert_eq!(r.status, StatusCode::FORBIDDEN, "{}", r.body);
    assert!(r.body.contains("current password is wrong"), "{}", r.body);
    let r = change(PASSWORD, NEW, "something else").await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST);
    assert!(r.body.contains("differ"), "{}", r.body);
    let r = change(PASSWORD, "short", "short").await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST);
    let r = p
        .post_form(
            "/admin/password",
            &a,
            &[("current", PASSWORD), ("new", NEW), ("confirm", NEW)],
        )
        .await;
    assert_eq!(r.status, StatusCode::FORBIDDEN, "no CSRF token");
    // Nothing so far changed anything: both sessions live.
    assert_eq!(p.get("/admin", &b).await.status, StatusCode::OK);
    let r = change(PASSWORD, NEW, NEW).await;
    assert_eq!(r.status, StatusCode::SEE_OTHER, "{}", r.body);
    let (fresh, _) = r.cookie("tether_session").expect("a new session");
    for old in [&a, &b] {
        assert_eq!(p.get("/admin", old).await.location(), "/admin/login");
    }
    let fresh = format!("tether_session={fresh}");
    assert_eq!(p.get("/admin", &fresh).await.status, StatusCode::OK);
    // The old password no longer logs in; the new one does.
    let page = p.get("/admin/login", "").await;
    let (login_csrf, _) = page.cookie("tether_login_csrf").unwrap();
    let r = p
        .post_form(
            "/admin/login",
            &format!("tether_login_csrf={login_csrf}"),
            &[("csrf", &page.csrf()), ("password", PASSWORD)],
        )
        .await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    p.login_with(NEW).await;
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_sessions_idle_out_and_end_with_the_password(pool: SqlitePool) {
    let p = Portal::with(sqlite(pool), |c| {
        c.session_idle = std::time::Duration::from_secs(1);
        // Seven password checks in a row: more than the login limit's burst.
        c.login_per_minute = 6000;
    })
    .await;
    sessions_idle_out_and_end_with_the_password(p).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn postgres_sessions_idle_out_and_end_with_the_password(pool: PgPool) {
    let p = Portal::with(postgres(pool), |c| {
        c.session_idle = std::time::Duration::from_secs(1);
        // Seven password checks in a row: more than the login limit's burst.
        c.login_per_minute = 6000;
    })
    .await;
    sessions_idle_out_and_end_with_the_password(p).await
}

/// A study of one 2-second video with one consented participant: its link
/// token and CSRF token.
async fn one_video_study(p: &Portal, cookie: &str, csrf: &str) -> (String, String, String) {
    let r = p
        .upload(cookie, Some(csrf), "two.webm", &webm_of(7, 2000.0))
        .await;
    assert_eq!(r.status, StatusCode::SEE_OTHER, "{}", r.body);
    let video = p.state.store.videos().await.unwrap().remove(0);
    assert_eq!(
        video.duration_ms,
        Some(2000),
        "read from the file at upload"
    );
    let r = p
        .post_form(
            "/admin/studies",
            cookie,
            &[
                ("csrf", csrf),
                ("name", "watch"),
                ("videos", &format!("dwa, corridor, {}", video.sha256)),
                ("baseline", "dwa"),
                ("seed", "1"),
            ],
        )
        .await;
    assert_eq!(r.status, StatusCode::SEE_OTHER, "{}", r.body);
    let study_url = r.location().to_string();
    let study_id = study_url.rsplit('/').next().unwrap().to_string();
    p.post_form(
        &format!("{study_url}/participants"),
        cookie,
        &[("csrf", csrf), ("count", "1")],
    )
    .await;
    let t = p.state.store.participants(&study_id).await.unwrap()[0]
        .token
        .clone();
    let c = p.get(&format!("/s/{t}"), "").await.csrf();
    let r = p
        .post_form(
            &format!("/s/{t}/consent"),
            "",
            &[("csrf", &c), ("consent", "yes")],
        )
        .await;
    assert_eq!(r.status, StatusCode::SEE_OTHER);
    (study_url, t, c)
}

fn form_ref<'a>(form: &'a [(&'static str, String)]) -> Vec<(&'a str, &'a str)> {
    form.iter().map(|(a, b)| (*a, b.as_str())).collect()
}

/// A refused form comes back as the video's page: the reason shown, every
/// answer kept, the questions closed and opening in the ms returned.
fn refused_page_keeps_the_answers(body: &str, answer: &str) -> i64 {
    assert!(body.contains("id=\"notice\""), "{body}");
    assert!(body.contains("watch the video to its end"), "{body}");
    assert!(
        body.contains("<video id=\"video\""),
        "the video page: {body}"
    );
    for item in survey::questionnaire::Item::ALL {
        let kept = format!(
            "name=\"{}\" value=\"{answer}\" required checked",
            item.key()
        );
        assert!(body.contains(&kept), "{kept} in {body}");
    }
    assert!(body.contains("id=\"questions\" disabled"), "{body}");
    let ms = body
        .split("data-opens-in-ms=\"")
        .nth(1)
        .and_then(|r| r.split('"').next())
        .expect("when the questions open");
    ms.parse().unwrap()
}

/// The server checks watch time: a form posted before the video's page was
/// served, or sooner after it than the video lasts, is refused and stores
/// nothing; the participant gets the page back with the answers kept and
/// the wait; after the video's duration the form is taken. The page's serves
/// are one record with its first and last time; the video file's range
/// requests are not serves.
async fn early_ratings_are_refused(p: Portal) {
    let (cookie, csrf) = p.login().await;
    let (_, t, c) = one_video_study(&p, &cookie, &csrf).await;
    let form = all_threes(&c);
    let r = p
        .post_form(&format!("/s/{t}/v/0"), "", &form_ref(&form))
        .await;
    assert_eq!(r.status, StatusCode::CONFLICT, "never served: {}", r.body);
    // Never served: the page it comes back as starts the clock.
    let wait = refused_page_keeps_the_answers(&r.body, "3");
    assert_eq!(wait, 2000 - survey::store::WATCH_SLACK_MS);
    let page = p.get(&format!("/s/{t}/v/0"), "").await;
    assert_eq!(page.status, StatusCode::OK);
    assert!(!page.body.contains("id=\"notice\""), "{}", page.body);
    assert!(!page.body.contains("data-opens-in-ms"), "{}", page.body);
    let mut twos = all_threes(&c);
    for (k, v) in twos.iter_mut() {
        if *k != "csrf" {
            *v = "2".into();
        }
    }
    let r = p
        .post_form(&format!("/s/{t}/v/0"), "", &form_ref(&twos))
        .await;
    assert_eq!(
        r.status,
        StatusCode::CONFLICT,
        "served just now: {}",
        r.body
    );
    let wait = refused_page_keeps_the_answers(&r.body, "2");
    assert!(
        (0..2000 - survey::store::WATCH_SLACK_MS).contains(&wait),
        "{wait}"
    );
    assert!(p.state.store.ratings_of(&t).await.unwrap().is_empty());
    // The video file, by ranges: no serve of the page.
    let media = page
        .body
        .split("<source src=\"")
        .nth(1)
        .and_then(|r| r.split('"').next())
        .unwrap()
        .to_string();
    for range in ["bytes=0-3", "bytes=4-"] {
        let req = Request::get(&media).header(header::RANGE, range);
        let res = p.send(req.body(Body::empty()).unwrap()).await;
        assert_eq!(res.status, StatusCode::PARTIAL_CONTENT);
    }
    let cond = p
        .state
        .store
        .participant(&t)
        .await
        .unwrap()
        .unwrap()
        .order()[0]
        .clone();
    let view = p.state.store.view(&t, &cond).await.unwrap().unwrap();
    assert_eq!(view.serves, 3, "{view:?}");
    assert!(view.last_served_ms.unwrap() >= view.first_served_ms);
    // Serving the page again does not restart the clock; 2 s less the slack.
    tokio::time::sleep(std::time::Duration::from_millis(800)).await;
    assert_eq!(
        p.get(&format!("/s/{t}/v/0"), "").await.status,
        StatusCode::OK
    );
    tokio::time::sleep(std::time::Duration::from_millis(
        (2000 - survey::store::WATCH_SLACK_MS + 100 - 800) as u64,
    ))
    .await;
    let r = p
        .post_form(&format!("/s/{t}/v/0"), "", &form_ref(&form))
        .await;
    assert_eq!(r.status, StatusCode::SEE_OTHER, "{}", r.body);
    assert_eq!(p.state.store.ratings_of(&t).await.unwrap().len(), 6);
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_early_ratings_are_refused(pool: SqlitePool) {
    early_ratings_are_refused(Portal::new(sqlite(pool)).await).await
}

#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn postgres_early_ratings_are_refused(pool: PgPool) {
    early_ratings_are_refused(Portal::new(postgres(pool)).await).await
}

/// With `early_ratings = Flag` an early form is stored and the CSV says
/// so, with the time the page was served and the video's duration.
#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_early_ratings_are_flagged_when_so_configured(pool: SqlitePool) {
    let p = Portal::with(sqlite(pool), |c| c.early_ratings = web::EarlyRatings::Flag).await;
    let (cookie, csrf) = p.login().await;
    let (study_url, t, c) = one_video_study(&p, &cookie, &csrf).await;
    assert_eq!(
        p.get(&format!("/s/{t}/v/0"), "").await.status,
        StatusCode::OK
    );
    let form = all_threes(&c);
    let r = p
        .post_form(&format!("/s/{t}/v/0"), "", &form_ref(&form))
        .await;
    assert_eq!(r.status, StatusCode::SEE_OTHER, "{}", r.body);
    let csv = p.get(&format!("{study_url}/ratings.csv"), &cookie).await;
    let lines: Vec<&str> = csv.body.lines().collect();
    assert_eq!(lines.len(), 7, "{}", csv.body);
    let header: Vec<&str> = lines[0].split(',').collect();
    for l in &lines[1..] {
        let row: std::collections::BTreeMap<&str, &str> =
            header.iter().copied().zip(l.split(',')).collect();
        assert_eq!(row["early"], "true", "{l}");
        assert_eq!(row["video_duration_ms"], "2000");
        let served: i64 = row["video_served_ms"].parse().unwrap();
        let rated: i64 = row["first_rated_ms"].parse().unwrap();
        assert!((0..2000).contains(&(rated - served)), "{l}");
    }
}

/// A video whose container has no readable duration is refused at upload
/// (the watch-time rule needs it), leaving no file behind.
#[sqlx::test(migrator = "survey::store::MIGRATOR")]
async fn sqlite_videos_without_a_duration_are_refused(pool: SqlitePool) {
    let p = Portal::new(sqlite(pool)).await;
    let (cookie, csrf) = p.login().await;
    // The EBML header alone: sniffed as WebM, but no segment, no Duration.
    let mut bare = vec![0x1A, 0x45, 0xDF, 0xA3, 0x87, 0x42, 0x82, 0x84];
    bare.extend_from_slice(b"webm");
    bare.extend_from_slice(&[0xEC, 0x81, 0x01]);
    let r = p.upload(&cookie, Some(&csrf), "bare.webm", &bare).await;
    assert_eq!(r.status, StatusCode::UNSUPPORTED_MEDIA_TYPE, "{}", r.body);
    assert!(r.body.contains("duration"), "{}", r.body);
    assert!(p.state.store.videos().await.unwrap().is_empty());
    let left: Vec<_> = std::fs::read_dir(&p.state.config.media_dir)
        .unwrap()
        .flatten()
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
