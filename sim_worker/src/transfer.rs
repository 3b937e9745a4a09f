//! The transfer table (`sim_worker transfer DIR`): every method of a suite's
//! evaluations ([`crate::suite`]) under every condition, its change from the
//! reference condition, and whether one method (`focus`, e.g. RL+OE)
//! degrades less than each other.
//!
//! A method is pooled over its training seeds (`NAME_seedK`,
//! [`crate::seeds::method_and_seed`]): the unit of every mean, CI and test
//! is the episode, each episode's value the mean over the method's seeds
//! (its seeds share the episode's scenario, so they are not independent
//! samples). Per episode, a metric is:
//! - reached: 100 when the episode reached its goal, else 0 (its mean is
//!   the % of goals reached);
//! - proximity: the episode's proximity %, measured with the true distance
//!   to the nearest obstacle (a perfect scanner's), not the perturbed
//!   scanner's ([`crate::world::StepResult::true_min_range`]);
//! - at-fault contacts: the contacts the robot was at fault for, x 100
//!   (its mean is per 100 episodes); with people alone as well;
//! - RMSE: the similarity to the reference planner's commands;
//! - steps: over the episodes that reached the goal only.
//!
//! The tests:
//! - **A condition's change** (condition - reference, per method): the
//!   paired t-test over the episodes both evaluations ran, when they ran the
//!   same episodes (the same map, the same seeds: a perturbation of the
//!   world); otherwise (another map) Welch's t-test. Steps always Welch's,
//!   over every seed's episodes that reached the goal (which differ by
//!   seed).
//! - **Degrades less** (focus against another method X, per condition and
//!   metric): per episode, the gap focus - X (each method's value averaged
//!   over its seeds), in the condition and in the reference. The change of
//!   the gap is the difference in differences: the paired t-test of the
//!   gaps when the episodes pair, Welch's otherwise. A negative change in
//!   proximity, contacts or RMSE, or a positive one in reached, means the
//!   focus degraded less than X. The p-values are two-sided and uncorrected
//!   for the number of tests.

use crate::eval::EpisodeMetrics;
use crate::seeds::{Evaluated, method_and_seed};
use crate::suite::SuiteRecord;
use protocol::Outcome;
use serde::{Deserialize, Serialize};
use stats::{paired_t_test, summarize95, welch_t_test};
use std::collections::BTreeMap;

/// A per-episode metric of the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    Reached,
    Proximity,
    AtFault,
    AtFaultPeople,
    Rmse,
}

impl Metric {
    pub const ALL: [Metric; 5] = [
        Metric::Reached,
        Metric::Proximity,
        Metric::AtFault,
        Metric::AtFaultPeople,
        Metric::Rmse,
    ];

    /// Its key in JSON and file names.
    pub fn key(self) -> &'static str {
        match self {
            Metric::Reached => "reached",
            Metric::Proximity => "proximity",
            Metric::AtFault => "at_fault",
            Metric::AtFaultPeople => "at_fault_people",
            Metric::Rmse => "rmse",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Metric::Reached => "reached %",
            Metric::Proximity => "proximity %",
            Metric::AtFault => "at-fault contacts /100 ep",
            Metric::AtFaultPeople => "at-fault with people /100 ep",
            Metric::Rmse => "RMSE",
        }
    }

    /// Whether a larger value is better.
    pub fn higher_is_better(self) -> bool {
        self == Metric::Reached
    }

    /// The episode's value (None: not recorded, e.g. contacts in records
    /// older than contacts).
    pub fn of(self, e: &EpisodeMetrics) -> Option<f64> {
        match self {
            Metric::Reached => Some(if e.outcome == Outcome::ReachedGoal {
                100.0
            } else {
                0.0
            }),
            Metric::Proximity => Some(e.proximity_pct),
            Metric::AtFault => e.at_fault_contacts.map(|c| 100.0 * c as f64),
            Metric::AtFaultPeople => e.at_fault_people.map(|c| 100.0 * c as f64),
            Metric::Rmse => Some(e.rmse).filter(|r| r.is_finite()),
        }
    }
}

/// A mean with its 95% CI.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Mean {
    pub mean: f64,
    pub half_width: f64,
    pub n: usize,
}

impl Mean {
    fn of(xs: &[f64]) -> Option<Mean> {
        let s = summarize95(xs).ok()?;
        Some(Mean {
            mean: s.mean,
            half_width: if s.n > 1 { s.half_width() } else { 0.0 },
            n: s.n,
        })
    }
}

/// A change and its test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Change {
    /// The estimate: condition - reference (a difference of means, or the
    /// mean paired difference).
    pub delta: f64,
    /// Two-sided p (None: no variance or too few samples).
    pub p: Option<f64>,
    pub paired: bool,
}

impl Change {
    /// `b - a` over per-episode values: paired episode by episode (where
    /// both have a value), or all of each by Welch.
    fn between(a: Vec<Option<f64>>, b: Vec<Option<f64>>, paired: bool) -> Option<Change> {
        let (a, b): (Vec<f64>, Vec<f64>) = if paired {
            a.iter()
                .zip(&b)
                .filter_map(|(x, y)| Some(((*x)?, (*y)?)))
                .unzip()
        } else {
            (
                a.into_iter().flatten().collect(),
                b.into_iter().flatten().collect(),
            )
        };
        Change::of(&a, &b, paired)
    }

    /// `b - a` tested paired (`a[i]` with `b[i]`) or by Welch.
    fn of(a: &[f64], b: &[f64], paired: bool) -> Option<Change> {
        if a.is_empty() || b.is_empty() {
            return None;
        }
        let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
        let test = if paired {
            paired_t_test(b, a)
        } else {
            welch_t_test(b, a)
        };
        Some(Change {
            delta: mean(b) - mean(a),
            p: test.ok().map(|t| t.p).filter(|p| p.is_finite()),
            paired,
        })
    }
}

/// One method under one condition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub method: String,
    /// Training seeds pooled (0 for a planner).
    pub seeds: usize,
    pub episodes: usize,
    pub aborted: usize,
    pub means: BTreeMap<Metric, Mean>,
    /// Steps over the episodes that reached the goal.
    pub steps: Option<Mean>,
    /// The change from the reference condition (absent in the reference).
    pub changes: BTreeMap<Metric, Change>,
    pub steps_change: Option<Change>,
}

/// The focus method against another under one condition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Versus {
    pub other: String,
    /// The change of the per-episode gap focus - other from the reference.
    pub gap_change: BTreeMap<Metric, Change>,
}

/// One condition of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionRows {
    pub condition: String,
    pub description: String,
    pub map: String,
    /// Whether its episodes are the reference's (the changes are paired).
    pub paired: bool,
    pub cells: Vec<Cell>,
    pub versus: Vec<Versus>,
}

/// The whole table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransferTable {
    pub reference: String,
    pub focus: Option<String>,
    pub conditions: Vec<ConditionRows>,
}

#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    #[error("the suite record lists {record} conditions but {given} evaluations were given")]
    Count { record: usize, given: usize },
    #[error("condition {condition} has no method {method}; it has: {known}")]
    NoMethod {
        condition: String,
        method: String,
        known: String,
    },
    #[error(
        "method {method} under condition {condition}: its seeds ran different episodes ({detail})"
    )]
    Unaligned {
        condition: String,
        method: String,
        detail: String,
    },
}

/// An episode as two evaluations can share it: (index, seed, name).
type EpisodeKey = (usize, u64, String);

/// A method's runs (one per seed) of one evaluation.
struct Runs<'a> {
    seeds: usize,
    runs: BTreeMap<String, Vec<&'a EpisodeMetrics>>,
}

fn group(ev: &Evaluated) -> BTreeMap<String, Runs<'_>> {
    let mut out: BTreeMap<String, Runs<'_>> = BTreeMap::new();
    for e in &ev.episodes {
        let recorded = ev.methods.iter().find(|m| m.name == e.method);
        let (method, seed) = method_and_seed(&e.method, recorded);
        let r = out.entry(method).or_insert_with(|| Runs {
            seeds: 0,
            runs: BTreeMap::new(),
        });
        if !r.runs.contains_key(&e.method) && seed.is_some() {
            r.seeds += 1;
        }
        r.runs.entry(e.method.clone()).or_default().push(e);
    }
    for r in out.values_mut() {
        for eps in r.runs.values_mut() {
            eps.sort_by_key(|e| e.episode);
        }
    }
    out
}

impl Runs<'_> {
    /// Episode keys in order; every seed's must agree.
    fn keys(&self, condition: &str, method: &str) -> Result<Vec<EpisodeKey>, TransferError> {
        let mut keys: Option<Vec<EpisodeKey>> = None;
        for (name, eps) in &self.runs {
            let k: Vec<_> = eps
                .iter()
                .map(|e| (e.episode, e.seed, e.name.clone()))
                .collect();
            match &keys {
                None => keys = Some(k),
                Some(first) if *first != k => {
                    return Err(TransferError::Unaligned {
                        condition: condition.into(),
                        method: method.into(),
                        detail: format!("{name} differs from the first seed"),
                    });
                }
                _ => {}
            }
        }
        Ok(keys.unwrap_or_default())
    }

    /// Per episode, the metric averaged over the seeds (episodes where a
    /// seed lacks it are skipped).
    fn per_episode(&self, m: Metric) -> Vec<Option<f64>> {
        let n = self.runs.values().map(|r| r.len()).min().unwrap_or(0);
        (0..n)
            .map(|i| {
                let vals: Option<Vec<f64>> = self.runs.values().map(|r| m.of(r[i])).collect();
                vals.map(|v| v.iter().sum::<f64>() / v.len() as f64)
            })
            .collect()
    }
}

/// The table of `evaluations` (one per condition of `record`, in its order,
/// the reference first), with `focus` against every other method.
pub fn transfer_table(
    record: &SuiteRecord,
    evaluations: &[Evaluated],
    focus: Option<&str>,
) -> Result<TransferTable, TransferError> {
    if record.conditions.len() != evaluations.len() {
        return Err(TransferError::Count {
            record: record.conditions.len(),
            given: evaluations.len(),
        });
    }
    let groups: Vec<_> = evaluations.iter().map(group).collect();
    // Every method's episode keys, per condition (its seeds checked to agree).
    let mut keys: Vec<BTreeMap<&str, Vec<EpisodeKey>>> = Vec::new();
    for (info, g) in record.conditions.iter().zip(&groups) {
        let mut k = BTreeMap::new();
        for (method, runs) in g {
            k.insert(method.as_str(), runs.keys(&info.name, method)?);
        }
        keys.push(k);
    }
    let reference = &groups[0];
    let ref_info = &record.conditions[0];
    let mut conditions = Vec::new();
    for (ci, (info, g)) in record.conditions.iter().zip(&groups).enumerate() {
        let is_reference = ci == 0;
        let mut paired_all = !is_reference;
        let mut cells = Vec::new();
        let mut paired_of = BTreeMap::new();
        for (method, runs) in g {
            let paired = !is_reference
                && info.map == ref_info.map
                && keys[0].get(method.as_str()) == keys[ci].get(method.as_str());
            paired_all &= paired;
            paired_of.insert(method.clone(), paired);
            let mut means = BTreeMap::new();
            let mut changes = BTreeMap::new();
            for m in Metric::ALL {
                let values: Vec<f64> = runs.per_episode(m).into_iter().flatten().collect();
                if let Some(mean) = Mean::of(&values) {
                    means.insert(m, mean);
                }
                if is_reference {
                    continue;
                }
                // Episode by episode, each averaged over the seeds.
                if let Some(c) = reference
                    .get(method)
                    .and_then(|r| Change::between(r.per_episode(m), runs.per_episode(m), paired))
                {
                    changes.insert(m, c);
                }
            }
            let steps_of = |r: &Runs<'_>| -> Vec<f64> {
                r.runs
                    .values()
                    .flatten()
                    .filter(|e| e.outcome == Outcome::ReachedGoal)
                    .map(|e| e.steps as f64)
                    .collect()
            };
            let steps = steps_of(runs);
            let steps_change = if is_reference {
                None
            } else {
                reference
                    .get(method)
                    .and_then(|r| Change::of(&steps_of(r), &steps, false))
            };
            cells.push(Cell {
                method: method.clone(),
                seeds: runs.seeds,
                episodes: runs.runs.values().map(|r| r.len()).sum(),
                aborted: runs
                    .runs
                    .values()
                    .flatten()
                    .filter(|e| e.outcome.is_aborted())
                    .count(),
                means,
                steps: Mean::of(&steps),
                changes,
                steps_change,
            });
        }
        let mut versus = Vec::new();
        if let Some(f) = focus
            && !is_reference
        {
            let known = || g.keys().cloned().collect::<Vec<_>>().join(", ");
            let (Some(fc), Some(fr)) = (g.get(f), reference.get(f)) else {
                return Err(TransferError::NoMethod {
                    condition: info.name.clone(),
                    method: f.into(),
                    known: known(),
                });
            };
            for (other, oc) in g {
                if other == f {
                    continue;
                }
                let Some(or) = reference.get(other) else {
                    continue;
                };
                // The gaps pair the two methods episode by episode.
                for (k, info) in [(&keys[ci], info), (&keys[0], ref_info)] {
                    if k.get(f) != k.get(other.as_str()) {
                        return Err(TransferError::Unaligned {
                            condition: info.name.clone(),
                            method: f.into(),
                            detail: format!("{other} ran other episodes"),
                        });
                    }
                }
                let paired = paired_of[f] && paired_of[other];
                let mut gap_change = BTreeMap::new();
                for m in Metric::ALL {
                    let gaps = |a: &Runs<'_>, b: &Runs<'_>| -> Vec<Option<f64>> {
                        a.per_episode(m)
                            .into_iter()
                            .zip(b.per_episode(m))
                            .map(|(x, y)| Some(x? - y?))
                            .collect()
                    };
                    if let Some(c) = Change::between(gaps(fr, or), gaps(fc, oc), paired) {
                        gap_change.insert(m, c);
                    }
                }
                versus.push(Versus {
                    other: other.clone(),
                    gap_change,
                });
            }
        }
        conditions.push(ConditionRows {
            condition: info.name.clone(),
            description: info.description.clone(),
            map: info.map.clone(),
            paired: paired_all,
            cells,
            versus,
        });
    }
    Ok(TransferTable {
        reference: record.reference.clone(),
        focus: focus.map(str::to_string),
        conditions,
    })
}

fn fmt_p(p: Option<f64>) -> String {
    p.map_or("–".into(), crate::seeds::fmt_p)
}

fn fmt_mean(m: Option<&Mean>, prec: usize) -> String {
    m.map_or("–".into(), |m| {
        format!("{:.prec$} ± {:.prec$}", m.mean, m.half_width)
    })
}

fn fmt_change(c: Option<&Change>, prec: usize) -> String {
    c.map_or(String::new(), |c| {
        format!(" ({:+.prec$}, p {})", c.delta, fmt_p(c.p))
    })
}

/// The table as Markdown: per condition, every method's metrics with the
/// change from the reference and its p; then the focus against the others.
pub fn format_transfer(t: &TransferTable) -> String {
    let mut s = String::new();
    for c in &t.conditions {
        let test = if c.condition == t.reference {
            "the reference".to_string()
        } else if c.paired {
            format!(
                "changes from {}: paired t-tests over the same episodes",
                t.reference
            )
        } else {
            format!(
                "changes from {}: Welch's t-tests (other episodes; steps always Welch's)",
                t.reference
            )
        };
        s += &format!(
            "\n### {} — {} (map {}; {})\n\n",
            c.condition, c.description, c.map, test
        );
        s += "| method | seeds | episodes | aborted | reached % | steps | proximity % | at-fault /100 ep | with people /100 ep | RMSE |\n";
        s += "|---|---|---|---|---|---|---|---|---|---|\n";
        for cell in &c.cells {
            let col = |m: Metric, prec: usize| {
                format!(
                    "{}{}",
                    fmt_mean(cell.means.get(&m), prec),
                    fmt_change(cell.changes.get(&m), prec)
                )
            };
            s += &format!(
                "| {} | {} | {} | {} | {} | {}{} | {} | {} | {} | {} |\n",
                cell.method,
                cell.seeds,
                cell.episodes,
                cell.aborted,
                col(Metric::Reached, 1),
                fmt_mean(cell.steps.as_ref(), 1),
                fmt_change(cell.steps_change.as_ref(), 1),
                col(Metric::Proximity, 2),
                col(Metric::AtFault, 1),
                col(Metric::AtFaultPeople, 1),
                col(Metric::Rmse, 3),
            );
        }
        if let (Some(f), false) = (&t.focus, c.versus.is_empty()) {
            s += &format!(
                "\nDoes {f} degrade less? The change of the per-episode gap {f} − X from {} \
                 (reached: > 0 is better for {f}; the others: < 0):\n\n",
                t.reference
            );
            s +=
                "| X | reached % | proximity % | at-fault /100 ep | with people /100 ep | RMSE |\n";
            s += "|---|---|---|---|---|---|\n";
            for v in &c.versus {
                let col = |m: Metric, prec: usize| {
                    v.gap_change.get(&m).map_or("–".into(), |c| {
                        format!("{:+.prec$} (p {})", c.delta, fmt_p(c.p))
                    })
                };
                s += &format!(
                    "| {} | {} | {} | {} | {} | {} |\n",
                    v.other,
                    col(Metric::Reached, 1),
                    col(Metric::Proximity, 2),
                    col(Metric::AtFault, 1),
                    col(Metric::AtFaultPeople, 1),
                    col(Metric::Rmse, 3),
                );
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::suite::ConditionInfo;

    fn ep(method: &str, i: usize, reached: bool, prox: f64, at_fault: usize) -> EpisodeMetrics {
        EpisodeMetrics {
            method: method.into(),
            episode: i,
            seed: 100 + i as u64,
            name: format!("random_{i}"),
            outcome: if reached {
                Outcome::ReachedGoal
            } else {
                Outcome::AbortedNoControl
            },
            steps: 50 + i,
            proximity_pct: prox,
            stuck_steps: 0,
            stuck_pct: 0.0,
            proximity_clearance_pct: None,
            stuck_clearance_pct: None,
            rmse: 0.1,
            collisions: 0,
            replans: 0,
            episode_return: 0.0,
            path_length: 10.0,
            contacts_walker: Some(0),
            contacts_wheelchair: Some(0),
            contacts_static: Some(at_fault),
            at_fault_contacts: Some(at_fault),
            at_fault_people: Some(0),
            shield_commands: None,
            shield_shielded: None,
            shield_brakes: None,
            shield_steps: None,
        }
    }

    fn record(maps: [&str; 2]) -> SuiteRecord {
        SuiteRecord {
            suite: "s.toml".into(),
            reference: "in".into(),
            conditions: vec![
                ConditionInfo {
                    name: "in".into(),
                    description: "as trained".into(),
                    map: maps[0].into(),
                    world: vec![],
                },
                ConditionInfo {
                    name: "noisy".into(),
                    description: "noise".into(),
                    map: maps[1].into(),
                    world: vec!["n.toml".into()],
                },
            ],
        }
    }

    /// Episode i's proximity for a method: `base + slope * i`, with a
    /// shift under the condition.
    fn evaluation(shift_a: f64, shift_b: f64) -> Evaluated {
        let mut eps = Vec::new();
        for i in 0..30 {
            let wobble = (i % 5) as f64;
            eps.push(ep("dwa", i, true, 5.0 + wobble, 0));
            for seed in 1..=2 {
                eps.push(ep(
                    &format!("rl_oe_seed{seed}"),
                    i,
                    i % 4 != 0,
                    6.0 + wobble + shift_a + seed as f64 * 0.1,
                    (i % 3 == 0) as usize,
                ));
            }
            eps.push(ep("rl_seed1", i, i % 3 != 0, 7.0 + wobble + shift_b, 0));
        }
        Evaluated::episodes(eps)
    }

    #[test]
    fn changes_are_paired_over_the_same_episodes_and_seeds_pool() {
        let evs = [evaluation(0.0, 0.0), evaluation(1.0, 4.0)];
        let t = transfer_table(&record(["hospital", "hospital"]), &evs, Some("rl_oe")).unwrap();
        let noisy = &t.conditions[1];
        assert!(noisy.paired);
        let rl_oe = noisy.cells.iter().find(|c| c.method == "rl_oe").unwrap();
        assert_eq!((rl_oe.seeds, rl_oe.episodes), (2, 60));
        let prox = rl_oe.changes[&Metric::Proximity];
        // Every episode moved by exactly 1: the paired change is 1 with no
        // variance (p 0), where Welch's would see the wobble.
        assert!((prox.delta - 1.0).abs() < 1e-12 && prox.paired);
        assert_eq!(prox.p, Some(0.0));
        // reached: 22 of 30 per seed.
        let reached = rl_oe.means[&Metric::Reached];
        assert!((reached.mean - 100.0 * 22.0 / 30.0).abs() < 1e-9);
        let dwa = noisy.cells.iter().find(|c| c.method == "dwa").unwrap();
        assert_eq!(dwa.seeds, 0);
        // rl_oe's proximity rose by 1, rl's by 4: the gap rl_oe - rl fell
        // by 3, exactly, episode by episode.
        let v = noisy.versus.iter().find(|v| v.other == "rl").unwrap();
        let g = v.gap_change[&Metric::Proximity];
        assert!((g.delta + 3.0).abs() < 1e-12 && g.paired, "{g:?}");
        let text = format_transfer(&t);
        assert!(text.contains("paired t-tests"), "{text}");
        assert!(text.contains("| rl_oe | 2 | 60 |"), "{text}");
    }

    #[test]
    fn another_map_is_compared_by_welch_and_a_missing_focus_is_named() {
        let evs = [evaluation(0.0, 0.0), evaluation(1.0, 4.0)];
        let t = transfer_table(&record(["hospital", "clinic"]), &evs, Some("rl_oe")).unwrap();
        let noisy = &t.conditions[1];
        assert!(!noisy.paired);
        let rl_oe = noisy.cells.iter().find(|c| c.method == "rl_oe").unwrap();
        let prox = rl_oe.changes[&Metric::Proximity];
        assert!(!prox.paired && (prox.delta - 1.0).abs() < 1e-9);
        assert!(prox.p.unwrap() > 0.0 && prox.p.unwrap() < 0.05, "{prox:?}");
        let e = transfer_table(&record(["hospital", "clinic"]), &evs, Some("ppo")).unwrap_err();
        assert!(
            e.to_string().contains("ppo") && e.to_string().contains("rl_oe"),
            "{e}"
        );
        let e = transfer_table(&record(["hospital", "clinic"]), &evs[..1], None).unwrap_err();
        assert!(matches!(e, TransferError::Count { .. }), "{e}");
    }
}
