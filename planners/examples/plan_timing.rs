//! The planners timed alone: each drives the hand-made corridor
//! (`planners::corridor`) in a closed loop, and every `plan` call is timed.
//!
//! `cargo run --release -p planners --example plan_timing [RUNS]`

use planners::corridor::Corridor;
use planners::{LocalPlanner, PlannerKind};
use std::time::Duration;

fn main() {
    let runs: usize = std::env::args()
        .nth(1)
        .map(|a| a.parse().expect("RUNS is a number"))
        .unwrap_or(5);
    let corridor = Corridor::new();
    for kind in [PlannerKind::Dwa, PlannerKind::Teb] {
        let mut planner: Box<dyn LocalPlanner> = kind.build();
        let mut times: Vec<Duration> = Vec::new();
        let mut steps = Vec::new();
        for _ in 0..runs {
            let d = corridor.drive(planner.as_mut(), 1200);
            steps.push(d.reached.map_or("not reached".into(), |s| s.to_string()));
            times.extend(d.plan_times);
        }
        times.sort();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let mean = times.iter().map(|d| ms(*d)).sum::<f64>() / times.len() as f64;
        let at = |q: f64| ms(times[((times.len() - 1) as f64 * q) as usize]);
        println!(
            "{kind}: {} calls over {runs} runs (steps to the goal: {}): mean {mean:.3} ms, p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
            times.len(),
            steps.join(", "),
            at(0.5),
            at(0.99),
            at(1.0),
        );
    }
}
