//! The participant's pages. A participant is a link `/s/{token}` (192 random
//! bits): consent, then each video in their recorded counterbalanced order
//! under a blinded label, the six items on a labelled 5-point scale (enabled
//! once the video has played to its end; rewatching allowed), a progress
//! indicator, and a thank-you page. Coming back to the link resumes at the
//! first video not yet fully rated; earlier videos can be revisited and their
//! ratings changed until the last one is submitted.
//!
//! Watch time is checked by the server too, not only by the page's script:
//! the first time a video's page is served is recorded, and a form posted
//! sooner after it than the video's duration (read from the file at import)
//! is refused or stored and flagged (`PortalConfig::early_ratings`;
//! `survey::store::watched_enough` is the rule). A refused form comes back
//! as the same video page (status 409) with the reason shown, the answers
//! kept, and the questions opening by themselves when the rule allows
//! (`survey::store::watch_wait_ms`, counted down by the page's script). Each
//! participant has one view record per video: the first serve (the rule's
//! clock), the last and how many; the CSV has them and the duration.

use crate::error::FormError;
use crate::{AppError, AppState};
use askama::Template;
use axum::Router;
use axum::extract::{Form, Path, State};
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::get;
use std::collections::BTreeMap;
use survey::questionnaire::{Item, SCALE};
use survey::store::{ATTENTION_ITEM, Condition, Participant};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/s/{token}", get(entry))
        .route("/s/{token}/consent", get(entry).post(consent))
        .route("/s/{token}/v/{pos}", get(video_page).post(submit))
        .route("/s/{token}/done", get(done))
}

/// Everything a participant page needs, loaded once per request.
pub struct Visit {
    pub participant: Participant,
    pub info: std::sync::Arc<crate::StudyInfo>,
    /// Conditions in this participant's presentation order.
    pub order: Vec<Condition>,
    /// (condition id, item) -> rating.
    /// condition id -> items answered (every stored item is a valid one).
    pub answered: BTreeMap<String, usize>,
    /// (condition id, item) -> rating; loaded only `with_values`.
    pub values: BTreeMap<(String, String), i64>,
}

impl Visit {
    /// The participant's state; `with_values` also reads the ratings
    /// themselves (the video page shows them), otherwise only how many items
    /// each video has (all a submission needs, and cheaper).
    pub async fn load(state: &AppState, token: &str, with_values: bool) -> Result<Visit, AppError> {
        let not_found = || AppError::NotFound("this study link is not valid".into());
        if token.len() != 48 || !token.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(not_found());
        }
        let participant = state
            .store
            .participant(token)
            .await?
            .ok_or_else(not_found)?;
        let info = state
            .study_info(&participant.study_id)
            .await?
            .ok_or_else(not_found)?;
        let order = participant
            .order()
            .iter()
            .filter_map(|id| info.conditions.iter().find(|c| &c.id == id).cloned())
            .collect();
        let mut answered = BTreeMap::new();
        let mut values = BTreeMap::new();
        if with_values {
            for (c, item, r) in state.store.ratings_of(token).await? {
                *answered.entry(c.clone()).or_default() += 1;
                values.insert((c, item), r);
            }
        } else {
            for (c, n) in state.store.answered_counts(token).await? {
                answered.insert(c, n as usize);
            }
        }
        Ok(Visit {
            participant,
            info,
            order,
            answered,
            values,
        })
    }

    /// The attention check sits on the middle video, if the study has one.
    pub fn attention_position(&self) -> Option<usize> {
        self.info
            .study
            .attention_check
            .then_some(self.order.len() / 2)
    }

    /// The item keys the video at `pos` asks for.
    pub fn items_at(&self, pos: usize) -> Vec<&'static str> {
        let mut keys: Vec<&'static str> = Item::ALL.iter().map(|i| i.key()).collect();
        if self.attention_position() == Some(pos) {
            keys.push(ATTENTION_ITEM);
        }
        keys
    }

    pub fn is_rated(&self, pos: usize) -> bool {
        let answered = self.answered.get(&self.order[pos].id).copied();
        answered.unwrap_or(0) >= self.items_at(pos).len()
    }

    /// The first video not fully rated, or None when all are.
    pub fn next_position(&self) -> Option<usize> {
        (0..self.order.len()).find(|&p| !self.is_rated(p))
    }

    fn check_csrf(&self, sent: Option<&String>) -> Result<(), AppError> {
        match sent {
            Some(s) if crate::auth::same_secret(s, &self.participant.csrf) => Ok(()),
            _ => Err(AppError::Forbidden(
                "the form's security token is missing or wrong; reload the page".into(),
            )),
        }
    }
}

#[derive(Template)]
#[template(path = "consent.html")]
struct ConsentPage<'a> {
    study: &'a str,
    token: &'a str,
    csrf: &'a str,
    videos: usize,
}

#[derive(Template)]
#[template(path = "done.html")]
struct DonePage<'a> {
    study: &'a str,
    videos: usize,
}

pub struct QuestionRow {
    pub key: &'static str,
    pub title: &'static str,
    pub statement: &'static str,
    pub selected: i64,
}

#[derive(Template)]
#[template(path = "video.html")]
struct VideoPage<'a> {
    study: &'a str,
    token: &'a str,
    csrf: &'a str,
    label: String,
    video_url: String,
    media_type: &'a str,
    position: usize,
    /// 1-based, for people.
    number: usize,
    total: usize,
    rated: bool,
    questions: Vec<QuestionRow>,
    scale: Vec<ScaleOption>,
    /// Why the last form was not taken (empty: it was, or none was posted).
    notice: String,
    /// After a refused form: in how many ms the questions open (the
    /// watch-time rule); the page's script opens them then. None: when the
    /// video ends, as always.
    opens_in_ms: Option<i64>,
}

/// A form the watch-time rule refused: the page comes back with it.
struct Refused {
    notice: String,
    /// The answers the form gave, by item.
    kept: BTreeMap<String, u8>,
    opens_in_ms: i64,
}

pub struct ScaleOption {
    pub value: i64,
    pub text: &'static str,
}

async fn entry(
    State(state): State<AppState>,
    Path(token): Path<String>,
) -> Result<Response, AppError> {
    let v = Visit::load(&state, &token, false).await?;
    if v.participant.completed_ms.is_some() {
        return Ok(Redirect::to(&format!("/s/{token}/done")).into_response());
    }
    if v.participant.consented_ms.is_none() {
        let page = ConsentPage {
            study: &v.info.study.name,
            token: &token,
            csrf: &v.participant.csrf,
            videos: v.order.len(),
        };
        return Ok(Html(page.render()?).into_response());
    }
    let pos = v.next_position().unwrap_or(v.order.len().saturating_sub(1));
    Ok(Redirect::to(&format!("/s/{token}/v/{pos}")).into_response())
}

async fn consent(
    State(state): State<AppState>,
    Path(token): Path<String>,
    Form(form): Form<BTreeMap<String, String>>,
) -> Result<Response, AppError> {
    let v = Visit::load(&state, &token, false).await?;
    v.check_csrf(form.get("csrf"))?;
    if form.get("consent").map(String::as_str) != Some("yes") {
        return Err(AppError::BadRequest(
            "please tick the consent box to take part".into(),
        ));
    }
    state.store.consent(&token).await?;
    Ok(Redirect::to(&format!("/s/{token}/v/0")).into_response())
}

async fn video_page(
    State(state): State<AppState>,
    Path((token, pos)): Path<(String, usize)>,
) -> Result<Response, AppError> {
    let v = Visit::load(&state, &token, true).await?;
    if v.participant.completed_ms.is_some() {
        return Ok(Redirect::to(&format!("/s/{token}/done")).into_response());
    }
    if v.participant.consented_ms.is_none() {
        return Ok(Redirect::to(&format!("/s/{token}")).into_response());
    }
    if pos >= v.order.len() {
        return Err(AppError::NotFound(format!(
            "there is no video {} in this study (it has {})",
            pos + 1,
            v.order.len()
        )));
    }
    // Videos are taken in order: one cannot skip ahead of the first unrated.
    if let Some(next) = v.next_position()
        && pos > next
    {
        return Ok(Redirect::to(&format!("/s/{token}/v/{next}")).into_response());
    }
    render_video_page(&state, &v, &token, pos, None).await
}

/// The page of the participant's video at `pos` (checked to exist), recorded
/// as served; after a refused form, with its reason and answers.
async fn render_video_page(
    state: &AppState,
    v: &Visit,
    token: &str,
    pos: usize,
    refused: Option<Refused>,
) -> Result<Response, AppError> {
    let cond = &v.order[pos];
    let video = state
        .store
        .video(&cond.video_sha256)
        .await?
        .ok_or_else(|| AppError::Internal("a study video is missing".into()))?;
    state.store.record_view(token, &cond.id).await?;
    let questions = v
        .items_at(pos)
        .into_iter()
        .map(|key| {
            let (title, statement) = match Item::from_key(key) {
                Some(i) => (i.title(), i.statement()),
                None => (
                    "Attention check",
                    "To show that you are reading the statements, please select \"Agree\" here.",
                ),
            };
            let kept = refused
                .as_ref()
                .and_then(|r| r.kept.get(key))
                .map(|&r| i64::from(r));
            let selected = kept
                .or_else(|| v.values.get(&(cond.id.clone(), key.to_string())).copied())
                .unwrap_or(0);
            QuestionRow {
                key,
                title,
                statement,
                selected,
            }
        })
        .collect();
    let page = VideoPage {
        study: &v.info.study.name,
        token,
        csrf: &v.participant.csrf,
        label: v.info.label_of(&cond.method),
        video_url: format!("/media/{}", video.file_name()),
        media_type: &video.media_type,
        position: pos,
        number: pos + 1,
        total: v.order.len(),
        rated: v.is_rated(pos),
        questions,
        scale: SCALE
            .iter()
            .map(|&(value, text)| ScaleOption {
                value: value as i64,
                text,
            })
            .collect(),
        notice: refused
            .as_ref()
            .map(|r| r.notice.clone())
            .unwrap_or_default(),
        opens_in_ms: refused.as_ref().map(|r| r.opens_in_ms),
    };
    let status = if refused.is_some() {
        axum::http::StatusCode::CONFLICT
    } else {
        axum::http::StatusCode::OK
    };
    Ok((status, Html(page.render()?)).into_response())
}

/// Parses and checks one video's form: the CSRF token, every expected item
/// present exactly once with a rating 1..5, nothing else.
pub fn parse_ratings(
    form: &[(String, String)],
    expected: &[&'static str],
) -> Result<Vec<(String, u8)>, FormError> {
    let mut out: BTreeMap<&str, u8> = BTreeMap::new();
    for (k, val) in form {
        if k == "csrf" {
            continue;
        }
        let Some(key) = expected.iter().find(|e| **e == k) else {
            return Err(FormError(format!("unknown question {k:?}")));
        };
        let r =
            survey::questionnaire::parse_rating(val).map_err(|e| FormError(format!("{k}: {e}")))?;
        if out.insert(key, r).is_some() {
            return Err(FormError(format!("question {k:?} answered twice")));
        }
    }
    let missing: Vec<&str> = expected
        .iter()
        .filter(|e| !out.contains_key(*e))
        .copied()
        .collect();
    if !missing.is_empty() {
        return Err(FormError(format!(
            "please answer every question (missing: {})",
            missing.join(", ")
        )));
    }
    Ok(out.into_iter().map(|(k, r)| (k.to_string(), r)).collect())
}

async fn submit(
    State(state): State<AppState>,
    Path((token, pos)): Path<(String, usize)>,
    Form(form): Form<Vec<(String, String)>>,
) -> Result<Response, AppError> {
    let v = Visit::load(&state, &token, false).await?;
    let csrf = form
        .iter()
        .find(|(k, _)| k == "csrf")
        .map(|(_, v)| v.clone());
    v.check_csrf(csrf.as_ref())?;
    if v.participant.consented_ms.is_none() {
        return Err(AppError::Conflict("please give consent first".into()));
    }
    if pos >= v.order.len() {
        return Err(AppError::NotFound(format!("there is no video {}", pos + 1)));
    }
    if let Some(next) = v.next_position()
        && pos > next
    {
        return Err(AppError::Conflict(format!(
            "please rate the videos in order: video {} comes next",
            next + 1
        )));
    }
    let ratings = parse_ratings(&form, &v.items_at(pos))?;
    let (served, duration) = state.store.watch_times(&token, &v.order[pos].id).await?;
    let now = survey::store::now_ms();
    if !survey::store::watched_enough(served, duration, now) {
        match state.config.early_ratings {
            crate::EarlyRatings::Refuse => {
                // Never served: the page it comes back as, served now, starts the clock.
                let opens_in_ms =
                    survey::store::watch_wait_ms(served.or(Some(now)), duration, now).unwrap_or(0);
                let refused = Refused {
                    notice: format!(
                        "Your answers are kept, but not yet sent: please watch the video to its end before rating it. The questions open again in {} s.",
                        (opens_in_ms + 999) / 1000
                    ),
                    kept: ratings.into_iter().collect(),
                    opens_in_ms,
                };
                return render_video_page(&state, &v, &token, pos, Some(refused)).await;
            }
            crate::EarlyRatings::Flag => {
                tracing::info!("an early rating of video {} stored, flagged", pos + 1)
            }
        }
    }
    // Acknowledged (the redirect) only after the transaction has committed.
    state
        .store
        .submit_ratings(&token, &v.order[pos].id, pos, &ratings)
        .await?;
    // The next video: this one now has all its items (the form had them all).
    let mut v = v;
    let answered = ratings.len();
    v.answered.insert(v.order[pos].id.clone(), answered);
    match v.next_position() {
        Some(next) => Ok(Redirect::to(&format!("/s/{token}/v/{next}")).into_response()),
        None => {
            state.store.complete(&token).await?;
            Ok(Redirect::to(&format!("/s/{token}/done")).into_response())
        }
    }
}

async fn done(
    State(state): State<AppState>,
    Path(token): Path<String>,
) -> Result<Response, AppError> {
    let v = Visit::load(&state, &token, false).await?;
    if v.participant.completed_ms.is_none() {
        return Ok(Redirect::to(&format!("/s/{token}")).into_response());
    }
    let page = DonePage {
        study: &v.info.study.name,
        videos: v.order.len(),
    };
    Ok(Html(page.render()?).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    }

    #[test]
    fn forms_must_answer_every_item_once_on_the_scale() {
        let exp = ["comfort", "predictability"];
        let ok = parse_ratings(
            &f(&[("csrf", "x"), ("comfort", "1"), ("predictability", "5")]),
            &exp,
        );
        assert_eq!(ok.unwrap().len(), 2);
        for (form, why) in [
            (f(&[("comfort", "6"), ("predictability", "5")]), "outside"),
            (f(&[("comfort", "0"), ("predictability", "5")]), "outside"),
            (
                f(&[("comfort", "x"), ("predictability", "5")]),
                "whole number",
            ),
            (f(&[("comfort", "3")]), "missing: predictability"),
            (
                f(&[("comfort", "3"), ("comfort", "4"), ("predictability", "5")]),
                "twice",
            ),
            (
                f(&[("comfort", "3"), ("predictability", "5"), ("bogus", "1")]),
                "unknown",
            ),
        ] {
            let e = parse_ratings(&form, &exp).unwrap_err().to_string();
            assert!(e.contains(why), "{e}");
        }
    }
}
