//! Videos: content-addressed files `<sha256>.<mp4|webm>` in the media
//! directory. Serving goes through tower-http's `ServeFile`, which answers
//! HTTP Range requests (206 Partial Content), so players can seek. Names are
//! checked against that exact pattern and the database before any file is
//! touched, so no path (`../`, absolute, encoded) reaches the file system.

use crate::{AppError, AppState};
use axum::Router;
use axum::body::Body;
use axum::extract::{Path, Request, State};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use sha2::{Digest, Sha256};
use std::io::Write;
use survey::store::{Video, now_ms};
use tower::ServiceExt;
use tower_http::services::ServeFile;

pub fn routes() -> Router<AppState> {
    Router::new().route("/media/{name}", get(serve_video))
}

/// `<64 hex>.mp4` or `<64 hex>.webm`, nothing else.
pub fn parse_media_name(name: &str) -> Option<(&str, &str)> {
    let (sha, ext) = name.split_once('.')?;
    let hex_ok = sha.len() == 64
        && sha
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b));
    (hex_ok && (ext == "mp4" || ext == "webm")).then_some((sha, ext))
}

async fn serve_video(
    State(state): State<AppState>,
    Path(name): Path<String>,
    req: Request,
) -> Result<Response, AppError> {
    let (sha, _) = parse_media_name(&name).ok_or_else(|| {
        AppError::BadRequest(format!(
            "{name:?} is not a video name (expected <sha256>.mp4 or <sha256>.webm)"
        ))
    })?;
    let video = state
        .store
        .video(sha)
        .await?
        .filter(|v| v.file_name() == name)
        .ok_or_else(|| AppError::NotFound(format!("no video {name}")))?;
    let path = state.config.media_dir.join(video.file_name());
    let res = ServeFile::new_with_mime(&path, &video.media_type.parse().expect("valid mime"))
        .oneshot(req)
        .await
        .map_err(|e| AppError::Internal(e.to_string()))?;
    Ok(res.map(Body::new).into_response())
}

/// The container a file really is, from its first bytes (not its name):
/// MP4 has an `ftyp` box at offset 4; WebM is EBML (1A 45 DF A3) with the
/// doctype "webm" in its header.
pub fn sniff_media_type(head: &[u8]) -> Option<&'static str> {
    if head.len() >= 12 && &head[4..8] == b"ftyp" {
        return Some("video/mp4");
    }
    if head.starts_with(&[0x1A, 0x45, 0xDF, 0xA3]) {
        let window = &head[..head.len().min(64)];
        if window.windows(4).any(|w| w == b"webm") {
            return Some("video/webm");
        }
    }
    None
}

/// Writes a video into the media directory under its content address:
/// streamed into a temporary file while hashing, fsynced, then renamed (a
/// killed process leaves no half file under a real name). Returns the record
/// to store.
pub struct Incoming {
    tmp: tempfile_path::TempPath,
    file: std::fs::File,
    hasher: Sha256,
    head: Vec<u8>,
    bytes: usize,
    limit: usize,
}

mod tempfile_path {
    use std::path::PathBuf;

    /// A path deleted on drop unless kept.
    pub struct TempPath(pub Option<PathBuf>);

    impl Drop for TempPath {
        fn drop(&mut self) {
            if let Some(p) = self.0.take() {
                let _ = std::fs::remove_file(p);
            }
        }
    }
}

impl Incoming {
    pub fn new(state: &AppState) -> Result<Incoming, AppError> {
        let path = state
            .config
            .media_dir
            .join(format!(".upload-{}", survey::store::random_token(8)));
        let file = std::fs::File::create(&path)?;
        Ok(Incoming {
            tmp: tempfile_path::TempPath(Some(path)),
            file,
            hasher: Sha256::new(),
            head: Vec::new(),
            bytes: 0,
            limit: state.config.max_upload_bytes,
        })
    }

    pub fn write(&mut self, chunk: &[u8]) -> Result<(), AppError> {
        self.bytes += chunk.len();
        if self.bytes > self.limit {
            return Err(AppError::PayloadTooLarge(format!(
                "the video is larger than the {} MiB limit",
                self.limit / (1024 * 1024)
            )));
        }
        if self.head.len() < 64 {
            let take = (64 - self.head.len()).min(chunk.len());
            self.head.extend_from_slice(&chunk[..take]);
        }
        self.hasher.update(chunk);
        self.file.write_all(chunk)?;
        Ok(())
    }

    pub fn finish(mut self, state: &AppState, original_name: &str) -> Result<Video, AppError> {
        if self.bytes == 0 {
            return Err(AppError::BadRequest("the uploaded file is empty".into()));
        }
        let media_type = sniff_media_type(&self.head).ok_or_else(|| {
            AppError::UnsupportedMediaType(
                "the file is neither an MP4 nor a WebM video (checked by its content)".into(),
            )
        })?;
        self.file.sync_all()?;
        let tmp_path = self.tmp.0.as_deref().expect("finish runs once");
        let duration = read_duration(tmp_path, media_type).map_err(|e| {
            AppError::UnsupportedMediaType(format!(
                "the video's duration could not be read from its container ({:#}); \
                 the portal needs it to check that participants watch to the end",
                anyhow::Error::from(e)
            ))
        })?;
        let video = Video {
            sha256: hex::encode(self.hasher.finalize_reset()),
            media_type: media_type.into(),
            bytes: self.bytes as i64,
            original_name: sanitize_name(original_name),
            uploaded_ms: now_ms(),
            duration_ms: Some(duration.as_millis() as i64),
        };
        let tmp = self.tmp.0.take().expect("finish runs once");
        std::fs::rename(&tmp, state.config.media_dir.join(video.file_name()))?;
        Ok(video)
    }
}

/// Why a video's playing time could not be read from its container.
#[derive(Debug, thiserror::Error)]
pub enum DurationError {
    #[error("the file could not be read")]
    Io(#[from] std::io::Error),
    #[error("its MP4 header is unreadable")]
    Mp4(#[from] mp4::Error),
    #[error("its WebM header is unreadable")]
    Webm(#[from] matroska::MatroskaError),
    #[error("its movie header has a timescale of 0")]
    NoTimescale,
    #[error("its segment info has no Duration")]
    NoDuration,
    #[error("{0} is not a video type the portal serves")]
    NotAVideoType(String),
    #[error("a duration of {0:?} is not a video's")]
    Implausible(std::time::Duration),
    #[error("the container is malformed")]
    Malformed,
}

/// A video's playing time from its container: MP4's movie header (`mvhd`:
/// duration / timescale), WebM's segment info (Duration, in its timestamp
/// scale). The parsers run on uploaded bytes and some assert on malformed
/// input, so a panic inside them is an unreadable file, not a crash.
pub fn read_duration(
    path: &std::path::Path,
    media_type: &str,
) -> Result<std::time::Duration, DurationError> {
    let read = || -> Result<std::time::Duration, DurationError> {
        match media_type {
            "video/mp4" => {
                let f = std::fs::File::open(path)?;
                let size = f.metadata()?.len();
                let r = mp4::Mp4Reader::read_header(std::io::BufReader::new(f), size)?;
                let (d, scale) = (r.moov.mvhd.duration, r.moov.mvhd.timescale);
                if scale == 0 {
                    return Err(DurationError::NoTimescale);
                }
                Ok(std::time::Duration::from_secs_f64(d as f64 / scale as f64))
            }
            "video/webm" => matroska::get_from::<_, matroska::Info>(path)?
                .and_then(|info| info.duration)
                .ok_or(DurationError::NoDuration),
            other => Err(DurationError::NotAVideoType(other.to_string())),
        }
    };
    match std::panic::catch_unwind(read) {
        Ok(Ok(d)) if d.as_secs_f64().is_finite() && d.as_secs() < 24 * 3600 => Ok(d),
        Ok(Ok(d)) => Err(DurationError::Implausible(d)),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(DurationError::Malformed),
    }
}

/// Fills in the playing time of videos stored before durations were read;
/// returns the videos whose file could not be read (they keep none).
pub async fn backfill_durations(state: &AppState) -> Result<Vec<String>, AppError> {
    let mut unreadable = Vec::new();
    for v in state.store.videos().await? {
        if v.duration_ms.is_some() {
            continue;
        }
        let path = state.config.media_dir.join(v.file_name());
        let media_type = v.media_type.clone();
        let read = tokio::task::spawn_blocking(move || read_duration(&path, &media_type))
            .await
            .map_err(|e| AppError::Internal(e.to_string()))?;
        match read {
            Ok(d) => {
                state
                    .store
                    .set_video_duration(&v.sha256, d.as_millis() as i64)
                    .await?
            }
            Err(e) => unreadable.push(format!(
                "{} ({}): {:#}",
                v.sha256,
                v.original_name,
                anyhow::Error::from(e)
            )),
        }
    }
    Ok(unreadable)
}

/// The uploader's file name, kept for display only: printable, short.
fn sanitize_name(s: &str) -> String {
    let base = s.rsplit(['/', '\\']).next().unwrap_or("");
    base.chars().filter(|c| !c.is_control()).take(120).collect()
}

/// Adds a video file already on disk (e.g. rendered by `sim_worker render`).
pub async fn import_file(state: &AppState, path: &std::path::Path) -> Result<Video, AppError> {
    let data = std::fs::read(path)?;
    let mut inc = Incoming::new(state)?;
    inc.write(&data)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let video = inc.finish(state, &name)?;
    state.store.insert_video(&video).await?;
    Ok(video)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_content_addressed_names_pass() {
        let sha = "a".repeat(64);
        assert!(parse_media_name(&format!("{sha}.webm")).is_some());
        assert!(parse_media_name(&format!("{sha}.mp4")).is_some());
        for bad in [
            format!("{sha}.mkv"),
            format!("../{sha}.mp4"),
            format!("{}.mp4", "A".repeat(64)),
            format!("{}.mp4", "a".repeat(63)),
            "..%2F..%2Fetc%2Fpasswd".to_string(),
            format!("{sha}.mp4.exe"),
            "/etc/passwd".into(),
        ] {
            assert!(parse_media_name(&bad).is_none(), "{bad}");
        }
    }

    #[test]
    fn containers_are_sniffed_by_content() {
        let mut mp4 = vec![0, 0, 0, 0x20];
        mp4.extend_from_slice(b"ftypisom\0\0\x02\0");
        assert_eq!(sniff_media_type(&mp4), Some("video/mp4"));
        let mut webm = vec![0x1A, 0x45, 0xDF, 0xA3, 0x9F, 0x42, 0x86, 0x81, 0x01];
        webm.extend_from_slice(b"\x42\x82\x84webm");
        assert_eq!(sniff_media_type(&webm), Some("video/webm"));
        assert_eq!(sniff_media_type(b"<html><script>"), None);
        assert_eq!(sniff_media_type(b"\x89PNG\r\n\x1a\n....."), None);
        assert_eq!(sanitize_name("../../x\n.webm"), "x.webm");
    }

    /// Real files from ffmpeg (which `scripts/services.sh` installs): a
    /// 1.5-second test pattern in both containers, as `sim_worker render`
    /// writes them; then the same files cut short, and bytes that only look
    /// like a container: an error each, never a panic.
    #[test]
    fn durations_are_read_from_real_files_and_bad_ones_are_errors() {
        let dir = std::env::temp_dir().join(format!("tether-durations-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (ext, media_type, codec) in [
            (
                "webm",
                "video/webm",
                ["-c:v", "libvpx-vp9", "-deadline", "realtime"],
            ),
            (
                "mp4",
                "video/mp4",
                ["-c:v", "libx264", "-preset", "ultrafast"],
            ),
        ] {
            let path = dir.join(format!("t.{ext}"));
            let out = std::process::Command::new("ffmpeg")
                .args(["-hide_banner", "-loglevel", "error", "-y", "-f", "lavfi"])
                .args(["-i", "testsrc=duration=1.5:size=64x48:rate=10"])
                .args(codec)
                .args(["-pix_fmt", "yuv420p"])
                .arg(&path)
                .output()
                .expect("ffmpeg (scripts/services.sh installs it)");
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            let d = read_duration(&path, media_type).unwrap();
            assert!((d.as_secs_f64() - 1.5).abs() < 0.05, "{ext}: {d:?}");
            let bytes = std::fs::read(&path).unwrap();
            let cut = dir.join(format!("cut.{ext}"));
            for len in [bytes.len() / 2, 40, 12] {
                std::fs::write(&cut, &bytes[..len]).unwrap();
                // Half a WebM still holds its header's Duration; the rest fail.
                if let Ok(d) = read_duration(&cut, media_type) {
                    assert!(ext == "webm" && len > 40, "{ext} cut at {len}: {d:?}");
                }
            }
            let mut junk = bytes[..16.min(bytes.len())].to_vec();
            junk.extend(std::iter::repeat_n(0xFF, 4000));
            std::fs::write(&cut, &junk).unwrap();
            // Junk is a parser's error (or its panic), named as such.
            let e = read_duration(&cut, media_type).expect_err("junk");
            assert!(
                matches!(
                    e,
                    DurationError::Mp4(_)
                        | DurationError::Webm(_)
                        | DurationError::Malformed
                        | DurationError::NoDuration
                ),
                "{ext} junk: {e:?}"
            );
            assert!(matches!(
                read_duration(&path, "video/ogg"),
                Err(DurationError::NotAVideoType(t)) if t == "video/ogg"
            ));
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
