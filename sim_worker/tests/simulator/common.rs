//! What the integration tests share: a walled rectangle with whatever is
//! inside, and a planner driving one episode.

use planners::PlannerKind;
use sim_worker::eval::{self, EpisodeMetrics, PlannerController};
use sim_worker::map::{Map, MapSpec};
use sim_worker::scenario::EpisodeSpec;
use sim_worker::world::World;
use std::sync::Arc;

/// One episode with `kind` driving, as the planner rows run: metrics and signals.
pub fn planner_episode(
    w: &mut World,
    spec: &EpisodeSpec,
    kind: PlannerKind,
) -> (EpisodeMetrics, Vec<eval::StepSignal>) {
    let mut ctrl = PlannerController::new(kind);
    let mut reference = kind.build();
    let mut log = eval::EpisodeLog::default();
    let m = eval::run_episode(
        w,
        spec,
        0,
        &mut ctrl,
        reference.as_mut(),
        kind,
        &mut log,
        None,
    )
    .unwrap();
    (m, log.signals)
}

/// A `width` x `height` room walled on all four sides, with `inside` (more
/// `[[wall]]` or `[[box]]` tables of the map format) added.
pub fn walled_room(name: &str, width: f64, height: f64, inside: &str) -> Arc<Map> {
    let text = format!(
        r#"
name = "{name}"
bounds = [0.0, 0.0, {width:?}, {height:?}]
[[wall]]
from = [0.0, 0.0]
to = [{width:?}, 0.0]
[[wall]]
from = [0.0, {height:?}]
to = [{width:?}, {height:?}]
[[wall]]
from = [0.0, 0.0]
to = [0.0, {height:?}]
[[wall]]
from = [{width:?}, 0.0]
to = [{width:?}, {height:?}]
{inside}
"#
    );
    let spec: MapSpec = toml::from_str(&text).expect("a valid map");
    Arc::new(Map::from_spec(&spec).expect("a valid map"))
}
