//! Two evaluations of the same methods on the same seeded episodes, episode
//! by episode (`sim_worker paired`): what a change between them (the safety
//! layer on or off, another setting) does to each method. Per method:
//!
//! - steps over the episodes both reached the goal in: the means and the
//!   paired t-test;
//! - proximity (every episode): the means and the paired t-test;
//! - contacts, at-fault contacts and those with people, per 100 episodes:
//!   the counts and the paired t-test of the per-episode counts;
//! - goals reached and aborts in each, and the episodes whose outcome
//!   differs;
//! - what the safety layer did in each (when it was on).

use crate::eval::{ContactCounts, EpisodeMetrics, ShieldSummary};
use protocol::Outcome;
use serde::{Deserialize, Serialize};
use stats::{paired_t_test, summarize95};
use std::collections::BTreeMap;

/// One metric in both evaluations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pair {
    pub a: f64,
    pub b: f64,
    /// (b - a) / a in % (None when a is 0).
    pub delta_pct: Option<f64>,
    /// The paired t-test's p (None when it cannot be computed: fewer than
    /// two pairs, or no variance).
    pub p: Option<f64>,
    pub pairs: usize,
}

impl Pair {
    fn of(a: &[f64], b: &[f64]) -> Option<Pair> {
        let (ma, mb) = (summarize95(a).ok()?.mean, summarize95(b).ok()?.mean);
        Some(Pair {
            a: ma,
            b: mb,
            delta_pct: (ma != 0.0).then(|| stats::delta_percent(mb, ma)),
            p: paired_t_test(b, a)
                .ok()
                .map(|t| t.p)
                .filter(|p| p.is_finite()),
            pairs: a.len(),
        })
    }
}

/// One method compared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedRow {
    pub method: String,
    pub episodes: usize,
    /// Over the episodes both reached the goal in.
    pub steps: Option<Pair>,
    pub proximity_pct: Option<Pair>,
    /// Per 100 episodes (the pair's means are per episode × 100).
    pub contacts: Option<Pair>,
    pub at_fault: Option<Pair>,
    pub at_fault_people: Option<Pair>,
    pub reached: (usize, usize),
    pub aborted: (usize, usize),
    /// Episodes whose outcome is not the same in both.
    pub outcome_changed: usize,
    pub shield: (Option<ShieldSummary>, Option<ShieldSummary>),
}

#[derive(Debug, thiserror::Error)]
pub enum PairedError {
    #[error(
        "{method}: episode {episode} is seed {a} in one evaluation and {b} in the other: not the same paired episodes"
    )]
    Unpaired {
        method: String,
        episode: usize,
        a: u64,
        b: u64,
    },
    #[error("{method}: {a} episodes in one evaluation, {b} in the other")]
    Count { method: String, a: usize, b: usize },
}

fn by_method(eps: &[EpisodeMetrics]) -> BTreeMap<&str, Vec<&EpisodeMetrics>> {
    let mut m: BTreeMap<&str, Vec<&EpisodeMetrics>> = BTreeMap::new();
    for e in eps {
        m.entry(e.method.as_str()).or_default().push(e);
    }
    for v in m.values_mut() {
        v.sort_by_key(|e| e.episode);
    }
    m
}

/// Every method in both evaluations, compared (methods in only one are left
/// out).
pub fn compare(a: &[EpisodeMetrics], b: &[EpisodeMetrics]) -> Result<Vec<PairedRow>, PairedError> {
    let (ma, mb) = (by_method(a), by_method(b));
    let mut rows = Vec::new();
    for (method, ea) in &ma {
        let Some(eb) = mb.get(method) else { continue };
        if ea.len() != eb.len() {
            return Err(PairedError::Count {
                method: method.to_string(),
                a: ea.len(),
                b: eb.len(),
            });
        }
        for (x, y) in ea.iter().zip(eb) {
            if x.seed != y.seed || x.episode != y.episode {
                return Err(PairedError::Unpaired {
                    method: method.to_string(),
                    episode: x.episode,
                    a: x.seed,
                    b: y.seed,
                });
            }
        }
        let both: Vec<(&&EpisodeMetrics, &&EpisodeMetrics)> = ea
            .iter()
            .zip(eb.iter())
            .filter(|(x, y)| x.outcome == Outcome::ReachedGoal && y.outcome == Outcome::ReachedGoal)
            .collect();
        let steps = Pair::of(
            &both.iter().map(|(x, _)| x.steps as f64).collect::<Vec<_>>(),
            &both.iter().map(|(_, y)| y.steps as f64).collect::<Vec<_>>(),
        );
        let col = |f: &dyn Fn(&EpisodeMetrics) -> Option<f64>| -> Option<Pair> {
            let xa: Option<Vec<f64>> = ea.iter().map(|e| f(e)).collect();
            let xb: Option<Vec<f64>> = eb.iter().map(|e| f(e)).collect();
            Pair::of(&xa?, &xb?)
        };
        let per100 = |f: fn(&ContactCounts) -> usize| {
            move |e: &EpisodeMetrics| e.contacts().map(|c| 100.0 * f(&c) as f64)
        };
        let count = |eps: &[&EpisodeMetrics], f: &dyn Fn(&EpisodeMetrics) -> bool| {
            eps.iter().filter(|e| f(e)).count()
        };
        rows.push(PairedRow {
            method: method.to_string(),
            episodes: ea.len(),
            steps,
            proximity_pct: col(&|e| Some(e.proximity_pct)),
            contacts: col(&per100(ContactCounts::total)),
            at_fault: col(&per100(|c| c.at_fault)),
            at_fault_people: col(&per100(|c| c.at_fault_people)),
            reached: (
                count(ea, &|e| e.outcome == Outcome::ReachedGoal),
                count(eb, &|e| e.outcome == Outcome::ReachedGoal),
            ),
            aborted: (
                count(ea, &|e| e.outcome.is_aborted()),
                count(eb, &|e| e.outcome.is_aborted()),
            ),
            outcome_changed: ea
                .iter()
                .zip(eb.iter())
                .filter(|(x, y)| x.outcome != y.outcome)
                .count(),
            shield: (
                ShieldSummary::of(ea.iter().copied()),
                ShieldSummary::of(eb.iter().copied()),
            ),
        });
    }
    Ok(rows)
}

fn fmt_pair(p: &Option<Pair>, prec: usize) -> String {
    match p {
        Some(p) => format!(
            "{:.prec$} -> {:.prec$} ({}, p={})",
            p.a,
            p.b,
            p.delta_pct.map_or("—".into(), |d| format!("{d:+.0}%")),
            p.p.map_or("—".into(), |p| if p < 0.001 {
                "<0.001".into()
            } else {
                format!("{p:.3}")
            }),
        ),
        None => "—".into(),
    }
}

/// The rows as text, A's figure -> B's.
pub fn format_paired(rows: &[PairedRow]) -> String {
    let mut out = String::new();
    for r in rows {
        let shield = |s: &Option<ShieldSummary>| {
            s.map_or("off".to_string(), |s| {
                format!("{:.2}% changed", s.changed_pct)
            })
        };
        out.push_str(&format!(
            "{} ({} paired episodes; safety layer {} -> {})\n  steps (both reached, {} pairs)  {}\n  proximity %                    {}\n  contacts /100 episodes         {}\n  at fault /100                  {}\n  at fault, people /100          {}\n  reached {} -> {}  aborted {} -> {}  outcome changed in {}\n",
            r.method,
            r.episodes,
            shield(&r.shield.0),
            shield(&r.shield.1),
            r.steps.as_ref().map_or(0, |p| p.pairs),
            fmt_pair(&r.steps, 1),
            fmt_pair(&r.proximity_pct, 2),
            fmt_pair(&r.contacts, 0),
            fmt_pair(&r.at_fault, 0),
            fmt_pair(&r.at_fault_people, 0),
            r.reached.0,
            r.reached.1,
            r.aborted.0,
            r.aborted.1,
            r.outcome_changed,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(
        method: &str,
        i: usize,
        steps: usize,
        reached: bool,
        static_contacts: usize,
    ) -> EpisodeMetrics {
        let mut e = EpisodeMetrics {
            seed: 10 + i as u64,
            outcome: if reached {
                Outcome::ReachedGoal
            } else {
                Outcome::AbortedNoPlan
            },
            proximity_pct: 10.0 + i as f64,
            collisions: static_contacts,
            path_length: 20.0,
            ..EpisodeMetrics::blank(method, i, steps)
        };
        e.set_contacts(Some(ContactCounts {
            static_scene: static_contacts,
            at_fault: static_contacts,
            ..ContactCounts::default()
        }));
        e
    }

    /// Hand-computed: steps over the pairs both reached (episodes 0..3), the
    /// paired t-test of the differences, contacts per 100 episodes.
    #[test]
    fn two_evaluations_are_compared_episode_by_episode() {
        let a: Vec<EpisodeMetrics> = (0..4)
            .map(|i| ep("m", i, 100 + 10 * i, true, i % 2))
            .chain([ep("m", 4, 300, true, 1), ep("only_a", 0, 1, true, 0)])
            .collect();
        // B: 5 more steps on 0, 6 on 1, 7 on 2, 8 on 3; episode 4 aborted;
        // no contacts.
        let b: Vec<EpisodeMetrics> = (0..4)
            .map(|i| ep("m", i, 105 + 11 * i, true, 0))
            .chain([ep("m", 4, 50, false, 0)])
            .collect();
        let rows = compare(&a, &b).unwrap();
        assert_eq!(rows.len(), 1, "only the methods in both");
        let r = &rows[0];
        let s = r.steps.as_ref().unwrap();
        assert_eq!(s.pairs, 4);
        assert_eq!((s.a, s.b), (115.0, 121.5));
        // Differences 5, 6, 7, 8: mean 6.5, sd 1.29099, t = 10.07 on 3 df.
        assert!((s.p.unwrap() - 0.002_08).abs() < 2e-4, "{s:?}");
        let c = r.contacts.as_ref().unwrap();
        assert_eq!((c.a, c.b), (60.0, 0.0));
        assert_eq!(
            (r.reached, r.aborted, r.outcome_changed),
            ((5, 4), (0, 1), 1)
        );
        let mut shifted = b.clone();
        shifted[2].seed = 99;
        assert!(matches!(
            compare(&a, &shifted),
            Err(PairedError::Unpaired { episode: 2, .. })
        ));
    }
}
