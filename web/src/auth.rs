//! Admin authentication: one argon2-hashed password (set at first start, from
//! `TETHER_ADMIN_PASSWORD` or generated and printed once), sessions in the
//! database keyed by the SHA-256 of a random cookie token (HttpOnly, Secure,
//! SameSite=Strict), and a CSRF token per session that every admin form
//! carries and every admin POST checks. A session ends at its expiry
//! (`PortalConfig::session_hours`), after `PortalConfig::session_idle`
//! without a request, at logout, and for everyone when the admin password
//! changes (`Store::set_admin_password_hash` deletes every session).

use crate::{AppError, AppState};
use argon2::Argon2;
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum_extra::extract::cookie::{Cookie, CookieJar, SameSite};
use sha2::{Digest, Sha256};
use survey::store::{Session, Store, StoreError, now_ms, random_token};

pub const SESSION_COOKIE: &str = "tether_session";
pub const LOGIN_CSRF_COOKIE: &str = "tether_login_csrf";

/// The shortest admin password accepted (from TETHER_ADMIN_PASSWORD and the
/// change-password form).
pub const MIN_PASSWORD_LEN: usize = 8;

pub fn hash_password(password: &str) -> Result<String, AppError> {
    use rand::RngCore;
    let mut salt = [0u8; 16];
    rand::rng().fill_bytes(&mut salt);
    let salt = SaltString::encode_b64(&salt).map_err(|e| AppError::Internal(e.to_string()))?;
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| AppError::Internal(format!("hashing the password: {e}")))
}

pub fn verify_password(password: &str, hash: &str) -> bool {
    PasswordHash::new(hash)
        .map(|h| {
            Argon2::default()
                .verify_password(password.as_bytes(), &h)
                .is_ok()
        })
        .unwrap_or(false)
}

/// How the admin password was settled at start.
#[derive(Debug, PartialEq, Eq)]
pub enum AdminPassword {
    /// Already in the database (an environment password, if given, replaced it).
    Existing,
    FromEnvironment,
    /// None existed and none was given: this one was generated; show it once.
    Generated(String),
}

/// Makes sure an admin password hash exists. `from_env` (TETHER_ADMIN_PASSWORD)
/// always wins, so an operator can reset a forgotten password.
pub async fn ensure_admin_password(
    store: &Store,
    from_env: Option<&str>,
) -> Result<AdminPassword, AppError> {
    if let Some(p) = from_env {
        if p.chars().count() < MIN_PASSWORD_LEN {
            return Err(AppError::BadRequest(format!(
                "TETHER_ADMIN_PASSWORD must have at least {} characters",
                MIN_PASSWORD_LEN
            )));
        }
        store.set_admin_password_hash(&hash_password(p)?).await?;
        return Ok(AdminPassword::FromEnvironment);
    }
    if store.admin_password_hash().await?.is_some() {
        return Ok(AdminPassword::Existing);
    }
    let generated = random_token(12);
    store
        .set_admin_password_hash(&hash_password(&generated)?)
        .await?;
    Ok(AdminPassword::Generated(generated))
}

pub fn sha256_hex(s: &str) -> String {
    hex::encode(Sha256::digest(s.as_bytes()))
}

/// Compares secrets without leaking where they differ.
pub fn same_secret(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

/// A browser-session cookie (the server expires sessions itself).
pub fn cookie(name: &'static str, value: String, state: &AppState) -> Cookie<'static> {
    Cookie::build((name, value))
        .http_only(true)
        .secure(state.config.secure_cookies)
        .same_site(SameSite::Strict)
        .path("/")
        .build()
}

/// Starts a session; returns the cookie to set.
pub async fn start_session(state: &AppState) -> Result<Cookie<'static>, StoreError> {
    let token = random_token(32);
    let now = now_ms();
    let hours = state.config.session_hours;
    state
        .store
        .create_session(&Session {
            token_sha256: sha256_hex(&token),
            csrf: random_token(16),
            created_ms: now,
            expires_ms: now + hours * 3_600_000,
            last_seen_ms: now,
        })
        .await?;
    Ok(cookie(SESSION_COOKIE, token, state))
}

/// A logged-in admin: extracting it from a request fails with
/// [`AppError::LoginRequired`] (a redirect to the login page) without a live session.
pub struct Admin {
    pub session: Session,
}

impl Admin {
    /// Checks the `csrf` field of a submitted form.
    pub fn check_form(
        &self,
        form: &std::collections::BTreeMap<String, String>,
    ) -> Result<(), AppError> {
        self.check_csrf(form.get("csrf").map(String::as_str).unwrap_or(""))
    }

    /// Checks a form's CSRF token against the session's.
    pub fn check_csrf(&self, sent: &str) -> Result<(), AppError> {
        if same_secret(&self.session.csrf, sent) {
            Ok(())
        } else {
            Err(AppError::Forbidden(
                "the form's security token is missing or stale; reload the page and try again"
                    .into(),
            ))
        }
    }
}

impl FromRequestParts<AppState> for Admin {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Admin, AppError> {
        let jar = CookieJar::from_headers(&parts.headers);
        let token = jar
            .get(SESSION_COOKIE)
            .map(|c| c.value().to_string())
            .ok_or(AppError::LoginRequired)?;
        let idle_ms = state.config.session_idle.as_millis() as i64;
        let session = state
            .store
            .session(&sha256_hex(&token), idle_ms)
            .await?
            .ok_or(AppError::LoginRequired)?;
        Ok(Admin { session })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_hash_with_salt_and_verify() {
        let a = hash_password("correct horse").unwrap();
        let b = hash_password("correct horse").unwrap();
        assert!(a.starts_with("$argon2id$"), "{a}");
        assert_ne!(a, b, "salted");
        assert!(verify_password("correct horse", &a));
        assert!(!verify_password("correct horsf", &a));
        assert!(!verify_password("x", "not a hash"));
    }

    #[test]
    fn secrets_compare_exactly() {
        assert!(same_secret("abc", "abc"));
        assert!(!same_secret("abc", "abd"));
        assert!(!same_secret("abc", "ab"));
        assert!(!same_secret("", "a"));
    }
}
