//! Maps the integration tests build: a walled rectangle with whatever is inside.

use sim_worker::map::{Map, MapSpec};
use std::sync::Arc;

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
