//! Key expressions, all under one prefix.

pub const PREFIX: &str = "tether";

/// Queryable of a hosted model: get with an `ActRequest`, reply `ActReply` or `ErrorReply`.
pub fn act(model: &str) -> String {
    format!("{PREFIX}/policy/{model}/act")
}

/// Queryable of the learner: sim workers get with a `TransitionBatch`, the reply
/// is a `TrainAck` (or `ErrorReply`), so the learner can push back.
pub fn transitions(run: &str) -> String {
    format!("{PREFIX}/train/{run}/transitions")
}

/// The learner publishes `ActorVersion`s here, and answers a get with the latest.
pub fn actor(run: &str) -> String {
    format!("{PREFIX}/train/{run}/actor")
}

/// Evaluation and training episodes (`EpisodeRecord`).
pub fn episodes(run: &str) -> String {
    format!("{PREFIX}/eval/{run}/episodes")
}

/// The roles that hold liveliness tokens.
pub const ROLES: [&str; 3] = ["server", "worker", "robot"];

/// Liveliness tokens: role is one of [`ROLES`].
pub fn alive(role: &str, id: &str) -> String {
    format!("{PREFIX}/alive/{role}/{id}")
}

/// Everything alive, for a liveliness subscriber.
pub fn alive_all() -> String {
    format!("{PREFIX}/alive/**")
}

/// A model, run or worker name usable inside a key expression: 1–64 characters
/// of [A-Za-z0-9_.-].
pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
}

/// What a robot's body publishes and its agent subscribes to.
pub const ROBOT_SENSORS: [&str; 4] = ["scan", "odom", "waypoint", "expert_cmd"];

/// What a robot's agent publishes and its body executes.
pub const ROBOT_COMMAND: &str = "cmd_vel";

/// A robot's topics: [`ROBOT_SENSORS`] (the body publishes) and
/// [`ROBOT_COMMAND`] (the robot agent publishes).
pub fn robot(id: &str, topic: &str) -> String {
    format!("{PREFIX}/robot/{id}/{topic}")
}
