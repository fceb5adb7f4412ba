//! The crates' layers (`ARCHITECTURE.md`) checked on `cargo metadata --no-deps`: dependencies
//! between lts crates flow one way, a stage crate never uses another stage, and the heavy
//! dependencies stay in the one crate that owns them.
//!
//! What counts: between lts crates, normal, build and dev dependencies alike (a test of a
//! lower crate using a higher one couples them just as much, and Cargo allows such cycles
//! through dev-dependencies); for the confined external crates, normal and build dependencies
//! only (a dev-dependency reaches no dependent's build: the end-to-end tests read the model's
//! weights with `candle-core`). Only the crates present are checked, so a crate of the table
//! that does not exist yet is no failure; a workspace crate missing from the table is.

use std::process::Command;

use serde_json::Value;

/// The layers, lowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layer {
    Core,
    Formats,
    Lake,
    /// Libraries the stages share that need no lake: metrics, tables and figures.
    Leaf,
    Stage,
    Sql,
    Pipeline,
    Cli,
}

use Layer::{Cli, Core, Formats, Lake, Leaf, Pipeline, Sql, Stage};

/// Every crate of the workspace, by layer.
const CRATES: &[(&str, Layer)] = &[
    ("lts-core", Core),
    ("lts-formats", Formats),
    ("lts-lake", Lake),
    ("lts-eval", Leaf),
    ("lts-report", Leaf),
    ("lts-ingest", Stage),
    ("lts-sim", Stage),
    ("lts-prep", Stage),
    ("lts-label", Stage),
    ("lts-map", Stage),
    ("lts-model", Stage),
    ("lts-viz", Stage),
    ("lts-sql", Sql),
    ("lts-pipeline", Pipeline),
    ("lts-cli", Cli),
];

/// The layers a crate of each layer may depend on. A stage may not use a stage; a leaf may use
/// a leaf (the report draws the evaluation's curves).
const MAY_USE: &[(Layer, &[Layer])] = &[
    (Core, &[]),
    (Formats, &[Core]),
    (Lake, &[Core, Formats]),
    (Leaf, &[Core, Formats, Leaf]),
    (Stage, &[Core, Formats, Lake, Leaf]),
    (Sql, &[Core, Formats, Lake, Leaf, Stage]),
    (Pipeline, &[Core, Formats, Lake, Leaf, Stage, Sql]),
    (Cli, &[Core, Formats, Lake, Leaf, Stage, Sql, Pipeline]),
];

/// External crates that only the crates named may depend on (a trailing `*`: every crate whose
/// name starts so).
const CONFINED: &[(&str, &[&str])] = &[
    ("rerun*", &["lts-viz"]),
    ("re_*", &["lts-viz"]),
    ("candle-*", &["lts-model"]),
    ("datafusion*", &["lts-sql"]),
    ("ballista*", &["lts-sql"]),
    ("deltalake*", &["lts-lake", "lts-sql"]),
    ("mcap*", &["lts-formats"]),
    ("clap*", &["lts-cli"]),
    ("indicatif*", &["lts-cli"]),
];

fn layer_of(name: &str) -> Option<Layer> {
    CRATES.iter().find(|(n, _)| *n == name).map(|&(_, l)| l)
}

fn may_use(from: Layer) -> &'static [Layer] {
    MAY_USE
        .iter()
        .find(|(l, _)| *l == from)
        .map(|&(_, u)| u)
        .expect("every layer has a row in MAY_USE")
}

fn matches(pattern: &str, name: &str) -> bool {
    match pattern.strip_suffix('*') {
        Some(prefix) => name.starts_with(prefix),
        None => name == pattern,
    }
}

fn layer_name(l: Layer) -> String {
    format!("{l:?}").to_lowercase()
}

/// Every broken rule of the workspace that `metadata` (the JSON of `cargo metadata
/// --format-version 1 --no-deps`) describes, one line each, naming the crate and the dependency.
fn violations(metadata: &Value) -> Vec<String> {
    let mut out = Vec::new();
    let packages = metadata["packages"]
        .as_array()
        .expect("cargo metadata lists packages");
    for package in packages {
        let name = package["name"].as_str().expect("a package name");
        let Some(layer) = layer_of(name) else {
            out.push(format!(
                "{name} is not in the layer table of tests/e2e/layers.rs: add it there and to \
                 ARCHITECTURE.md"
            ));
            continue;
        };
        for dep in package["dependencies"]
            .as_array()
            .expect("a package's dependencies")
        {
            let dep_name = dep["name"].as_str().expect("a dependency name");
            let kind = dep["kind"].as_str().unwrap_or("normal");
            if let Some(dep_layer) = layer_of(dep_name) {
                let allowed = may_use(layer);
                if !allowed.contains(&dep_layer) {
                    let why = if layer == Stage && dep_layer == Stage {
                        "a stage crate never depends on another stage crate".to_owned()
                    } else if allowed.is_empty() {
                        format!("{name} may depend on no lts crate")
                    } else {
                        let names: Vec<String> = allowed.iter().map(|&l| layer_name(l)).collect();
                        format!(
                            "{} crates may use only {} crates, and {dep_name} is a {} crate",
                            layer_name(layer),
                            names.join(", "),
                            layer_name(dep_layer)
                        )
                    };
                    out.push(format!(
                        "{name} depends on {dep_name} ({kind} dependency): {why}"
                    ));
                }
            } else if dep_name.starts_with("lts-") {
                out.push(format!(
                    "{name} depends on {dep_name} ({kind} dependency), which is not in the layer \
                     table of tests/e2e/layers.rs"
                ));
            }
            if kind == "dev" {
                continue;
            }
            for (pattern, owners) in CONFINED {
                if matches(pattern, dep_name) && !owners.contains(&name) {
                    out.push(format!(
                        "{name} depends on {dep_name} ({kind} dependency): only {} may use {pattern}",
                        owners.join(" and ")
                    ));
                }
            }
        }
    }
    out
}

/// `cargo metadata --format-version 1 --no-deps` of this workspace.
fn workspace_metadata() -> Value {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| env!("CARGO").into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
        .output()
        .expect("run cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the JSON of cargo metadata")
}

#[test]
fn the_workspace_keeps_its_layers() {
    let metadata = workspace_metadata();
    let names: Vec<&str> = metadata["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| p["name"].as_str().expect("name"))
        .collect();
    for must in ["lts-core", "lts-lake", "lts-cli"] {
        assert!(names.contains(&must), "{must} missing from {names:?}");
    }
    let broken = violations(&metadata);
    assert!(
        broken.is_empty(),
        "the crates break their layers (ARCHITECTURE.md):\n{}",
        broken.join("\n")
    );
    eprintln!("{} crates keep their layers: {names:?}", names.len());
}

/// A package of hand-made metadata: `deps` as (name, kind).
fn package(name: &str, deps: &[(&str, Option<&str>)]) -> Value {
    let deps: Vec<Value> = deps
        .iter()
        .map(|(d, kind)| serde_json::json!({ "name": d, "kind": kind }))
        .collect();
    serde_json::json!({ "name": name, "dependencies": deps })
}

#[test]
fn forbidden_edges_are_reported() {
    let metadata = serde_json::json!({ "packages": [
        package("lts-core", &[("lts-lake", Some("dev"))]),
        package("lts-lake", &[("lts-core", None), ("lts-ingest", None)]),
        package("lts-report", &[("lts-eval", None), ("plotters", None)]),
        package("lts-prep", &[("lts-label", None), ("candle-core", None), ("lts-formats", Some("dev"))]),
        package("lts-label", &[("lts-sql", Some("dev"))]),
        package("lts-viz", &[("rerun", None), ("re_log_encoding", None), ("clap", Some("build"))]),
        package("lts-sql", &[("datafusion", None), ("deltalake", None), ("lts-pipeline", None)]),
        package("lts-pipeline", &[("lts-sql", None), ("lts-model", None), ("indicatif", None)]),
        package("lts-cli", &[("lts-pipeline", None), ("clap", None), ("candle-core", Some("dev"))]),
        package("lts-extra", &[]),
    ]});
    let got = violations(&metadata);
    let want = [
        "lts-core depends on lts-lake (dev dependency): lts-core may depend on no lts crate",
        "lts-lake depends on lts-ingest (normal dependency): lake crates may use only core, \
         formats crates, and lts-ingest is a stage crate",
        "lts-prep depends on lts-label (normal dependency): a stage crate never depends on \
         another stage crate",
        "lts-prep depends on candle-core (normal dependency): only lts-model may use candle-*",
        "lts-label depends on lts-sql (dev dependency): stage crates may use only core, formats, \
         lake, leaf crates, and lts-sql is a sql crate",
        "lts-viz depends on clap (build dependency): only lts-cli may use clap*",
        "lts-sql depends on lts-pipeline (normal dependency): sql crates may use only core, \
         formats, lake, leaf, stage crates, and lts-pipeline is a pipeline crate",
        "lts-pipeline depends on indicatif (normal dependency): only lts-cli may use indicatif*",
        "lts-extra is not in the layer table of tests/e2e/layers.rs: add it there and to \
         ARCHITECTURE.md",
    ];
    eprintln!("{}", got.join("\n"));
    assert_eq!(got, want);
}
