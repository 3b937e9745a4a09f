//! What stands between the login form and the password hash:
//!
//! - a rate limit per client address and one over all addresses (governor):
//!   past either, the answer is 429 with `Retry-After`, and argon2 does not
//!   run;
//! - a delay that doubles with each wrong password from an address (from the
//!   second on), up to [`MAX_DELAY`]; a right password clears it;
//! - argon2 on the blocking pool behind a small semaphore, so that concurrent
//!   posts cannot take the async threads participants' pages run on.

use governor::{DefaultDirectRateLimiter, DefaultKeyedRateLimiter, Quota, RateLimiter};
use std::collections::HashMap;
use std::net::{IpAddr, Ipv4Addr};
use std::num::NonZeroU32;
use std::sync::Mutex;
use std::time::Duration;

/// The longest a wrong password's answer is held back.
pub const MAX_DELAY: Duration = Duration::from_secs(8);

/// Password checks running at once.
const ARGON2_AT_ONCE: usize = 2;

pub struct LoginGuard {
    per_address: DefaultKeyedRateLimiter<IpAddr>,
    global: DefaultDirectRateLimiter,
    failures: Mutex<HashMap<IpAddr, u32>>,
    argon2: tokio::sync::Semaphore,
    /// The first doubled delay (the second wrong password's).
    base_delay: Duration,
}

/// Too many attempts: try again after this long.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TooMany(pub Duration);

/// The key of a request without a peer address (in-process tests).
pub const NO_ADDRESS: IpAddr = IpAddr::V4(Ipv4Addr::UNSPECIFIED);

/// The client's address, as the portal serves with `ConnectInfo`
/// ([`NO_ADDRESS`] without it).
pub fn client_address(extensions: &axum::http::Extensions) -> IpAddr {
    extensions
        .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
        .map_or(NO_ADDRESS, |c| c.0.ip())
}

impl LoginGuard {
    /// `per_minute` attempts per address (a burst of 5) and ten times that
    /// over all addresses.
    pub fn new(per_minute: u32, base_delay: Duration) -> LoginGuard {
        let n = NonZeroU32::new(per_minute.max(1)).expect("positive");
        let burst = NonZeroU32::new(5).expect("positive");
        let all = NonZeroU32::new(per_minute.max(1) * 10).expect("positive");
        LoginGuard {
            per_address: RateLimiter::keyed(Quota::per_minute(n).allow_burst(burst)),
            global: RateLimiter::direct(Quota::per_minute(all).allow_burst(all)),
            failures: Mutex::new(HashMap::new()),
            argon2: tokio::sync::Semaphore::new(ARGON2_AT_ONCE),
            base_delay,
        }
    }

    /// May `address` try now?
    pub fn admit(&self, address: IpAddr) -> Result<(), TooMany> {
        let clock = governor::clock::DefaultClock::default();
        use governor::clock::Clock;
        let wait = |nu: governor::NotUntil<_>| TooMany(nu.wait_time_from(clock.now()));
        self.per_address.check_key(&address).map_err(wait)?;
        self.global.check().map_err(wait)
    }

    /// Checks `password` against `hash` off the async threads.
    pub async fn verify(&self, password: String, hash: String) -> bool {
        let Ok(_permit) = self.argon2.acquire().await else {
            return false;
        };
        tokio::task::spawn_blocking(move || crate::auth::verify_password(&password, &hash))
            .await
            .unwrap_or(false)
    }

    /// Records a wrong password from `address`; returns how long to hold
    /// the answer back.
    pub fn failed(&self, address: IpAddr) -> Duration {
        let mut f = self.failures.lock().expect("failures lock");
        // Forget the oldest addresses rather than grow without bound.
        if f.len() > 10_000 {
            f.clear();
        }
        let n = f.entry(address).or_insert(0);
        *n += 1;
        match *n {
            1 => Duration::ZERO,
            k => self
                .base_delay
                .saturating_mul(1 << (k - 2).min(16))
                .min(MAX_DELAY),
        }
    }

    /// One attempt's password check after [`admit`](Self::admit): argon2
    /// against `hash` (None: no password is set, so nothing matches), and on
    /// a wrong password the growing delay before returning; a right one
    /// clears the address's delay.
    pub async fn attempt(&self, address: IpAddr, password: String, hash: Option<String>) -> bool {
        let right = match hash {
            Some(h) => self.verify(password, h).await,
            None => false,
        };
        if right {
            self.succeeded(address);
        } else {
            tokio::time::sleep(self.failed(address)).await;
        }
        right
    }

    /// A right password clears the address's delay.
    pub fn succeeded(&self, address: IpAddr) {
        self.failures
            .lock()
            .expect("failures lock")
            .remove(&address);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_delay_doubles_from_the_second_failure_and_clears_on_success() {
        let g = LoginGuard::new(10, Duration::from_millis(250));
        let a = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 1));
        let delays: Vec<u128> = (0..8).map(|_| g.failed(a).as_millis()).collect();
        assert_eq!(delays, [0, 250, 500, 1000, 2000, 4000, 8000, 8000]);
        g.succeeded(a);
        assert_eq!(g.failed(a), Duration::ZERO);
        // Another address is not held back by the first one's failures.
        assert_eq!(
            g.failed(IpAddr::V4(Ipv4Addr::new(10, 0, 0, 2))),
            Duration::ZERO
        );
    }

    #[test]
    fn attempts_past_the_burst_are_refused_per_address_and_globally() {
        let g = LoginGuard::new(1, Duration::ZERO);
        let a = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 1));
        for _ in 0..5 {
            g.admit(a).unwrap();
        }
        let TooMany(wait) = g.admit(a).unwrap_err();
        assert!(
            wait > Duration::ZERO && wait <= Duration::from_secs(60),
            "{wait:?}"
        );
        // Other addresses go on until the global budget (10 per minute) is spent.
        for i in 2..=6 {
            g.admit(IpAddr::V4(Ipv4Addr::new(10, 0, 0, i))).unwrap();
        }
        assert!(g.admit(IpAddr::V4(Ipv4Addr::new(10, 0, 0, 7))).is_err());
    }
}
