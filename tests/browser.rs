//! The study end to end in a real browser: Debian's headless Chromium driven
//! through chromedriver (WebDriver, via fantoccini). Two episodes are rendered
//! to WebM by `sim_worker render --video` (DWA and TEB on the corridor
//! scenario) and imported by `server portal --import`; the admin logs in,
//! creates the study and a participant link in the browser; the participant
//! consents, watches each video to its end (the questions stay disabled
//! until then), answers the six items with chosen values (the first video
//! with the mouse, the second with the keyboard only) and finishes; the
//! admin's results page then shows MOS computed from exactly those ratings.
//! The participant skips to each video's last 0.3 s rather than watching it
//! all, which the server's watch-time rule catches: the portal runs with
//! `--early-ratings flag` (the default refuses such ratings) and the CSV
//! must mark every rating `early`.

use fantoccini::{ClientBuilder, Locator, key::Key};
use std::process::Command;
use std::time::Duration;
use survey::questionnaire::Item;
use system_tests::{Proc, bin, free_port, portal_command, temp_dir, wait_for, wait_for_portal};

const PASSWORD: &str = "browser-test-password";

/// The browser tests run one at a time: a Chromium session next to the quick
/// start's training on two cores made page loads slow enough to race.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn render(dir: &std::path::Path, planner: &str) -> std::path::PathBuf {
    let out = dir.join(format!("{planner}_corridor_person.webm"));
    let st = Command::new(bin("sim_worker"))
        .args([
            "render",
            "--scenario",
            "corridor_person",
            "--planner",
            planner,
        ])
        .arg("--video")
        .arg(&out)
        .args(["--fps", "4"])
        .status()
        .unwrap();
    assert!(st.success(), "rendering the {planner} episode");
    out
}

#[test]
fn a_participant_completes_a_study_in_headless_chromium() {
    let _serial = one_at_a_time();
    let dir = temp_dir("browser");
    let videos = [render(&dir, "dwa"), render(&dir, "teb")];

    let port = free_port();
    let (portal, shas) = portal_importing(&dir, port, &["--early-ratings", "flag"], &videos);
    in_browser(&dir, portal, async |c| study(c, port, &shas).await);
}

/// A portal on `port` started with `args`, importing `videos`: the process
/// and the videos' SHA-256s, once it answers.
fn portal_importing(
    dir: &std::path::Path,
    port: u16,
    args: &[&str],
    videos: &[std::path::PathBuf],
) -> (Proc, Vec<String>) {
    let child = portal_command(dir, port, PASSWORD)
        .args(args)
        .arg("--import")
        .args(videos)
        .stdout(std::process::Stdio::piped())
        .stderr(std::fs::File::create(dir.join("portal.log")).unwrap())
        .spawn()
        .unwrap();
    let mut portal = Proc {
        name: "portal".into(),
        child,
        log: dir.join("portal.log"),
    };
    // "imported PATH as SHA (type)" lines, then the server runs.
    let stdout = portal.child.stdout.take().unwrap();
    let mut shas = Vec::new();
    {
        use std::io::BufRead;
        let mut lines = std::io::BufReader::new(stdout).lines();
        while shas.len() < videos.len() {
            let line = lines.next().expect("portal output").unwrap();
            if let Some(rest) = line.split(" as ").nth(1) {
                shas.push(rest.split_whitespace().next().unwrap().to_string());
            }
        }
        std::thread::spawn(move || for _ in lines {});
    }
    wait_for_portal(port);
    (portal, shas)
}

/// Runs `f` in a Chromium session beside `portal`, then stops both; a
/// failure panics with the portal's log. `dir` is removed on success.
fn in_browser(
    dir: &std::path::Path,
    mut portal: Proc,
    f: impl AsyncFnOnce(&fantoccini::Client) -> R<()>,
) {
    let result = Browser::start(dir, "412,915").run(f);
    portal.kill();
    if let Err(e) = result {
        panic!("{e}\nportal log:\n{}", portal.log_text());
    }
    let _ = std::fs::remove_dir_all(dir);
}

/// The text at `url`, fetched by the page (with its cookies).
async fn fetch_text(c: &fantoccini::Client, url: &str) -> R<String> {
    let text = c
        .execute_async(
            "const done = arguments[arguments.length - 1];
             fetch(arguments[0]).then(r => r.text()).then(done, e => done(String(e)));",
            vec![serde_json::json!(url)],
        )
        .await?;
    Ok(text.as_str().ok_or("a text")?.to_string())
}

/// The portal's default rule refuses a rating posted before the video could
/// have played to its end. A participant who skips to the end and submits
/// lands back on the same video page: the reason is shown, every answer is
/// still selected, the questions are closed and say when they open; they open
/// by themselves when the rule allows, and the same answers are then taken.
#[test]
fn a_participant_who_rates_too_early_keeps_the_page_and_the_answers() {
    let _serial = one_at_a_time();
    let dir = temp_dir("browser-early");
    let videos = [render(&dir, "dwa")];
    let port = free_port();
    let (portal, shas) = portal_importing(&dir, port, &[], &videos);
    in_browser(&dir, portal, async |c| {
        rated_too_early(c, port, &shas[0]).await
    });
}

async fn rated_too_early(c: &fantoccini::Client, port: u16, sha: &str) -> R<()> {
    let base = format!("http://127.0.0.1:{port}");
    let (link, study_url) = create_study(c, &base, &format!("dwa, corridor_person, {sha}")).await?;
    consent(c, &base, &link).await?;
    wait_for_text(c, "progress-text", "Video 1 of 1").await?;
    let page_url = c.current_url().await?.to_string();
    skip_to_the_end(c).await?;
    let items = Item::ALL.map(|i| i.key());
    let values = [2u8, 4, 1, 5, 3, 4];
    for (item, v) in items.iter().zip(&values) {
        c.find(Locator::Css(&format!("input[name={item}][value='{v}']")))
            .await?
            .click()
            .await?;
    }
    c.find(Locator::Id("next")).await?.click().await?;
    // The same page again, with the reason, closed questions and every answer.
    let notice = c
        .wait()
        .for_element(Locator::Id("notice"))
        .await?
        .text()
        .await?;
    assert!(notice.contains("watch the video to its end"), "{notice}");
    assert!(notice.contains("answers are kept"), "{notice}");
    assert_eq!(c.current_url().await?.as_str(), page_url);
    wait_for_text(c, "progress-text", "Video 1 of 1").await?;
    let closed = c
        .execute(
            "return document.getElementById('questions').disabled",
            vec![],
        )
        .await?;
    assert_eq!(
        closed,
        serde_json::json!(true),
        "closed until the rule allows"
    );
    let hint = c.find(Locator::Id("hint")).await?.text().await?;
    assert!(hint.starts_with("The questions open again in "), "{hint}");
    for (item, v) in items.iter().zip(&values) {
        let checked = c
            .execute(
                "return document.querySelector(arguments[0]).checked",
                vec![serde_json::json!(format!(
                    "input[name={item}][value='{v}']"
                ))],
            )
            .await?;
        assert_eq!(checked, serde_json::json!(true), "{item} kept as {v}");
    }
    // They open by themselves, without the video playing again (the
    // video's length since the page was first served, a minute at most).
    questions_open(c, Duration::from_secs(90)).await?;
    c.find(Locator::Id("next")).await?.click().await?;
    let done = c
        .wait()
        .for_element(Locator::Id("done"))
        .await?
        .text()
        .await?;
    assert!(done.contains("You rated all 1 videos"), "{done}");
    // Taken as watched: no rating flagged early.
    let csv = fetch_text(c, &format!("{study_url}/ratings.csv")).await?;
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().ok_or("a CSV header")?.split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 6, "{csv}");
    for r in &rows {
        assert_eq!(r[col("early")], "false", "{csv}");
        // Served twice: the first page and the one the refusal came back as.
        assert_eq!(r[col("video_serves")], "2", "{csv}");
    }
    Ok(())
}

/// chromedriver and a headless Chromium session (window `w,h`), with the
/// runtime its client runs on.
struct Browser {
    driver: Proc,
    rt: tokio::runtime::Runtime,
    client: fantoccini::Client,
}

impl Browser {
    fn start(dir: &std::path::Path, window: &str) -> Browser {
        let chromedriver = std::env::var("CHROMEDRIVER").unwrap_or_else(|_| "chromedriver".into());
        let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
        let driver_port = free_port();
        let driver = Proc::spawn(
            "chromedriver",
            Command::new(&chromedriver).arg(format!("--port={driver_port}")),
            dir,
        );
        // chromedriver keeps connections alive (so no one-shot GET): wait for its port.
        wait_for("chromedriver", Duration::from_secs(30), || {
            std::net::TcpStream::connect(("127.0.0.1", driver_port)).ok()
        });
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let profile = dir.join("chromium-profile");
        let client = rt.block_on(async {
            let mut caps = serde_json::Map::new();
            caps.insert(
                "goog:chromeOptions".into(),
                serde_json::json!({
                    "binary": chromium,
                    "args": [
                        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                        "--no-first-run", "--disable-background-networking",
                        "--disable-component-update", "--disable-sync",
                        "--autoplay-policy=no-user-gesture-required",
                        format!("--window-size={window}"),
                        format!("--user-data-dir={}", profile.display()),
                    ]
                }),
            );
            let connector = hyper_util::client::legacy::connect::HttpConnector::new();
            ClientBuilder::new(connector)
                .capabilities(caps)
                .connect(&format!("http://127.0.0.1:{driver_port}"))
                .await
                .expect("a chromium session")
        });
        Browser { driver, rt, client }
    }

    /// Runs `f` with the session, then closes it and stops chromedriver.
    fn run<T>(self, f: impl AsyncFnOnce(&fantoccini::Client) -> R<T>) -> R<T> {
        let Browser {
            mut driver,
            rt,
            client,
        } = self;
        let r = rt.block_on(async {
            let r = f(&client).await;
            let _ = client.clone().close().await;
            r
        });
        driver.kill();
        r
    }
}

type R<T> = Result<T, Box<dyn std::error::Error>>;

/// Polls until the element with `id` has exactly `text` (errors from a page
/// still loading are retried), at most 30 s.
async fn wait_for_text(c: &fantoccini::Client, id: &str, text: &str) -> R<()> {
    let t0 = std::time::Instant::now();
    loop {
        let got = match c.find(Locator::Id(id)).await {
            Ok(e) => e.text().await.unwrap_or_default(),
            Err(_) => String::new(),
        };
        if got == text {
            return Ok(());
        }
        if t0.elapsed() > Duration::from_secs(30) {
            return Err(format!("#{id} shows {got:?}, not {text:?}").into());
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Opens `url` (a page behind the login), logs in, waits for the admin home.
async fn log_in(c: &fantoccini::Client, url: &str) -> R<()> {
    c.goto(url).await?;
    c.wait()
        .for_element(Locator::Css("input[name=password]"))
        .await?
        .send_keys(PASSWORD)
        .await?;
    c.find(Locator::Css("button[type=submit]"))
        .await?
        .click()
        .await?;
    c.wait()
        .for_element(Locator::Css("textarea[name=videos]"))
        .await?;
    Ok(())
}

/// The admin logs in, creates a study of `videos` (the form's lines) and one
/// participant link: (the link, the study's page).
async fn create_study(c: &fantoccini::Client, base: &str, videos: &str) -> R<(String, String)> {
    log_in(c, &format!("{base}/admin")).await?;
    c.find(Locator::Css("input[name=name]"))
        .await?
        .send_keys("Browser study")
        .await?;
    c.find(Locator::Css("textarea[name=videos]"))
        .await?
        .send_keys(videos)
        .await?;
    c.find(Locator::Css("input[name=baseline]"))
        .await?
        .send_keys("dwa")
        .await?;
    c.find(Locator::Css("input[name=seed]"))
        .await?
        .send_keys("4")
        .await?;
    c.find(Locator::Css("form[action='/admin/studies'] button"))
        .await?
        .click()
        .await?;
    let count = c
        .wait()
        .for_element(Locator::Css("input[name=count]"))
        .await?;
    count.clear().await?;
    count.send_keys("1").await?;
    c.find(Locator::Css("form[action$='/participants'] button"))
        .await?
        .click()
        .await?;
    let link = c
        .wait()
        .for_element(Locator::Css("a.participant-link"))
        .await?
        .attr("href")
        .await?
        .ok_or("no participant link")?;
    let study_url = c.current_url().await?.to_string();
    Ok((link, study_url))
}

/// The participant opens the link and consents.
async fn consent(c: &fantoccini::Client, base: &str, link: &str) -> R<()> {
    c.goto(&format!("{base}{link}")).await?;
    c.find(Locator::Css("input[name=consent]"))
        .await?
        .click()
        .await?;
    c.find(Locator::Css("button[type=submit]"))
        .await?
        .click()
        .await?;
    Ok(())
}

/// Jumps to the last 0.3 s of the page's video, plays it (muted, so autoplay
/// is allowed) and waits for the questions to open.
async fn skip_to_the_end(c: &fantoccini::Client) -> R<()> {
    c.execute(
        "const v = document.getElementById('video'); v.muted = true;
         const go = () => { v.currentTime = Math.max(0, v.duration - 0.3); v.play(); };
         if (v.readyState >= 1) go(); else v.addEventListener('loadedmetadata', go);",
        vec![],
    )
    .await?;
    questions_open(c, Duration::from_secs(30)).await
}

/// Waits at most `limit` for the questions to be enabled.
async fn questions_open(c: &fantoccini::Client, limit: Duration) -> R<()> {
    let t0 = std::time::Instant::now();
    loop {
        let d = c
            .execute(
                "return document.getElementById('questions').disabled",
                vec![],
            )
            .await?;
        if d == serde_json::json!(false) {
            return Ok(());
        }
        if t0.elapsed() > limit {
            let state = c
                .execute(
                    "const v = document.getElementById('video'); \
                     return [v.readyState, v.duration, v.currentTime, v.error && v.error.code];",
                    vec![],
                )
                .await?;
            return Err(format!("the questions never opened (video: {state})").into());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn study(c: &fantoccini::Client, port: u16, shas: &[String]) -> R<()> {
    let base = format!("http://127.0.0.1:{port}");
    let lines = format!(
        "dwa, corridor_person, {}\nteb, corridor_person, {}",
        shas[0], shas[1]
    );
    let (link, study_url) = create_study(c, &base, &lines).await?;
    consent(c, &base, &link).await?;
    let items = Item::ALL.map(|i| i.key());
    // (label shown) -> the values this participant gave, by item.
    let mut given: Vec<(String, Vec<u8>)> = Vec::new();
    for n in 0..2 {
        // Both video pages have the same elements: wait for this one's text
        // (an element of the page being left goes stale under us).
        wait_for_text(c, "progress-text", &format!("Video {} of 2", n + 1)).await?;
        let label = c.find(Locator::Css("h1")).await?.text().await?;
        assert!(label.starts_with("Robot "), "{label}");
        let disabled = c
            .execute(
                "return document.getElementById('questions').disabled",
                vec![],
            )
            .await?;
        assert_eq!(
            disabled,
            serde_json::json!(true),
            "questions before the video ended"
        );
        // Watch to the end (jump near it and play).
        skip_to_the_end(c).await?;
        let values: Vec<u8> = (0..6).map(|j| ((n * 2 + j) % 5 + 1) as u8).collect();
        if n == 0 {
            // With the mouse (a tap on a phone).
            for (item, v) in items.iter().zip(&values) {
                c.find(Locator::Css(&format!("input[name={item}][value='{v}']")))
                    .await?
                    .click()
                    .await?;
            }
            c.find(Locator::Id("next")).await?.click().await?;
        } else {
            // With the keyboard only: the page moved focus to the first item
            // when the video ended; Space picks 1, Right arrows move up the
            // scale, Tab goes to the next item and finally to the button.
            for v in &values {
                let mut keys = Key::Space.to_string();
                for _ in 1..*v {
                    keys.push_str(&Key::Right);
                }
                keys.push_str(&Key::Tab);
                c.active_element().await?.send_keys(&keys).await?;
            }
            let focused = c.active_element().await?.attr("id").await?;
            assert_eq!(focused.as_deref(), Some("next"), "Tab ends on the button");
            c.active_element().await?.send_keys(&Key::Enter).await?;
        }
        given.push((label, values));
    }
    let done = c
        .wait()
        .for_element(Locator::Id("done"))
        .await?
        .text()
        .await?;
    assert!(done.contains("You rated all 2 videos"), "{done}");

    // The results page: with one participant, each MOS is that rating.
    c.goto(&format!("{study_url}/results")).await?;
    let table = c.wait().for_element(Locator::Id("mos")).await?;
    let rows = table.find_all(Locator::Css("tr")).await?;
    let mut shown: Vec<(String, Vec<String>)> = Vec::new();
    for row in rows.iter().skip(1) {
        let method = row.find(Locator::Css("th")).await?.text().await?;
        let mut cells = Vec::new();
        for td in row.find_all(Locator::Css("td")).await? {
            cells.push(td.text().await?);
        }
        shown.push((method, cells));
    }
    assert_eq!(shown.len(), 2, "{shown:?}");
    // Which label was which method: the study page lists it.
    c.goto(&study_url).await?;
    let t0 = std::time::Instant::now();
    let page = loop {
        let page = c.source().await?;
        if page.contains("<td>Robot A</td>") || t0.elapsed() > Duration::from_secs(30) {
            break page;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    for (label, values) in &given {
        let method = ["dwa", "teb"]
            .into_iter()
            .find(|m| page.contains(&format!("<td>{m}</td><td>{label}</td>")))
            .ok_or_else(|| format!("no method shown as {label} on the study page:\n{page}"))?;
        let (_, cells) = shown.iter().find(|(m, _)| m == method).unwrap();
        for (cell, v) in cells.iter().zip(values) {
            let want = format!("{v}.00 [{v}.00, {v}.00]");
            assert!(
                cell.starts_with(&want),
                "{method}: {cell:?} should be {want}"
            );
            assert!(cell.contains("n = 1"), "{cell}");
        }
    }
    // The skipped-ahead videos: every rating flagged by the server.
    let csv = fetch_text(c, &format!("{study_url}/ratings.csv")).await?;
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().ok_or("a CSV header")?.split(',').collect();
    let early = header
        .iter()
        .position(|h| *h == "early")
        .ok_or("an early column")?;
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 12, "{csv}");
    assert!(
        rows.iter().all(|r| r.split(',').nth(early) == Some("true")),
        "{csv}"
    );
    Ok(())
}

/// The quick start end to end with a tiny budget (400 steps, 3 episodes):
/// it trains, evaluates, renders, creates the demo study and serves; then
/// Chromium logs in, opens the dashboard, compares the quick start's two
/// methods (table, sorting, the four figures load), opens the training
/// curves and sees the demo robot on the live view; the demo study's
/// participant link opens.
#[test]
fn the_quick_start_serves_a_dashboard_chromium_can_use() {
    let _serial = one_at_a_time();
    let dir = temp_dir("quickstart");
    let (port, zenoh_port) = (free_port(), free_port());
    let out_path = dir.join("quickstart.out");
    let log = dir.join("quickstart.log");
    let child = Command::new(bin("server"))
        .arg("quickstart")
        .arg("--dir")
        .arg(dir.join("demo"))
        .args(["--steps", "400", "--warmup", "300", "--episodes", "3"])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .args(["--zenoh-port", &zenoh_port.to_string()])
        .env("TETHER_ADMIN_PASSWORD", PASSWORD)
        .env("ORT_DYLIB_PATH", system_tests::ort_dylib())
        .stdout(std::fs::File::create(&out_path).unwrap())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let mut qs = Proc {
        name: "quickstart".into(),
        child,
        log,
    };
    wait_for("the quick start's portal", Duration::from_secs(600), || {
        assert!(
            qs.alive(),
            "the quick start exited:\n{}\n{}",
            std::fs::read_to_string(&out_path).unwrap_or_default(),
            qs.log_text()
        );
        system_tests::http_get(port, "/admin/login").filter(|(s, _)| *s == 200)
    });
    let printed = std::fs::read_to_string(&out_path).unwrap();
    assert!(printed.contains("Table I"), "{printed}");
    let link = printed
        .lines()
        .find_map(|l| l.strip_prefix("Demo study link:"))
        .expect("the study link is printed")
        .trim()
        .to_string();
    let result = Browser::start(&dir, "1280,1000").run(async |c| dashboard(c, port, &link).await);
    qs.kill();
    if let Err(e) = result {
        panic!(
            "{e}\nquick start output:\n{}\nlog:\n{}",
            std::fs::read_to_string(&out_path).unwrap_or_default(),
            qs.log_text()
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Polls until every image of the page has loaded with a non-zero width.
async fn images_loaded(c: &fantoccini::Client, at_least: usize) -> R<()> {
    let t0 = std::time::Instant::now();
    loop {
        let v = c
            .execute(
                "return Array.from(document.images).map(i => i.complete && i.naturalWidth > 0);",
                vec![],
            )
            .await?;
        let flags: Vec<bool> = serde_json::from_value(v)?;
        if flags.len() >= at_least && flags.iter().all(|f| *f) {
            return Ok(());
        }
        if t0.elapsed() > Duration::from_secs(30) {
            return Err(format!("images loaded: {flags:?} (want {at_least})").into());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn dashboard(c: &fantoccini::Client, port: u16, link: &str) -> R<()> {
    let base = format!("http://127.0.0.1:{port}");
    // The front page, before any login, says the same.
    c.goto(&format!("{base}/")).await?;
    let front = c.find(Locator::Id("welcome")).await?.text().await?;
    let shipped = std::path::Path::new(server::quickstart::SHIPPED_ACTOR)
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    if !front.contains(&shipped) {
        return Err(format!("the front page: {front}").into());
    }
    log_in(c, &format!("{base}/ops")).await?;
    // The dashboard: the training run, the evaluation's rows.
    c.goto(&format!("{base}/ops")).await?;
    let runs = c
        .wait()
        .for_element(Locator::Id("training-runs"))
        .await?
        .text()
        .await?;
    if !runs.contains("td3oe_dwa_quick") || !runs.contains("td3oe") {
        return Err(format!("the training run is not listed: {runs}").into());
    }
    // It says what the user is looking at: the shipped actor, and the short
    // run as the machinery only.
    let welcome = c.find(Locator::Id("welcome")).await?.text().await?;
    if !welcome.contains("1e5") || !welcome.contains("g_max") || !welcome.contains("machinery") {
        return Err(format!("the dashboard's welcome: {welcome}").into());
    }
    for sel in [
        "input[name=rows][value='eval_quick/dwa']",
        "input[name=rows][value='eval_quick/td3oe']",
        "input[name=baseline][value='eval_quick/dwa']",
        "#compare-form button[type=submit]",
    ] {
        c.find(Locator::Css(sel)).await?.click().await?;
    }
    // The compare view: two rows, DWA the baseline, the figures drawn.
    let table = c
        .wait()
        .for_element(Locator::Id("table1"))
        .await?
        .text()
        .await?;
    let rows = c.find_all(Locator::Css("#table1 tr[data-row]")).await?;
    if rows.len() != 2 || !table.contains("(baseline)") || !table.contains("td3oe") {
        return Err(format!("the compare table: {table}").into());
    }
    images_loaded(c, 5).await?;
    // The metrics' words are the evaluation's own (the paper preset's).
    let definitions = c.find(Locator::Id("definitions")).await?.text().await?;
    if !definitions.contains("min_range < 0.5 m") || definitions.contains("clearance under") {
        return Err(format!("the compare page defines: {definitions}").into());
    }
    // Sorting by steps (a header link) keeps both rows.
    c.find(Locator::Css("th a[href*='sort=steps']"))
        .await?
        .click()
        .await?;
    c.wait()
        .for_element(Locator::Css("th a[href*='desc=1']"))
        .await?;
    if !c.current_url().await?.as_str().contains("sort=steps") {
        return Err("sorting did not change the URL".into());
    }
    if c.find_all(Locator::Css("#table1 tr[data-row]"))
        .await?
        .len()
        != 2
    {
        return Err("rows lost by sorting".into());
    }
    // Training curves.
    c.goto(&format!("{base}/ops/runs/td3oe_dwa_quick")).await?;
    wait_for_text(c, "run-state", "finished").await?;
    images_loaded(c, 5).await?;
    // Live: the demo robot holds a liveliness token and is being served.
    let t0 = std::time::Instant::now();
    loop {
        c.goto(&format!("{base}/ops/live")).await?;
        let alive = match c.find(Locator::Id("alive")).await {
            Ok(e) => e.text().await.unwrap_or_default(),
            Err(_) => String::new(),
        };
        let served = match c.find(Locator::Id("serving")).await {
            Ok(e) => e.text().await.unwrap_or_default(),
            Err(_) => String::new(),
        };
        // Its own row, with the mode the server last answered it in.
        let robots = match c.find(Locator::Id("robots")).await {
            Ok(e) => e.text().await.unwrap_or_default(),
            Err(_) => String::new(),
        };
        if alive.contains("robot")
            && !served.contains(" 0 / 0 / 0")
            && robots.contains(server::quickstart::DEMO_ROBOT)
        {
            break;
        }
        if t0.elapsed() > Duration::from_secs(60) {
            return Err(format!(
                "live view: alive {alive:?}, serving {served:?}, robots {robots:?}"
            )
            .into());
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    // The demo study opens for a participant.
    c.goto(link).await?;
    c.wait().for_element(Locator::Css("form")).await?;
    let body = c.find(Locator::Css("body")).await?.text().await?;
    if !body.contains("Tether demo: TD3+OE against DWA") || !body.contains("agree to take part") {
        return Err(format!("the study link shows: {body}").into());
    }
    Ok(())
}

/// A transfer suite as an operator reads it: `sim_worker eval --suite`
/// writes two conditions (DWA and a shipped RL+OE actor), the portal indexes
/// them, the suite is listed on /ops, its page shows both conditions' tables,
/// the focus chosen in the form adds the "degrades less" table, and the
/// degradation figures load.
#[test]
fn an_operator_reads_a_transfer_suite_in_chromium() {
    let _serial = one_at_a_time();
    let dir = temp_dir("transfer");
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let suite = dir.join("suite.toml");
    std::fs::write(
        &suite,
        format!(
            "reference = \"as_trained\"\n\
             [[condition]]\nname = \"as_trained\"\ndescription = \"nothing changed\"\n\
             [[condition]]\nname = \"late\"\ndescription = \"one period late\"\nworld = [\"{}\"]\n",
            repo.join("conditions/latency.toml").display()
        ),
    )
    .unwrap();
    let actor = repo.join("docs/table1/models/td3oe_dwa_seed1.onnx");
    let st = Command::new(bin("sim_worker"))
        .args([
            "eval",
            "--planner",
            "dwa",
            "--episodes",
            "2",
            "--pedestrians",
            "2",
        ])
        .arg("--policy")
        .arg(format!("td3oe_dwa_seed1={}", actor.display()))
        .arg("--suite")
        .arg(&suite)
        .arg("--out")
        .arg(dir.join("runs").join("suiteA"))
        .env("ORT_DYLIB_PATH", system_tests::ort_dylib())
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "the suite's evaluation");
    let port = free_port();
    let portal = Proc::spawn("portal", &mut portal_command(&dir, port, PASSWORD), &dir);
    wait_for_portal(port);
    in_browser(&dir, portal, async |c| transfer_page(c, port).await);
}

async fn transfer_page(c: &fantoccini::Client, port: u16) -> R<()> {
    let base = format!("http://127.0.0.1:{port}");
    log_in(c, &format!("{base}/ops")).await?;
    // The indexer runs every 2 s: the suite appears on /ops.
    let t0 = std::time::Instant::now();
    loop {
        c.goto(&format!("{base}/ops")).await?;
        if let Ok(link) = c
            .find(Locator::Css("#suites a[href='/ops/transfer/suiteA']"))
            .await
        {
            link.click().await?;
            break;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            return Err("the suite is not listed on /ops".into());
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let late = c
        .wait()
        .for_element(Locator::Id("condition-late"))
        .await?
        .text()
        .await?;
    if !late.contains("paired with the reference's episodes") || !late.contains("td3oe_dwa") {
        return Err(format!("the late condition: {late}").into());
    }
    let rows = c
        .find_all(Locator::Css(
            "#condition-late table.transfer tr[data-method]",
        ))
        .await?;
    if rows.len() != 2 {
        return Err(format!("{} method rows under late", rows.len()).into());
    }
    // Choosing the focus adds its comparison against the other method.
    c.find(Locator::Id("focus"))
        .await?
        .select_by_value("td3oe_dwa")
        .await?;
    c.find(Locator::Css("#focus-form button[type=submit]"))
        .await?
        .click()
        .await?;
    c.wait()
        .for_element(Locator::Css(
            "#condition-late table.versus tr[data-other='dwa']",
        ))
        .await?;
    if !c.current_url().await?.as_str().contains("focus=td3oe_dwa") {
        return Err("the focus is not in the URL".into());
    }
    images_loaded(c, 5).await
}
