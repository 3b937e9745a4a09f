//! Table I over several training seeds: every seed of a method evaluated on
//! the same paired episodes as the baseline, pooled into one row.
//!
//! A method evaluated as `NAME_seedK` (`eval --policy rl_oe_seed1=...`) is
//! seed K of the method NAME. A method without the suffix is one seed of
//! itself: the seed its model's run recorded (the evaluation's manifest keeps
//! it, [`artifacts::training_seed_of`]), or unknown; a planner has none. Per
//! method and metric:
//!
//! - the mean over seeds of each seed's mean, with the 95% t CI over the
//!   pooled episodes of every seed, and the spread (min, max) of the seeds'
//!   means;
//! - Welch's t-test of each seed against the baseline (the per-seed p);
//! - a paired t-test pooled over seeds: episode i of seed K against episode i
//!   of the baseline, every seed's pairs in one sample (for steps, the pairs
//!   where both reached the goal);
//! - stuck % (pooled over steps, as the paper), aborts and goals reached per
//!   seed, and the similarity RMSE like the means.
//!
//! [`PAPER_DWA`] and [`PAPER_TEB`] are the paper's Table I, printed beside.

use crate::eval::{ContactSummary, EpisodeMetrics, ShieldSummary};
use artifacts::EvalMethod;
use protocol::Outcome;
use serde::{Deserialize, Serialize};
use stats::{Summary, paired_t_test, summarize95, welch_t_test};
use std::collections::BTreeMap;

/// One evaluation directory as the table reads it: its episodes, and how
/// each method was driven (its manifest's methods; empty when not known).
#[derive(Debug, Clone, Default)]
pub struct Evaluated {
    pub episodes: Vec<EpisodeMetrics>,
    pub methods: Vec<EvalMethod>,
}

impl Evaluated {
    /// Episodes whose manifest is not known: seeds come from names only.
    pub fn episodes(episodes: Vec<EpisodeMetrics>) -> Evaluated {
        Evaluated {
            episodes,
            methods: Vec::new(),
        }
    }
}

/// The method and training seed an evaluated name stands for, given how the
/// evaluation drove it (`recorded`): `rl_oe_seed2` is seed 2 of `rl_oe`; a
/// name without `_seedK` is its own method, with the seed its run recorded
/// or none (unknown, or a planner).
pub fn method_and_seed(name: &str, recorded: Option<&EvalMethod>) -> (String, Option<u32>) {
    if let Some((method, seed)) = name.rsplit_once("_seed")
        && !method.is_empty()
        && let Ok(k) = seed.parse::<u32>()
    {
        return (method.to_string(), Some(k));
    }
    let seed = recorded
        .filter(|m| m.driver != "planner")
        .and_then(|m| m.seed)
        .and_then(|s| u32::try_from(s).ok());
    (name.to_string(), seed)
}

/// Whether a method is a planner (it has no training seed): as its
/// evaluation recorded it, or by its name when nothing was recorded.
fn is_planner(name: &str, recorded: Option<&EvalMethod>) -> bool {
    match recorded {
        Some(m) => m.driver == "planner",
        None => [planners::PlannerKind::Dwa, planners::PlannerKind::Teb]
            .iter()
            .any(|k| k.name() == name),
    }
}

/// A seed as the table prints it.
fn seed_name(seed: Option<u32>) -> String {
    seed.map_or_else(|| "unknown".into(), |k| k.to_string())
}

/// One metric of one method over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OverSeeds {
    /// Mean over seeds of each seed's mean.
    pub mean: f64,
    /// The 95% CI over the pooled episodes of every seed.
    pub pooled: Summary,
    /// Each seed's mean, in seed order, and their min and max.
    pub seed_means: Vec<f64>,
    pub spread: (f64, f64),
}

/// A metric against the baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Versus {
    /// (mean over seeds - baseline mean) / baseline mean, in %.
    pub delta_pct: f64,
    /// Welch's p of each seed against the baseline, in seed order.
    pub welch_p: Vec<f64>,
    /// The paired t-test pooled over seeds, and its number of pairs.
    pub paired_p: f64,
    pub pairs: usize,
}

/// One row of the multi-seed Table I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedRow {
    pub method: String,
    /// The training seeds, in order (None: not known); empty for a planner.
    pub seeds: Vec<Option<u32>>,
    pub episodes_per_seed: usize,
    pub steps: Option<OverSeeds>,
    pub steps_vs: Option<Versus>,
    pub proximity_pct: Option<OverSeeds>,
    pub proximity_vs: Option<Versus>,
    /// Stuck steps as a % of all steps, per seed, and their mean.
    pub stuck_pct: Vec<f64>,
    pub stuck_pct_mean: f64,
    pub aborted: Vec<usize>,
    pub reached: Vec<usize>,
    pub collisions: Vec<usize>,
    pub rmse: Option<OverSeeds>,
    /// Per seed: contacts by kind and fault and per km (None for an
    /// evaluation recorded before contacts were told apart), and what the
    /// safety layer did (None: it was off).
    #[serde(default)]
    pub contacts: Vec<Option<ContactSummary>>,
    #[serde(default)]
    pub shield: Vec<Option<ShieldSummary>>,
}

/// Why a table cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum SeedTableError {
    #[error("the baseline {0:?} is not among the evaluated methods")]
    NoBaseline(String),
    #[error(
        "{method} seed {seed} was evaluated on {got} episodes, the baseline on {want}: the seeds must share the baseline's paired episodes"
    )]
    Unpaired {
        method: String,
        seed: String,
        got: usize,
        want: usize,
    },
    #[error("{method} seed {seed} appears twice")]
    DuplicateSeed { method: String, seed: String },
    #[error(
        "the baseline's episode {episode} differs between evaluations ({a} vs {b}): they were not the same paired episodes"
    )]
    BaselineDiffers {
        episode: usize,
        a: String,
        b: String,
    },
}

fn over_seeds(per_seed: &[Vec<f64>]) -> Option<OverSeeds> {
    let means: Vec<f64> = per_seed
        .iter()
        .filter_map(|v| summarize95(v).ok().map(|s| s.mean))
        .collect();
    if means.len() != per_seed.len() || means.is_empty() {
        return None;
    }
    let pooled: Vec<f64> = per_seed.iter().flatten().copied().collect();
    Some(OverSeeds {
        mean: means.iter().sum::<f64>() / means.len() as f64,
        pooled: summarize95(&pooled).ok()?,
        spread: (
            means.iter().copied().fold(f64::INFINITY, f64::min),
            means.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        ),
        seed_means: means,
    })
}

/// The metric of each of a seed's episodes that counts (None: not counted,
/// as steps of an episode that did not reach the goal).
type Metric = fn(&EpisodeMetrics) -> Option<f64>;

fn steps_of(e: &EpisodeMetrics) -> Option<f64> {
    (e.outcome == Outcome::ReachedGoal).then_some(e.steps as f64)
}

fn proximity_of(e: &EpisodeMetrics) -> Option<f64> {
    Some(e.proximity_pct)
}

/// `ours` against the baseline's episodes: `ours.mean` (the mean over seeds)
/// for the delta, each seed's sample for Welch, the episode pairs for the
/// pooled paired test.
fn versus(
    seeds: &[&[EpisodeMetrics]],
    ours: &OverSeeds,
    base: &[EpisodeMetrics],
    metric: Metric,
) -> Option<Versus> {
    let base_v: Vec<f64> = base.iter().filter_map(metric).collect();
    let base_mean = summarize95(&base_v).ok()?.mean;
    let mut welch_p = Vec::new();
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for run in seeds {
        let v: Vec<f64> = run.iter().filter_map(metric).collect();
        welch_p.push(welch_t_test(&v, &base_v).ok()?.p);
        for (x, y) in run.iter().zip(base) {
            if let (Some(x), Some(y)) = (metric(x), metric(y)) {
                a.push(x);
                b.push(y);
            }
        }
    }
    Some(Versus {
        delta_pct: stats::delta_percent(ours.mean, base_mean),
        welch_p,
        paired_p: paired_t_test(&a, &b).ok()?.p,
        pairs: a.len(),
    })
}

/// Stuck steps as a % of all steps of one seed's episodes.
fn stuck_pct(run: &[EpisodeMetrics]) -> f64 {
    let total: usize = run.iter().map(|e| e.steps).sum();
    let stuck: usize = run.iter().map(|e| e.stuck_steps).sum();
    100.0 * stuck as f64 / total.max(1) as f64
}

/// The rows of every method (the baseline first), from the episodes of one
/// or more evaluations of the same paired episodes. Episodes are matched to
/// the baseline's by their index.
pub fn seed_table(
    evaluations: &[Evaluated],
    baseline: &str,
) -> Result<Vec<SeedRow>, SeedTableError> {
    // method -> seed -> episodes (by index), and the baseline's episodes.
    let mut methods: BTreeMap<String, BTreeMap<Option<u32>, Vec<EpisodeMetrics>>> = BTreeMap::new();
    let mut planner: BTreeMap<String, bool> = BTreeMap::new();
    let mut base: Option<Vec<EpisodeMetrics>> = None;
    let mut base_is_planner = true;
    for eval in evaluations {
        let recorded = |name: &str| eval.methods.iter().find(|m| m.name == name);
        let mut by_name: BTreeMap<&str, Vec<EpisodeMetrics>> = BTreeMap::new();
        for e in &eval.episodes {
            by_name.entry(&e.method).or_default().push(e.clone());
        }
        for (name, mut eps) in by_name {
            eps.sort_by_key(|e| e.episode);
            if name == baseline {
                base_is_planner &= is_planner(name, recorded(name));
                match &base {
                    None => base = Some(eps),
                    Some(b) => same_baseline(b, &eps)?,
                }
                continue;
            }
            let (method, seed) = method_and_seed(name, recorded(name));
            *planner.entry(method.clone()).or_insert(true) &= is_planner(name, recorded(name));
            let seeds = methods.entry(method.clone()).or_default();
            if seeds.insert(seed, eps).is_some() {
                return Err(SeedTableError::DuplicateSeed {
                    method,
                    seed: seed_name(seed),
                });
            }
        }
    }
    let base = base.ok_or_else(|| SeedTableError::NoBaseline(baseline.to_string()))?;
    let mut rows = vec![row(
        baseline,
        base_is_planner,
        &[(None, &base[..])],
        base.len(),
        None,
    )];
    for (method, seeds) in &methods {
        for (seed, eps) in seeds {
            if eps.len() != base.len() {
                return Err(SeedTableError::Unpaired {
                    method: method.clone(),
                    seed: seed_name(*seed),
                    got: eps.len(),
                    want: base.len(),
                });
            }
        }
        let runs: Vec<(Option<u32>, &[EpisodeMetrics])> =
            seeds.iter().map(|(s, e)| (*s, e.as_slice())).collect();
        rows.push(row(method, planner[method], &runs, base.len(), Some(&base)));
    }
    Ok(rows)
}

/// Two evaluations' baseline episodes must be the same episodes: same
/// scenario names and outcomes, step for step.
fn same_baseline(a: &[EpisodeMetrics], b: &[EpisodeMetrics]) -> Result<(), SeedTableError> {
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        if x.name != y.name || x.steps != y.steps || x.outcome != y.outcome {
            return Err(SeedTableError::BaselineDiffers {
                episode: i,
                a: format!("{} {:?} {} steps", x.name, x.outcome, x.steps),
                b: format!("{} {:?} {} steps", y.name, y.outcome, y.steps),
            });
        }
    }
    if a.len() != b.len() {
        return Err(SeedTableError::BaselineDiffers {
            episode: a.len().min(b.len()),
            a: format!("{} episodes", a.len()),
            b: format!("{} episodes", b.len()),
        });
    }
    Ok(())
}

/// One method's row; `against`: the baseline's episodes (None for the
/// baseline's own row).
fn row(
    method: &str,
    planner: bool,
    runs: &[(Option<u32>, &[EpisodeMetrics])],
    episodes_per_seed: usize,
    against: Option<&[EpisodeMetrics]>,
) -> SeedRow {
    let per = |m: Metric| -> Vec<Vec<f64>> {
        runs.iter()
            .map(|(_, r)| r.iter().filter_map(m).collect())
            .collect()
    };
    let eps: Vec<&[EpisodeMetrics]> = runs.iter().map(|(_, r)| *r).collect();
    let steps = over_seeds(&per(steps_of));
    let proximity = over_seeds(&per(proximity_of));
    let stuck: Vec<f64> = eps.iter().map(|r| stuck_pct(r)).collect();
    let count = |f: &dyn Fn(&EpisodeMetrics) -> bool| -> Vec<usize> {
        eps.iter()
            .map(|r| r.iter().filter(|e| f(e)).count())
            .collect()
    };
    SeedRow {
        method: method.to_string(),
        seeds: if planner {
            Vec::new()
        } else {
            runs.iter().map(|(s, _)| *s).collect()
        },
        episodes_per_seed,
        steps_vs: against
            .zip(steps.as_ref())
            .and_then(|(b, o)| versus(&eps, o, b, steps_of)),
        proximity_vs: against
            .zip(proximity.as_ref())
            .and_then(|(b, o)| versus(&eps, o, b, proximity_of)),
        steps,
        proximity_pct: proximity,
        stuck_pct_mean: stuck.iter().sum::<f64>() / stuck.len().max(1) as f64,
        stuck_pct: stuck,
        aborted: count(&|e| e.outcome.is_aborted()),
        reached: count(&|e| e.outcome == Outcome::ReachedGoal),
        collisions: eps
            .iter()
            .map(|r| r.iter().map(|e| e.collisions).sum())
            .collect(),
        rmse: over_seeds(&per(|e| Some(e.rmse))),
        contacts: eps.iter().map(|r| ContactSummary::of(r)).collect(),
        shield: eps.iter().map(|r| ShieldSummary::of(r.iter())).collect(),
    }
}

/// The episodes of each evaluation directory (`eval --out DIR`).
pub fn read_evaluations(
    dirs: &[std::path::PathBuf],
) -> Result<Vec<Evaluated>, artifacts::FileError> {
    dirs.iter()
        .map(|d| {
            let dir = artifacts::eval_dir::EvalDir::new(d);
            Ok(Evaluated {
                episodes: artifacts::read_jsonl(&dir.episodes())?,
                methods: dir.read_manifest()?.1.methods,
            })
        })
        .collect()
}

/// The paper's Table I rows of a planner.
pub fn paper_rows(planner: planners::PlannerKind) -> &'static [PaperRow] {
    match planner {
        planners::PlannerKind::Dwa => &PAPER_DWA,
        planners::PlannerKind::Teb => &PAPER_TEB,
    }
}

/// A row of the paper's Table I: steps and proximity (mean and 95% CI),
/// stuck %, aborted episodes, similarity RMSE (mean).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperRow {
    pub method: &'static str,
    pub steps: (f64, f64, f64),
    pub proximity_pct: (f64, f64, f64),
    pub stuck_pct: f64,
    pub aborted: u32,
    pub rmse: f64,
}

const fn paper(
    method: &'static str,
    steps: (f64, f64, f64),
    proximity_pct: (f64, f64, f64),
    stuck_pct: f64,
    aborted: u32,
    rmse: f64,
) -> PaperRow {
    PaperRow {
        method,
        steps,
        proximity_pct,
        stuck_pct,
        aborted,
        rmse,
    }
}

/// The paper's Table I, DWA (top).
pub const PAPER_DWA: [PaperRow; 5] = [
    paper(
        "DWA",
        (110.19, 101.0, 119.0),
        (41.66, 37.0, 45.0),
        0.47,
        13,
        0.00,
    ),
    paper(
        "RL",
        (123.68, 109.0, 138.0),
        (28.01, 25.0, 31.0),
        3.19,
        13,
        0.93,
    ),
    paper(
        "RL+OE",
        (101.98, 95.0, 109.0),
        (32.26, 30.0, 35.0),
        1.16,
        1,
        0.26,
    ),
    paper(
        "Residual",
        (124.96, 112.0, 137.0),
        (32.15, 29.0, 35.0),
        3.48,
        4,
        0.54,
    ),
    paper(
        "APPLR",
        (140.09, 106.0, 173.0),
        (24.41, 19.0, 29.0),
        1.59,
        6,
        0.00,
    ),
];

/// The paper's Table I, TEB (bottom).
pub const PAPER_TEB: [PaperRow; 5] = [
    paper(
        "TEB",
        (360.95, 314.0, 408.0),
        (22.89, 20.0, 26.0),
        1.82,
        9,
        0.00,
    ),
    paper(
        "RL",
        (131.05, 116.0, 146.0),
        (29.85, 25.0, 34.0),
        2.36,
        7,
        1.10,
    ),
    paper(
        "RL+OE",
        (206.00, 181.0, 230.0),
        (18.90, 17.0, 21.0),
        1.30,
        4,
        0.52,
    ),
    paper(
        "Residual",
        (220.40, 177.0, 263.0),
        (31.55, 27.0, 37.0),
        3.27,
        3,
        0.55,
    ),
    paper(
        "APPLR",
        (260.91, 207.0, 315.0),
        (23.11, 20.0, 26.0),
        1.84,
        7,
        0.00,
    ),
];

/// A p-value as the tables print it.
pub(crate) fn fmt_p(p: f64) -> String {
    if p < 0.001 {
        "<0.001".into()
    } else {
        format!("{p:.3}")
    }
}

fn fmt_over(o: &Option<OverSeeds>) -> String {
    match o {
        Some(o) => format!(
            "{:.2} ({:.2}, {:.2}) [{:.1}..{:.1}]",
            o.mean, o.pooled.ci_low, o.pooled.ci_high, o.spread.0, o.spread.1
        ),
        None => "—".into(),
    }
}

fn fmt_vs(v: &Option<Versus>) -> String {
    match v {
        Some(v) => format!(
            "{:+.0}% paired p={} (seeds p={})",
            v.delta_pct,
            fmt_p(v.paired_p),
            v.welch_p
                .iter()
                .map(|p| fmt_p(*p))
                .collect::<Vec<_>>()
                .join("/")
        ),
        None => "—".into(),
    }
}

fn join<T: std::fmt::Display>(v: &[T]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join("/")
}

/// The rows as text: mean over seeds (pooled 95% CI) [seed min..max], the
/// delta and p-values against the baseline, per-seed counts; then the
/// paper's rows.
pub fn format_seed_table(rows: &[SeedRow], paper: Option<&[PaperRow]>) -> String {
    let mut out = String::new();
    for r in rows {
        out.push_str(&format!(
            "{} ({}, {} episodes each)\n  steps      {}  {}\n  proximity% {}  {}\n  stuck% {:.2} ({})  aborted {}  reached {}  collisions {}\n  rmse       {}\n",
            r.method,
            match r.seeds.as_slice() {
                [] => "planner".to_string(),
                [one] => format!("seed {}", seed_name(*one)),
                many => format!(
                    "seeds {}",
                    many.iter()
                        .map(|s| seed_name(*s))
                        .collect::<Vec<_>>()
                        .join("/")
                ),
            },
            r.episodes_per_seed,
            fmt_over(&r.steps),
            fmt_vs(&r.steps_vs),
            fmt_over(&r.proximity_pct),
            fmt_vs(&r.proximity_vs),
            r.stuck_pct_mean,
            r.stuck_pct.iter().map(|s| format!("{s:.2}")).collect::<Vec<_>>().join("/"),
            join(&r.aborted),
            join(&r.reached),
            join(&r.collisions),
            fmt_over(&r.rmse),
        ));
        if r.contacts.iter().all(Option::is_some) && !r.contacts.is_empty() {
            let c: Vec<&ContactSummary> = r.contacts.iter().flatten().collect();
            let km: f64 = c.iter().map(|c| c.km).sum();
            let fault: usize = c.iter().map(|c| c.counts.at_fault).sum();
            out.push_str(&format!(
                "  contacts   with people {}  at fault {} (with people {})  per km {}  at fault per km {} (pooled over seeds: {})\n",
                join(&c.iter().map(|c| c.people).collect::<Vec<_>>()),
                join(&c.iter().map(|c| c.counts.at_fault).collect::<Vec<_>>()),
                join(&c.iter().map(|c| c.counts.at_fault_people).collect::<Vec<_>>()),
                c.iter()
                    .map(|c| c.per_km.map_or("—".into(), |k| format!("{k:.2}")))
                    .collect::<Vec<_>>()
                    .join("/"),
                c.iter()
                    .map(|c| c.at_fault_per_km.map_or("—".into(), |k| format!("{k:.2}")))
                    .collect::<Vec<_>>()
                    .join("/"),
                if km > 0.0 {
                    format!("{:.2}", fault as f64 / km)
                } else {
                    "—".into()
                },
            ));
        }
        if r.shield.iter().all(Option::is_some) && !r.shield.is_empty() {
            out.push_str(&format!(
                "  safety layer changed % of commands {}\n",
                r.shield
                    .iter()
                    .flatten()
                    .map(|s| format!("{:.2}", s.changed_pct))
                    .collect::<Vec<_>>()
                    .join("/")
            ));
        }
    }
    if let Some(p) = paper {
        out.push_str("The paper's Table I:\n");
        for r in p {
            out.push_str(&format!(
                "  {:<9} steps {:.2} ({:.0}, {:.0})  proximity% {:.2} ({:.0}, {:.0})  stuck% {:.2}  aborted {}  rmse {:.2}\n",
                r.method,
                r.steps.0,
                r.steps.1,
                r.steps.2,
                r.proximity_pct.0,
                r.proximity_pct.1,
                r.proximity_pct.2,
                r.stuck_pct,
                r.aborted,
                r.rmse
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(method: &str, i: usize, steps: usize, reached: bool, prox: f64) -> EpisodeMetrics {
        EpisodeMetrics {
            seed: 1,
            name: format!("ep{i}"),
            outcome: if reached {
                Outcome::ReachedGoal
            } else {
                Outcome::AbortedNoPlan
            },
            proximity_pct: prox,
            stuck_steps: steps / 10,
            stuck_pct: 10.0,
            rmse: 0.1 * i as f64,
            ..EpisodeMetrics::blank(method, i, steps)
        }
    }

    fn onnx(name: &str, seed: Option<u64>) -> EvalMethod {
        EvalMethod {
            name: name.into(),
            driver: "onnx".into(),
            model: Some(format!("{name}.onnx")),
            seed,
        }
    }

    #[test]
    fn names_give_method_and_seed() {
        assert_eq!(
            method_and_seed("rl_oe_seed3", None),
            ("rl_oe".into(), Some(3))
        );
        assert_eq!(method_and_seed("rl_oe", None), ("rl_oe".into(), None));
        assert_eq!(method_and_seed("x_seedy", None), ("x_seedy".into(), None));
        assert_eq!(method_and_seed("_seed2", None), ("_seed2".into(), None));
        // Without the suffix, the seed the model's run recorded.
        let rl = onnx("rl", Some(2));
        assert_eq!(method_and_seed("rl", Some(&rl)), ("rl".into(), Some(2)));
        assert_eq!(
            method_and_seed("rl", Some(&onnx("rl", None))),
            ("rl".into(), None)
        );
    }

    /// A method named without `_seedK` is labelled with the seed its run
    /// recorded, or "unknown"; a planner is labelled a planner, not seed 0.
    #[test]
    fn seeds_come_from_the_runs_and_planners_have_none() {
        let base: Vec<_> = (0..3).map(|i| ep("dwa", i, 100, true, 40.0)).collect();
        let rl: Vec<_> = (0..3).map(|i| ep("rl", i, 90, true, 35.0)).collect();
        let dwa = EvalMethod {
            name: "dwa".into(),
            driver: "planner".into(),
            model: None,
            seed: None,
        };
        let recorded = Evaluated {
            episodes: base.iter().chain(&rl).cloned().collect(),
            methods: vec![dwa, onnx("rl", Some(2))],
        };
        let rows = seed_table(std::slice::from_ref(&recorded), "dwa").unwrap();
        assert!(rows[0].seeds.is_empty());
        assert_eq!(rows[1].seeds, vec![Some(2)]);
        let text = format_seed_table(&rows, None);
        assert!(text.contains("dwa (planner, 3 episodes each)"), "{text}");
        assert!(text.contains("rl (seed 2, 3 episodes each)"), "{text}");
        assert!(!text.contains("seeds 0"), "{text}");
        let unknown = Evaluated::episodes(recorded.episodes.clone());
        let text = format_seed_table(&seed_table(&[unknown], "dwa").unwrap(), None);
        assert!(
            text.contains("rl (seed unknown, 3 episodes each)"),
            "{text}"
        );
        assert!(text.contains("dwa (planner, 3 episodes each)"), "{text}");
    }

    /// Two seeds against a baseline, by hand: means over seeds, pooled
    /// pairs, per-seed Welch p, and the pairs that count for steps.
    #[test]
    fn seeds_pool_against_the_baseline() {
        let base: Vec<_> = (0..4)
            .map(|i| ep("dwa", i, 100 + 10 * i, true, 40.0 + i as f64))
            .collect();
        // seed 1: 10 steps and 5 points fewer everywhere; seed 2: 20 fewer,
        // and episode 3 aborted (its steps do not count, nor its pair).
        let s1: Vec<_> = (0..4)
            .map(|i| ep("m_seed1", i, 90 + 10 * i, true, 35.0 + i as f64))
            .collect();
        let s2: Vec<_> = (0..4)
            .map(|i| ep("m_seed2", i, 80 + 10 * i, i != 3, 30.0 + i as f64))
            .collect();
        let rows = seed_table(
            &[
                Evaluated::episodes(base.iter().chain(&s1).cloned().collect()),
                Evaluated::episodes(s2),
            ],
            "dwa",
        )
        .unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].method, "dwa");
        assert!(rows[0].steps_vs.is_none());
        let m = &rows[1];
        assert_eq!(m.seeds, vec![Some(1), Some(2)]);
        let steps = m.steps.as_ref().unwrap();
        // seed means: 105 and 90 (80, 90, 100) -> 97.5; pooled 7 episodes.
        assert_eq!(steps.seed_means, vec![105.0, 90.0]);
        assert_eq!(steps.mean, 97.5);
        assert_eq!(steps.pooled.n, 7);
        assert_eq!(steps.spread, (90.0, 105.0));
        let vs = m.steps_vs.as_ref().unwrap();
        assert_eq!(vs.pairs, 7);
        assert_eq!(vs.welch_p.len(), 2);
        // Base mean 115: (97.5 - 115) / 115.
        assert!((vs.delta_pct - (97.5 - 115.0) / 115.0 * 100.0).abs() < 1e-9);
        // Differences are -10 (x4) and -20 (x3): not constant, p small.
        let by_hand = paired_t_test(
            &[90.0, 100.0, 110.0, 120.0, 80.0, 90.0, 100.0],
            &[100.0, 110.0, 120.0, 130.0, 100.0, 110.0, 120.0],
        )
        .unwrap()
        .p;
        assert_eq!(vs.paired_p, by_hand);
        let prox = m.proximity_vs.as_ref().unwrap();
        assert_eq!(prox.pairs, 8);
        assert_eq!(m.aborted, vec![0, 1]);
        assert_eq!(m.reached, vec![4, 3]);
        assert_eq!(
            m.proximity_pct.as_ref().unwrap().seed_means,
            vec![36.5, 31.5]
        );
        let text = format_seed_table(&rows, Some(&PAPER_DWA));
        assert!(text.contains("m (seeds 1/2, 4 episodes each)"), "{text}");
        assert!(text.contains("RL+OE"), "{text}");
    }

    #[test]
    fn unpaired_or_inconsistent_evaluations_are_refused() {
        let base: Vec<_> = (0..4).map(|i| ep("dwa", i, 100, true, 40.0)).collect();
        let short: Vec<_> = (0..3).map(|i| ep("m_seed1", i, 90, true, 35.0)).collect();
        let e = seed_table(
            &[Evaluated::episodes(
                base.iter().chain(&short).cloned().collect(),
            )],
            "dwa",
        )
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("evaluated on 3 episodes, the baseline on 4"),
            "{e}"
        );
        let e = seed_table(&[Evaluated::episodes(short)], "dwa").unwrap_err();
        assert!(matches!(e, SeedTableError::NoBaseline(_)), "{e}");
        let mut other = base.clone();
        other[2].steps = 7;
        let e = seed_table(
            &[
                Evaluated::episodes(base.clone()),
                Evaluated::episodes(other),
            ],
            "dwa",
        )
        .unwrap_err();
        assert!(e.to_string().contains("episode 2 differs"), "{e}");
        let twice = seed_table(
            &[
                Evaluated::episodes(base.iter().chain(&base_like("m_seed1")).cloned().collect()),
                Evaluated::episodes(base_like("m_seed1")),
            ],
            "dwa",
        )
        .unwrap_err();
        assert!(
            twice.to_string().contains("m seed 1 appears twice"),
            "{twice}"
        );
    }

    fn base_like(name: &str) -> Vec<EpisodeMetrics> {
        (0..4).map(|i| ep(name, i, 90, true, 35.0)).collect()
    }
}
