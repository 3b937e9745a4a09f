//! Counterbalancing and blinding.
//!
//! Orders come from a Williams design: a Latin square (every video once per
//! participant, every video at every position equally often) that also
//! balances first-order carry-over (every video follows every other equally
//! often), so neither fatigue nor the previous video favours a method. For an
//! odd number of videos the design needs the square and its mirror (2n rows).
//! Participant k takes row k mod rows, so a study balanced over complete
//! multiples of the row count stays balanced.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// The rows of a Williams design for `n` conditions (n rows when n is even, 2n
/// when odd); each row is an order of 0..n.
pub fn williams_design(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return Vec::new();
    }
    // First row: 0, n-1, 1, n-2, 2, ...; row r adds r to every entry (mod n).
    let mut first = Vec::with_capacity(n);
    let (mut lo, mut hi) = (0usize, n);
    for j in 0..n {
        if j.is_multiple_of(2) {
            first.push(lo);
            lo += 1;
        } else {
            hi -= 1;
            first.push(hi);
        }
    }
    let mut rows: Vec<Vec<usize>> = (0..n)
        .map(|r| first.iter().map(|c| (c + r) % n).collect())
        .collect();
    if !n.is_multiple_of(2) {
        let mirrored: Vec<Vec<usize>> = rows
            .iter()
            .map(|r| r.iter().rev().copied().collect())
            .collect();
        rows.extend(mirrored);
    }
    rows
}

/// The order in which participant `k` (0-based, in order of arrival) sees `n`
/// videos: a row of the Williams design, applied to a study-wide seeded
/// permutation of the videos (so which video is "condition 0" is not fixed by
/// the order the admin listed them in).
pub fn participant_order(n: usize, k: usize, study_seed: u64) -> Vec<usize> {
    let rows = williams_design(n);
    if rows.is_empty() {
        return Vec::new();
    }
    let mut perm: Vec<usize> = (0..n).collect();
    perm.shuffle(&mut ChaCha8Rng::seed_from_u64(study_seed ^ 0x0bde_25ed));
    rows[k % rows.len()].iter().map(|&c| perm[c]).collect()
}

/// Blinded labels: method i is shown as `labels[i]` ("Robot A", ...), the
/// letters assigned by a study-wide seeded permutation so that A is not always
/// the first method listed.
pub fn blinded_labels(methods: usize, study_seed: u64) -> Vec<String> {
    let mut letters: Vec<usize> = (0..methods).collect();
    letters.shuffle(&mut ChaCha8Rng::seed_from_u64(study_seed ^ 0x00b1_17d0));
    letters
        .iter()
        .map(|&i| format!("Robot {}", letter(i)))
        .collect()
}

/// A, B, ..., Z, AA, AB, ...
fn letter(mut i: usize) -> String {
    let mut s = Vec::new();
    loop {
        s.push(b'A' + (i % 26) as u8);
        if i < 26 {
            break;
        }
        i = i / 26 - 1;
    }
    s.reverse();
    String::from_utf8(s).expect("ASCII")
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn check_balance(n: usize) {
        let rows = williams_design(n);
        assert_eq!(rows.len(), if n.is_multiple_of(2) { n } else { 2 * n });
        // Every row is a permutation.
        for r in &rows {
            let mut s = r.clone();
            s.sort();
            assert_eq!(s, (0..n).collect::<Vec<_>>(), "{rows:?}");
        }
        // Every condition at every position equally often.
        let per = rows.len() / n;
        for pos in 0..n {
            for c in 0..n {
                let k = rows.iter().filter(|r| r[pos] == c).count();
                assert_eq!(k, per, "condition {c} at position {pos}: {rows:?}");
            }
        }
        // Every ordered pair (a then b, a != b) adjacent equally often.
        if n >= 2 {
            let mut counts = vec![vec![0usize; n]; n];
            for r in &rows {
                for w in r.windows(2) {
                    counts[w[0]][w[1]] += 1;
                }
            }
            let want = rows.len() * (n - 1) / (n * (n - 1));
            for (a, row) in counts.iter().enumerate() {
                for (b, &k) in row.iter().enumerate() {
                    if a != b {
                        assert_eq!(k, want, "{a}->{b}: {rows:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn williams_designs_are_balanced() {
        for n in 1..=12 {
            check_balance(n);
        }
        assert_eq!(
            williams_design(4),
            vec![
                vec![0, 3, 1, 2],
                vec![1, 0, 2, 3],
                vec![2, 1, 3, 0],
                vec![3, 2, 0, 1]
            ]
        );
    }

    #[test]
    fn labels_are_letters_in_a_seeded_order() {
        let l = blinded_labels(3, 7);
        let mut sorted = l.clone();
        sorted.sort();
        assert_eq!(sorted, ["Robot A", "Robot B", "Robot C"]);
        assert_eq!(l, blinded_labels(3, 7));
        assert_eq!(letter(0), "A");
        assert_eq!(letter(25), "Z");
        assert_eq!(letter(26), "AA");
        assert_eq!(letter(27), "AB");
    }

    proptest! {
        #[test]
        fn orders_are_permutations_and_repeat_per_seed(n in 1usize..15, k in 0usize..100, seed in any::<u64>()) {
            let o = participant_order(n, k, seed);
            let mut s = o.clone();
            s.sort();
            prop_assert_eq!(s, (0..n).collect::<Vec<_>>());
            prop_assert_eq!(o, participant_order(n, k, seed));
        }
    }
}
