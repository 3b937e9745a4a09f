//! The store's integration tests on both backends (SQLite, and PostgreSQL
//! through `#[sqlx::test]`), one binary: each links sqlx with both drivers.

mod group_commit;
mod studies;
