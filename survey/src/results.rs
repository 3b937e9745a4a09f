//! The study's results: the paper's Table II (MOS per method and item with a
//! 95% CI) and paired comparisons against a baseline method.
//!
//! A participant rates each method several times (once per scenario), and
//! those ratings are not independent. So each participant's ratings of a
//! method on an item are first averaged, and the MOS, its Student-t CI and the
//! paired tests are over participants (n = participants, shown with the number
//! of ratings behind it).

use crate::questionnaire::Item;
use serde::Serialize;
use std::collections::BTreeMap;

/// One stored rating, as the results need it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rating {
    pub participant: String,
    pub method: String,
    pub scenario: String,
    pub item: Item,
    /// 1..=5
    pub rating: u8,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MosCell {
    pub participants: usize,
    pub ratings: usize,
    pub mos: f64,
    pub ci_low: f64,
    pub ci_high: f64,
}

/// Table II: rows are methods, columns items.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MosTable {
    pub methods: Vec<String>,
    pub cells: BTreeMap<(String, Item), MosCell>,
}

impl MosTable {
    pub fn cell(&self, method: &str, item: Item) -> Option<&MosCell> {
        self.cells.get(&(method.to_string(), item))
    }
}

/// Each participant's mean rating of each (method, item), and how many ratings.
fn participant_means(
    ratings: &[Rating],
) -> BTreeMap<(String, Item), BTreeMap<String, (f64, usize)>> {
    let mut sums: BTreeMap<(String, Item), BTreeMap<String, (f64, usize)>> = BTreeMap::new();
    for r in ratings {
        let e = sums
            .entry((r.method.clone(), r.item))
            .or_default()
            .entry(r.participant.clone())
            .or_default();
        e.0 += r.rating as f64;
        e.1 += 1;
    }
    for per in sums.values_mut() {
        for (s, n) in per.values_mut() {
            *s /= *n as f64;
        }
    }
    sums
}

/// MOS with 95% CI (Student t over participants) per method and item.
pub fn mos_table(ratings: &[Rating]) -> MosTable {
    let means = participant_means(ratings);
    let mut methods: Vec<String> = ratings.iter().map(|r| r.method.clone()).collect();
    methods.sort();
    methods.dedup();
    let mut cells = BTreeMap::new();
    for ((method, item), per) in &means {
        let xs: Vec<f64> = per.values().map(|(m, _)| *m).collect();
        let s = stats::summarize95(&xs).expect("ratings are finite and non-empty");
        cells.insert(
            (method.clone(), *item),
            MosCell {
                participants: xs.len(),
                ratings: per.values().map(|(_, n)| n).sum(),
                mos: s.mean,
                ci_low: s.ci_low,
                ci_high: s.ci_high,
            },
        );
    }
    MosTable { methods, cells }
}

/// A method against the baseline on one item, over the participants who rated both.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    pub method: String,
    pub item: Item,
    pub participants: usize,
    /// Mean over participants of (method - baseline).
    pub mean_difference: f64,
    /// Wilcoxon signed-rank (normal approximation, tie-corrected); None when
    /// every difference is zero or no participant rated both.
    pub wilcoxon_statistic: Option<f64>,
    pub p: Option<f64>,
}

pub fn compare_to_baseline(ratings: &[Rating], baseline: &str) -> Vec<Comparison> {
    let means = participant_means(ratings);
    let mut out = Vec::new();
    for ((method, item), per) in &means {
        if method == baseline {
            continue;
        }
        let Some(base) = means.get(&(baseline.to_string(), *item)) else {
            continue;
        };
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for (p, (m, _)) in per {
            if let Some((bm, _)) = base.get(p) {
                a.push(*m);
                b.push(*bm);
            }
        }
        let w = stats::wilcoxon_signed_rank(&a, &b).ok();
        let n = a.len();
        out.push(Comparison {
            method: method.clone(),
            item: *item,
            participants: n,
            mean_difference: if n == 0 {
                f64::NAN
            } else {
                a.iter().zip(&b).map(|(x, y)| x - y).sum::<f64>() / n as f64
            },
            wilcoxon_statistic: w.map(|w| w.statistic),
            p: w.map(|w| w.p),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(p: &str, m: &str, s: &str, item: Item, v: u8) -> Rating {
        Rating {
            participant: p.into(),
            method: m.into(),
            scenario: s.into(),
            item,
            rating: v,
        }
    }

    /// Reference values computed by hand (and with Python's statistics module
    /// and the t quantile t(0.975, 4) = 2.7764451051977987: half width 0.8779890...), not with this crate.
    #[test]
    fn mos_is_over_participant_means() {
        let it = Item::PerceivedSafety;
        let mut v = Vec::new();
        // Participant means for "rl_oe": p1 4 (3,5), p2 5, p3 3, p4 4, p5 4.
        v.push(r("p1", "rl_oe", "hallway", it, 3));
        v.push(r("p1", "rl_oe", "doorway", it, 5));
        for (p, x) in [("p2", 5), ("p3", 3), ("p4", 4), ("p5", 4)] {
            v.push(r(p, "rl_oe", "hallway", it, x));
        }
        let t = mos_table(&v);
        let c = t.cell("rl_oe", it).unwrap();
        assert_eq!((c.participants, c.ratings), (5, 6));
        assert!((c.mos - 4.0).abs() < 1e-12);
        // sd = sqrt(0.5); half width = 2.7764451051977987 * sqrt(0.5) / sqrt(5)
        let hw = 0.877_989_033_085_084_5;
        assert!((c.ci_high - 4.0 - hw).abs() < 1e-9, "{c:?}");
        assert!((4.0 - c.ci_low - hw).abs() < 1e-9, "{c:?}");
        assert_eq!(t.methods, ["rl_oe"]);
        assert!(t.cell("rl_oe", Item::Comfort).is_none());
    }

    /// Differences (method - baseline) over 6 participants: 1, 2, -1, 2, 1, 1.
    /// |d| ranks with ties: 1,1,1,1 -> 2.5 each; 2,2 -> 5.5 each; W- = 2.5,
    /// W+ = 18.5; mean 10.5, var = 6*7*13/24 - ((4^3-4) + (2^3-2))/48 = 22.75 - 1.375;
    /// z = (2.5 - 10.5)/sqrt(21.375); p = erfc(|z|/sqrt 2) = 0.0835656... (Python math.erfc).
    #[test]
    fn paired_comparison_matches_the_hand_computation() {
        let it = Item::OverallSatisfaction;
        let d = [1, 2, -1, 2, 1, 1];
        let mut v = Vec::new();
        for (i, di) in d.iter().enumerate() {
            let p = format!("p{i}");
            v.push(r(&p, "dwa", "hallway", it, 3));
            v.push(r(&p, "rl_oe", "hallway", it, (3 + di) as u8));
        }
        // A participant who rated only one method does not enter the test.
        v.push(r("lonely", "rl_oe", "hallway", it, 5));
        let c = compare_to_baseline(&v, "dwa");
        assert_eq!(c.len(), 1);
        let c = &c[0];
        assert_eq!((c.method.as_str(), c.participants), ("rl_oe", 6));
        assert!((c.mean_difference - 1.0).abs() < 1e-12);
        assert_eq!(c.wilcoxon_statistic, Some(2.5));
        let z: f64 = (2.5 - 10.5) / 21.375f64.sqrt();
        let want = 0.083_565_649_833_575_34;
        assert!((c.p.unwrap() - want).abs() < 1e-6, "{c:?} (z {z})");
    }
}
