//! 200 participants submitting at once through real HTTP on loopback (the
//! portal on a fresh SQLite file with its group-commit writer): every
//! acknowledged rating is read back with the value acknowledged last; none
//! is lost, none duplicated; a resubmitted form updates instead of adding rows.

use server::portal_load::{LoadOptions, run_load};
use survey::store::SqliteSync;

#[test]
fn two_hundred_simultaneous_participants_lose_and_duplicate_nothing() {
    let r = run_load(&LoadOptions {
        participants: 200,
        videos: 3,
        resubmit_first: true,
        database: None,
        sqlite_sync: SqliteSync::Full,
        seed: 11,
        rate: None,
    })
    .expect("the load run");
    eprintln!("{r:?}");
    assert_eq!(r.submissions, 200 * 4, "3 videos + 1 resubmission each");
    assert_eq!(r.lost, 0, "lost ratings");
    assert_eq!(
        r.wrong, 0,
        "ratings not equal to the last acknowledged value"
    );
    assert_eq!(r.extra, 0, "duplicated ratings");
}
