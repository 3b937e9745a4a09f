//! Who may do what on the network: the roles of a deployment, each known by
//! its certificate's common name, and the router's zenoh access control built
//! from them.
//!
//! The router denies by default. It lets every authenticated client receive
//! (egress) and lets each role send (ingress) only this:
//!
//! | role (common name) | may send |
//! |---|---|
//! | server (`tether-server`) | queryables and replies on `tether/policy/*/act`, `tether/train/*/transitions`, `tether/train/*/actor`; actors (put on `tether/train/*/actor`); subscribers on `tether/eval/*/episodes` and on every robot's `tether/robot/*/cmd_vel` (the live view's modes); its token `tether/alive/server/*`; the liveliness subscriber and query on `tether/alive/**` |
//! | worker (`tether-worker`) | queries on `tether/policy/*/act`, `tether/train/*/transitions`, `tether/train/*/actor`; a subscriber on `tether/train/*/actor`; episodes (put on `tether/eval/*/episodes`); its token `tether/alive/worker/*` |
//! | robot body `{id}` (`tether-robot-{id}`) | its sensors (put on `tether/robot/{id}/{scan,odom,waypoint,expert_cmd}`); a subscriber on its `tether/robot/{id}/cmd_vel` |
//! | robot agent `{id}` (`tether-agent-{id}`) | its `cmd_vel` (put on `tether/robot/{id}/cmd_vel`); subscribers on its sensors; queries on `tether/policy/*/act`; its token `tether/alive/robot/{id}` |
//!
//! So a worker cannot answer act queries, publish an actor or drive a robot,
//! and one robot's agent cannot drive another robot. The portal has a
//! certificate for HTTPS only: it is not on the zenoh network.

use protocol::keys;
use serde_json::{Value, json};

/// One party of a deployment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Role {
    Router,
    Server,
    Worker,
    /// The portal's HTTPS certificate.
    Portal,
    /// A robot's body (its sensors and motors), by robot id.
    Robot(String),
    /// A robot's agent (the one that may command it), by robot id.
    Agent(String),
}

impl Role {
    /// The certificate's subject common name, which the router's access
    /// control matches.
    pub fn common_name(&self) -> String {
        format!("tether-{}", self.file_stem())
    }

    /// `router`, `server`, `worker`, `portal`, `robot-{id}`, `agent-{id}`.
    pub fn file_stem(&self) -> String {
        match self {
            Role::Router => "router".into(),
            Role::Server => "server".into(),
            Role::Worker => "worker".into(),
            Role::Portal => "portal".into(),
            Role::Robot(id) => format!("robot-{id}"),
            Role::Agent(id) => format!("agent-{id}"),
        }
    }

    /// Whether this role is a zenoh client of the router.
    pub fn on_zenoh(&self) -> bool {
        !matches!(self, Role::Router | Role::Portal)
    }
}

/// Every role of a deployment with these robots, router first.
pub fn roles(robots: &[String]) -> Vec<Role> {
    let mut r = vec![Role::Router, Role::Server, Role::Worker, Role::Portal];
    for id in robots {
        r.push(Role::Robot(id.clone()));
        r.push(Role::Agent(id.clone()));
    }
    r
}

const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
];

fn ingress(id: &str, messages: &[&str], key_exprs: Vec<String>) -> Value {
    json!({
        "id": id,
        "messages": messages,
        "flows": ["ingress"],
        "permission": "allow",
        "key_exprs": key_exprs,
    })
}

/// What each zenoh role may send into the router: (rule id, messages, keys).
fn rules_of(role: &Role) -> Vec<(String, Vec<&'static str>, Vec<String>)> {
    let any = "*";
    let sensors = |id: &str| {
        keys::ROBOT_SENSORS
            .iter()
            .map(|t| keys::robot(id, t))
            .collect::<Vec<_>>()
    };
    let stem = role.file_stem();
    let r =
        |name: &str, m: &[&'static str], k: Vec<String>| (format!("{stem}-{name}"), m.to_vec(), k);
    match role {
        Role::Router | Role::Portal => vec![],
        Role::Server => vec![
            r(
                "serve",
                &["declare_queryable", "reply"],
                vec![keys::act(any), keys::transitions(any), keys::actor(any)],
            ),
            r("publish-actors", &["put"], vec![keys::actor(any)]),
            r(
                "hear-episodes",
                &["declare_subscriber"],
                vec![keys::episodes(any)],
            ),
            r(
                "watch-commands",
                &["declare_subscriber"],
                vec![keys::robot(any, keys::ROBOT_COMMAND)],
            ),
            r(
                "alive",
                &["liveliness_token"],
                vec![keys::alive("server", any)],
            ),
            r(
                "watch-alive",
                &["declare_liveliness_subscriber", "liveliness_query"],
                vec![keys::alive_all()],
            ),
        ],
        Role::Worker => vec![
            r(
                "ask",
                &["query"],
                vec![keys::act(any), keys::transitions(any), keys::actor(any)],
            ),
            r(
                "hear-actors",
                &["declare_subscriber"],
                vec![keys::actor(any)],
            ),
            r("send-episodes", &["put"], vec![keys::episodes(any)]),
            r(
                "alive",
                &["liveliness_token"],
                vec![keys::alive("worker", any)],
            ),
        ],
        Role::Robot(id) => vec![
            r("sense", &["put"], sensors(id)),
            r(
                "hear-commands",
                &["declare_subscriber"],
                vec![keys::robot(id, keys::ROBOT_COMMAND)],
            ),
        ],
        Role::Agent(id) => vec![
            r(
                "command",
                &["put"],
                vec![keys::robot(id, keys::ROBOT_COMMAND)],
            ),
            r("hear-sensors", &["declare_subscriber"], sensors(id)),
            r("ask", &["query"], vec![keys::act(any)]),
            r(
                "alive",
                &["liveliness_token"],
                vec![keys::alive("robot", id)],
            ),
        ],
    }
}

/// The router's `access_control` section for these roles.
pub fn access_control(roles: &[Role]) -> Value {
    let zenoh_roles: Vec<&Role> = roles.iter().filter(|r| r.on_zenoh()).collect();
    let mut rules = vec![json!({
        "id": "receive",
        "messages": ALL_MESSAGES,
        "flows": ["egress"],
        "permission": "allow",
        "key_exprs": [format!("{}/**", keys::PREFIX)],
    })];
    let mut subjects = Vec::new();
    let mut policies = vec![];
    for role in &zenoh_roles {
        let stem = role.file_stem();
        subjects.push(json!({ "id": stem, "cert_common_names": [role.common_name()] }));
        let ids: Vec<String> = rules_of(role)
            .into_iter()
            .map(|(id, m, k)| {
                rules.push(ingress(&id, &m, k));
                id
            })
            .collect();
        policies.push(json!({ "id": format!("{stem}-policy"), "rules": ids, "subjects": [stem] }));
    }
    policies.push(json!({
        "id": "everyone-receives",
        "rules": ["receive"],
        "subjects": zenoh_roles.iter().map(|r| r.file_stem()).collect::<Vec<_>>(),
    }));
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rules_for<'a>(acl: &'a Value, stem: &str) -> Vec<&'a Value> {
        let policy = acl["policies"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["subjects"] == json!([stem]))
            .unwrap();
        policy["rules"]
            .as_array()
            .unwrap()
            .iter()
            .map(|id| {
                acl["rules"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|r| r["id"] == *id)
                    .unwrap()
            })
            .collect()
    }

    fn may(acl: &Value, stem: &str, message: &str, key: &str) -> bool {
        rules_for(acl, stem).iter().any(|r| {
            r["messages"]
                .as_array()
                .unwrap()
                .iter()
                .any(|m| m == message)
                && r["key_exprs"].as_array().unwrap().iter().any(|k| {
                    let k = k.as_str().unwrap();
                    zenoh::key_expr::KeyExpr::new(k)
                        .unwrap()
                        .includes(&zenoh::key_expr::KeyExpr::new(key).unwrap())
                })
        })
    }

    #[test]
    fn each_role_sends_only_what_its_row_says() {
        let acl = access_control(&roles(&["r1".into(), "r2".into()]));
        assert_eq!(acl["default_permission"], "deny");
        let act = keys::act("pilot");
        assert!(may(&acl, "server", "declare_queryable", &act));
        assert!(may(&acl, "server", "reply", &act));
        assert!(!may(&acl, "worker", "declare_queryable", &act));
        assert!(!may(&acl, "worker", "reply", &act));
        assert!(may(&acl, "worker", "query", &act));
        let actor = keys::actor("run1");
        assert!(may(&acl, "server", "put", &actor));
        assert!(!may(&acl, "worker", "put", &actor));
        assert!(may(&acl, "worker", "query", &keys::transitions("run1")));
        let cmd = keys::robot("r1", keys::ROBOT_COMMAND);
        assert!(may(&acl, "agent-r1", "put", &cmd));
        assert!(!may(&acl, "agent-r2", "put", &cmd));
        assert!(!may(&acl, "robot-r1", "put", &cmd));
        assert!(!may(&acl, "worker", "put", &cmd));
        assert!(!may(&acl, "server", "put", &cmd));
        assert!(may(&acl, "robot-r1", "put", &keys::robot("r1", "scan")));
        assert!(!may(&acl, "robot-r2", "put", &keys::robot("r1", "scan")));
        assert!(!may(
            &acl,
            "agent-r1",
            "put",
            &keys::robot("r1", "expert_cmd")
        ));
        assert!(may(
            &acl,
            "agent-r1",
            "liveliness_token",
            &keys::alive("robot", "r1")
        ));
        assert!(!may(
            &acl,
            "agent-r1",
            "liveliness_token",
            &keys::alive("server", "s")
        ));
        // The portal is not a zenoh subject at all.
        assert!(
            acl["subjects"]
                .as_array()
                .unwrap()
                .iter()
                .all(|s| s["id"] != "portal")
        );
    }

    #[test]
    fn zenoh_accepts_the_section() {
        let acl = access_control(&roles(&["r1".into()]));
        let mut c = zenoh::Config::default();
        c.insert_json5("access_control", &acl.to_string()).unwrap();
    }
}
