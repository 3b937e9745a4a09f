//! The user study's domain, free of HTTP:
//! - [`questionnaire`]: the paper's six items on a labelled 5-point scale;
//! - [`design`]: counterbalanced video orders (Williams Latin squares) and
//!   blinded method labels (Robot A, B, ...);
//! - [`results`]: MOS per method and item with Student-t 95% CIs (the paper's
//!   Table II) and paired Wilcoxon signed-rank tests against a baseline;
//! - [`store`]: studies, videos, participants and ratings in SQLite or PostgreSQL;
//! - [`db`]: the portal's database pool, which the server's run store shares.

pub mod db;
pub mod design;
pub mod questionnaire;
pub mod results;
pub mod store;
