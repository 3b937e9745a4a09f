//! docs/ARCHITECTURE.md held against the code: the crate graph `cargo
//! metadata` and `cargo tree` report, the arrows that must never exist, and
//! no import circle between the files of any crate.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the workspace")
        .to_path_buf()
}

fn cargo(args: &[&str]) -> String {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(args)
        .arg("--offline")
        .current_dir(workspace())
        .output()
        .expect("cargo runs");
    assert!(
        out.status.success(),
        "cargo {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8")
}

/// The workspace crates' direct normal dependencies on each other.
fn crate_graph() -> BTreeMap<String, BTreeSet<String>> {
    let meta: serde_json::Value =
        serde_json::from_str(&cargo(&["metadata", "--format-version", "1", "--no-deps"])).unwrap();
    let packages = meta["packages"].as_array().unwrap();
    let ours: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    packages
        .iter()
        .map(|p| {
            let deps = p["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| d["kind"].is_null()) // normal, not dev or build
                .map(|d| d["name"].as_str().unwrap().to_string())
                .filter(|n| ours.contains(n))
                .collect();
            (p["name"].as_str().unwrap().to_string(), deps)
        })
        .collect()
}

/// Every package in `krate`'s normal dependency tree, features resolved as
/// building that crate alone resolves them.
fn tree(krate: &str) -> BTreeSet<String> {
    cargo(&[
        "tree", "-p", krate, "-e", "normal", "--prefix", "none", "--format", "{p}",
    ])
    .lines()
    .filter_map(|l| l.split_whitespace().next())
    .map(str::to_string)
    .collect()
}

#[test]
fn the_crate_graph_is_the_documented_one() {
    let allowed: BTreeMap<&str, &[&str]> = BTreeMap::from([
        ("protocol", &[][..]),
        ("stats", &[]),
        ("artifacts", &["protocol"]),
        ("certificate", &["protocol"]),
        ("planners", &["protocol"]),
        ("ros2_wire", &[]),
        ("node", &["protocol", "ros2_wire"]),
        (
            "sim_worker",
            &[
                "protocol",
                "stats",
                "artifacts",
                "certificate",
                "planners",
                "node",
                "ros2_wire",
            ],
        ),
        (
            "learner",
            &[
                "sim_worker",
                "planners",
                "protocol",
                "artifacts",
                "certificate",
            ],
        ),
        (
            "tether_sim",
            &["sim_worker", "planners", "protocol", "certificate"],
        ),
        (
            "robot_agent",
            &["protocol", "certificate", "node", "ros2_wire"],
        ),
        ("deploy", &["protocol", "node"]),
        ("survey", &["stats", "artifacts"]),
        ("web", &["survey"]),
        (
            "server",
            &[
                "protocol",
                "stats",
                "artifacts",
                "certificate",
                "planners",
                "node",
                "sim_worker",
                "learner",
                "survey",
                "web",
            ],
        ),
    ]);
    let graph = crate_graph();
    for (krate, deps) in &graph {
        if krate == "system_tests" {
            continue;
        }
        let ok = allowed
            .get(krate.as_str())
            .unwrap_or_else(|| panic!("{krate} is not in docs/ARCHITECTURE.md"));
        for d in deps {
            assert!(
                ok.contains(&d.as_str()),
                "{krate} -> {d} is not an allowed arrow (docs/ARCHITECTURE.md)"
            );
        }
    }
    for (krate, deps) in &graph {
        assert!(
            krate == "system_tests" || !deps.contains("server"),
            "{krate} depends on server: nothing but the end-to-end tests may"
        );
    }
}

#[test]
fn the_arrows_that_must_never_exist_do_not() {
    let io = ["zenoh", "tokio", "axum", "sqlx"];
    let learning = ["candle-core", "ort"];
    for krate in [
        "protocol",
        "stats",
        "artifacts",
        "certificate",
        "planners",
        "ros2_wire",
    ] {
        let t = tree(krate);
        for bad in io.iter().chain(&learning) {
            assert!(!t.contains(*bad), "{krate} reaches {bad}");
        }
    }
    for krate in ["learner", "tether_sim"] {
        let t = tree(krate);
        for bad in io {
            assert!(
                !t.contains(bad),
                "{krate} reaches {bad} (through sim_worker's remote feature?)"
            );
        }
    }
    let t = tree("web");
    for bad in ["server", "learner", "sim_worker"] {
        assert!(
            !t.contains(bad),
            "web reaches {bad}: it reads runs through RunSource only"
        );
    }
}

/// The module a source file is, as a path (`planner::dwa`); the crate root is empty.
fn module_of(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if matches!(parts.last().map(String::as_str), Some("lib" | "mod")) {
        parts.pop();
    }
    parts
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            if p.file_name().is_some_and(|n| n != "bin") {
                rust_files(&p, out);
            }
        } else if p.extension().is_some_and(|x| x == "rs")
            && p.file_name().is_some_and(|n| n != "main.rs")
        {
            // Binaries (main.rs, bin/) are crates of their own.
            out.push(p);
        }
    }
}

/// The files `text` (the file of module `me`) takes names from: `crate::`
/// and `super::` paths, resolved to the longest module that has a file.
fn imports(
    text: &str,
    me: &[String],
    modules: &BTreeMap<Vec<String>, PathBuf>,
) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    // An inline test module is not part of the structure (its `super::` is
    // the file itself): the text is read up to it. A `pub use` hands names on
    // (a module's face) and is not counted as taking them.
    let text = match text.find("#[cfg(test)]\nmod tests {") {
        Some(i) => &text[..i],
        None => text,
    };
    let code: String = text
        .lines()
        .filter(|l| {
            let l = l.trim_start();
            !l.starts_with("//") && !l.starts_with("pub use ")
        })
        .collect::<Vec<_>>()
        .join("\n");
    // `use child::...` in a module's own file names a child module.
    for line in code.lines() {
        let l = line.trim_start();
        let Some(rest) = l
            .strip_prefix("pub use ")
            .or_else(|| l.strip_prefix("use "))
        else {
            continue;
        };
        let first: String = rest
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        let mut child = me.to_vec();
        child.push(first);
        if let Some(f) = modules.get(&child) {
            out.insert(f.clone());
        }
    }
    let bytes = code.as_bytes();
    let is_ident = |b: u8| b.is_ascii_alphanumeric() || b == b'_';
    for (start, prefix) in code
        .match_indices("crate::")
        .map(|(i, _)| (i, "crate::"))
        .chain(code.match_indices("super::").map(|(i, _)| (i, "super::")))
    {
        if start > 0 && (is_ident(bytes[start - 1]) || bytes[start - 1] == b':') {
            continue; // `$crate::`, `foo::super::` and the like
        }
        let mut base: Vec<String> = if prefix == "crate::" {
            Vec::new()
        } else {
            me[..me.len().saturating_sub(1)].to_vec()
        };
        let mut rest = &code[start + prefix.len()..];
        while let Some(r) = rest.strip_prefix("super::") {
            base.pop();
            rest = r;
        }
        let path: Vec<String> = rest
            .split("::")
            .map(|seg| {
                seg.chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect::<String>()
            })
            .take_while(|seg| !seg.is_empty())
            .collect();
        let mut full = base;
        full.extend(path);
        while !full.is_empty() && !modules.contains_key(&full) {
            full.pop();
        }
        if let Some(f) = modules.get(&full) {
            out.insert(f.clone());
        }
    }
    out
}

#[test]
fn no_crate_has_an_import_circle_between_its_files() {
    for krate in [
        "protocol",
        "stats",
        "artifacts",
        "certificate",
        "planners",
        "node",
        "sim_worker",
        "learner",
        "robot_agent",
        "survey",
        "web",
        "server",
    ] {
        let src = workspace().join(krate).join("src");
        let mut files = Vec::new();
        rust_files(&src, &mut files);
        let modules: BTreeMap<Vec<String>, PathBuf> = files
            .iter()
            .map(|f| (module_of(&src, f), f.clone()))
            .collect();
        let edges: BTreeMap<PathBuf, BTreeSet<PathBuf>> = files
            .iter()
            .map(|f| {
                let text = std::fs::read_to_string(f).unwrap();
                let mut to = imports(&text, &module_of(&src, f), &modules);
                to.remove(f);
                (f.clone(), to)
            })
            .collect();
        // Depth-first search for a back edge.
        fn visit(
            f: &PathBuf,
            edges: &BTreeMap<PathBuf, BTreeSet<PathBuf>>,
            state: &mut BTreeMap<PathBuf, u8>,
            stack: &mut Vec<PathBuf>,
        ) -> Option<Vec<PathBuf>> {
            state.insert(f.clone(), 1);
            stack.push(f.clone());
            for g in &edges[f] {
                match state.get(g).copied().unwrap_or(0) {
                    1 => {
                        let i = stack.iter().position(|s| s == g).unwrap();
                        let mut circle = stack[i..].to_vec();
                        circle.push(g.clone());
                        return Some(circle);
                    }
                    0 => {
                        if let Some(c) = visit(g, edges, state, stack) {
                            return Some(c);
                        }
                    }
                    _ => {}
                }
            }
            stack.pop();
            state.insert(f.clone(), 2);
            None
        }
        let mut state = BTreeMap::new();
        for f in edges.keys() {
            if state.get(f).copied().unwrap_or(0) == 0
                && let Some(c) = visit(f, &edges, &mut state, &mut Vec::new())
            {
                let names: Vec<String> = c
                    .iter()
                    .map(|p| p.strip_prefix(workspace()).unwrap().display().to_string())
                    .collect();
                panic!("an import circle: {}", names.join(" -> "));
            }
        }
    }
}

/// The dev profile names every workspace crate (opt-level 1, line tables);
/// a crate left out would fall to the dependencies' opt-level 2 and no
/// line tables, and a name that is no crate's would only warn.
#[test]
fn the_dev_profile_names_every_workspace_crate() {
    let manifest: toml::Table =
        toml::from_str(&std::fs::read_to_string(workspace().join("Cargo.toml")).unwrap()).unwrap();
    let named: BTreeSet<String> = manifest["profile"]["dev"]["package"]
        .as_table()
        .expect("[profile.dev.package] in Cargo.toml")
        .keys()
        .cloned()
        .collect();
    let crates: BTreeSet<String> = crate_graph().into_keys().collect();
    assert_eq!(named, crates, "[profile.dev.package] in Cargo.toml");
}
