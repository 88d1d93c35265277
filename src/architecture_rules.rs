//! The dependency rules of docs/ARCHITECTURE.md that the compiler does not
//! enforce by itself. Between crates, Cargo does: `fusionloc-sensor`,
//! `fusionloc-wire` and `fusionloc-model` cannot name what they do not
//! depend on, and [`the_layer_crates_depend_only_downwards`] keeps their
//! manifests from growing an upward or transport dependency. Within the
//! `fusionloc` crate, the rules below are checked on the source text: each
//! names the files it covers and the paths they must not use. A rule broken
//! in a new change fails `cargo test --lib architecture_rules`.

use std::path::{Path, PathBuf};

/// The workspace root; rules name files relative to it (`src/serve`,
/// `crates/model/src`).
fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// Every `.rs` file under `src/<dir>` (or the one file `src/<dir>`).
fn files(dir: &str) -> Vec<PathBuf> {
    fn walk(p: &Path, out: &mut Vec<PathBuf>) {
        if p.is_dir() {
            let mut entries: Vec<_> = std::fs::read_dir(p)
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect();
            entries.sort();
            for e in entries {
                walk(&e, out);
            }
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p.to_path_buf());
        }
    }
    let mut out = Vec::new();
    walk(&src().join(dir), &mut out);
    assert!(!out.is_empty(), "no sources under {dir}");
    out
}

/// The code lines of a file: comments and `#[cfg(test)]` modules (which may
/// use anything) left out.
fn code_lines(path: &Path) -> Vec<(usize, String)> {
    let text = std::fs::read_to_string(path).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let next = lines.get(i + 1).map_or("", |l| l.trim());
        if line.trim_start() == "#[cfg(test)]" && next.starts_with("mod ") && next.ends_with('{') {
            break;
        }
        let code = line.split("//").next().unwrap_or("");
        out.push((i + 1, code.to_string()));
    }
    out
}

/// Fails listing every line of `dir`'s files (except `except`) that uses one
/// of `forbidden`.
fn forbid(rule: &str, dir: &str, except: &[&str], forbidden: &[&str]) {
    let mut hits = Vec::new();
    for f in files(dir) {
        let rel = f
            .strip_prefix(src())
            .unwrap()
            .to_string_lossy()
            .into_owned();
        if except.iter().any(|e| rel == *e) {
            continue;
        }
        for (n, line) in code_lines(&f) {
            for bad in forbidden {
                if line.contains(bad) {
                    hits.push(format!("{rel}:{n}: {bad}"));
                }
            }
        }
    }
    assert!(hits.is_empty(), "rule broken: {rule}\n{}", hits.join("\n"));
}

#[test]
fn the_ros2_transport_enters_through_the_service() {
    forbid(
        "serve::ros2 is a transport: it reaches models only through Service (no model, batcher or site internals)",
        "src/serve/ros2",
        &[],
        &[
            "crate::model",
            "batcher",
            "super::super::site",
            "Job",
            "ModelSlot",
            "ActiveModel",
        ],
    );
    forbid(
        "the ROS 2 settings are plain data",
        "src/serve/ros2_settings.rs",
        &[],
        &["zenoh", "super::super::service", "tokio"],
    );
}

#[test]
fn serve_sees_the_model_only_through_its_adapter() {
    forbid(
        "nothing in serve but serve/fusionloc.rs imports model beyond preprocess",
        "src/serve",
        &["src/serve/fusionloc.rs"],
        &[
            "crate::model::{",
            "crate::model::Predictor",
            "crate::model::validate",
            "crate::model::ModelConfig",
            "crate::model::net",
            "crate::model::io",
            "candle",
        ],
    );
}

#[test]
fn admin_is_http_only() {
    forbid(
        "serve::admin reaches the lifecycle only through the Models trait",
        "src/serve/admin",
        // http.rs: the accept loop's hyper/tower `Service` adapter (the word,
        // not the relocalization service); it touches no lifecycle state.
        &["src/serve/admin/tests.rs", "src/serve/admin/http.rs"],
        &[
            "crate::model",
            "crate::registry",
            "registry::",
            "Registry::",
            "RegistryError",
            "VersionMeta",
            "Registry,",
            ".lock()",
            "service::",
            "Service::",
            "ModelLoader",
            "ActiveModel",
            "site::",
        ],
    );
}

#[test]
fn the_service_core_knows_no_wire_format() {
    // Ids (`proto::keys`) are the key space's, shared by every transport;
    // the wire types are not.
    let wire = [
        "crate::proto::{",
        "crate::proto;",
        "proto::Relocalize",
        "proto::Status",
        "proto::Image",
        "proto::LaserScan",
        "proto::Timings",
        "prost",
        "ros::cdr",
        "cdr::",
        "endpoint::wire",
    ];
    for core in [
        "src/serve/service.rs",
        "src/serve/request.rs",
        "src/serve/site.rs",
        "src/serve/stats.rs",
        "src/serve/batcher.rs",
        "src/serve/fair.rs",
        "src/serve/outbox.rs",
    ] {
        forbid(
            "the service core takes and answers domain types; each transport converts its own wire format",
            core,
            &[],
            &wire,
        );
    }
    forbid(
        "the ROS 2 bridge converts CDR into the core's request, never into protobuf",
        "src/serve/ros2",
        &[],
        &wire[..8],
    );
}

#[test]
fn config_and_batcher_depend_on_nothing_above_them() {
    forbid(
        "serve::config imports neither admin nor anything that runs",
        "src/serve/config.rs",
        &[],
        &["admin::", "super::service", "super::site"],
    );
    forbid(
        "the batcher knows no wire status and no site (no site <-> batcher cycle)",
        "src/serve/batcher.rs",
        &[],
        &["crate::proto", "super::site", "Status::"],
    );
}

#[test]
fn the_protocol_owns_keys_and_ids() {
    forbid(
        "client uses proto (keys, ids), never serve",
        "src/client",
        &[],
        &["crate::serve"],
    );
    forbid(
        "one id validator: nobody else spells the id rule",
        "src/registry",
        &[],
        &["is_ascii_alphanumeric"],
    );
    forbid(
        "one id validator: nobody else spells the id rule",
        "src/serve",
        &[],
        &["is_ascii_alphanumeric"],
    );
}

#[test]
fn the_lower_layers_stay_lower() {
    forbid(
        "registry knows no model, service or transport",
        "src/registry",
        &[],
        &["crate::model", "crate::serve", "zenoh", "axum"],
    );
    forbid(
        "sim is a library below training and serving",
        "src/sim",
        &[],
        &["crate::serve", "crate::train", "crate::client", "zenoh"],
    );
    forbid(
        "data knows no training, serving or transport",
        "src/data",
        &[],
        &["crate::train", "crate::serve", "crate::client", "zenoh"],
    );
}

#[test]
fn the_named_module_cycles_stay_broken() {
    forbid(
        "sim::site does not call back into sim::builtin",
        "src/sim/site.rs",
        &[],
        &["builtin::"],
    );
    forbid(
        "train::optim does not call back into train::checkpoint",
        "src/train/optim.rs",
        &[],
        &["checkpoint::"],
    );
    forbid(
        "serve::site is above serve::batcher",
        "src/serve/batcher.rs",
        &[],
        &["site::"],
    );
    forbid(
        "the config reads the [ros2] settings beside it, not the bridge (config -> ros2 -> service -> site -> batcher -> config)",
        "src/serve/config.rs",
        &[],
        &["super::ros2::", "ros2::Ros2"],
    );
    forbid(
        "cli::robots_ros2 takes a Ros2Run, it does not call back into cli::robots",
        "src/cli/robots_ros2.rs",
        &[],
        &["robots::", "RobotsArgs"],
    );
    forbid(
        "the loss reads PoseOutput from model::output, not from the network (heads -> loss -> net -> heads)",
        "crates/model/src/loss.rs",
        &[],
        &["super::net", "crate::net"],
    );
    forbid(
        "the heads take the loss constants from model::output, not from the loss",
        "crates/model/src/heads.rs",
        &[],
        &["super::loss", "crate::loss"],
    );
    forbid(
        "layer shapes are model::shapes': the config does not call the backbone (backbone <-> config)",
        "crates/model/src/config.rs",
        &[],
        &["super::backbone", "crate::backbone"],
    );
    forbid(
        "the backbone takes its Backbone from model::shapes, not from the config",
        "crates/model/src/backbone.rs",
        &[],
        &["super::config", "crate::config"],
    );
}

#[test]
fn which_inputs_a_model_reads_is_asked_of_its_config() {
    for dir in [
        "crates/model/src",
        "src/serve",
        "src/train",
        "src/data",
        "src/cli",
        "src/sim",
        "src/client",
    ] {
        forbid(
            "which inputs a model reads is answered by ModelConfig::inputs() alone",
            dir,
            &["crates/model/src/config.rs"],
            &["uses_image(", "uses_scan("],
        );
    }
    forbid(
        "uses_image / uses_scan stay private to the config",
        "crates/model/src/config.rs",
        &[],
        &["pub fn uses_image", "pub fn uses_scan"],
    );
}

#[test]
fn samples_are_prepared_only_through_the_input_spec() {
    for dir in [
        "src/serve",
        "src/train",
        "src/data",
        "src/cli",
        "src/sim",
        "src/client",
    ] {
        forbid(
            "preparing a sample is InputSpec's (model::preprocess); nobody resizes, crops or normalises itself",
            dir,
            &[],
            &[
                "prepare_image",
                "prepare_scan",
                "crop_square",
                "resize_short_side",
                ".normalize(&",
            ],
        );
    }
    forbid(
        "a dataset sample is read and decoded once, by data::read_raw_sample (which data::read_sample prepares)",
        "src/train",
        &[],
        &["decode_image", "LaserScan::read_file"],
    );
}

/// Names of the `pub mod x;` lines of a module file.
fn pub_mods(path: &Path) -> Vec<String> {
    code_lines(path)
        .into_iter()
        .filter_map(|(_, l)| {
            let l = l.trim();
            let name = l.strip_prefix("pub mod ")?.strip_suffix(';')?;
            Some(name.to_string())
        })
        .collect()
}

#[test]
fn every_public_item_has_one_path() {
    // `proto` re-exports its ids and generated types at `proto::` on purpose
    // (the wire types are the crate's vocabulary); everywhere else a public
    // submodule is a namespace whose items the parent does not re-export.
    // Known exception: `data::format` (the on-disk constants) also has its
    // row and metadata types re-exported at `data::`; the MCAP importer in
    // flight uses both paths, so it is closed after that lands.
    let known = [("src/data/mod.rs", "format")];
    for m in [
        "crates/model/src/lib.rs",
        "src/data/mod.rs",
        "src/train/mod.rs",
        "src/sim/mod.rs",
        "src/client/mod.rs",
        "src/serve/mod.rs",
        "crates/sensor/src/sensor/mod.rs",
    ] {
        let path = src().join(m);
        let mut hits = Vec::new();
        for name in pub_mods(&path) {
            if known.contains(&(m, name.as_str())) {
                continue;
            }
            for (n, line) in code_lines(&path) {
                let l = line.trim();
                if l.starts_with(&format!("pub use {name}::"))
                    || l.starts_with(&format!("pub use self::{name}::"))
                {
                    hits.push(format!("{m}:{n}: {l}"));
                }
            }
        }
        assert!(
            hits.is_empty(),
            "rule broken: a public submodule's items are re-exported too (two paths)\n{}",
            hits.join("\n")
        );
    }
}

/// The dependencies a layer crate's manifest lists (normal ones; dev- and
/// build-dependencies may be anything).
fn crate_dependencies(manifest: &str) -> Vec<String> {
    let path = src().join(manifest);
    let text = std::fs::read_to_string(&path).unwrap();
    let doc: toml::Table = text.parse().unwrap();
    doc.get("dependencies")
        .and_then(|d| d.as_table())
        .map(|t| t.keys().cloned().collect())
        .unwrap_or_default()
}

#[test]
fn the_layer_crates_depend_only_downwards() {
    // What the compiler cannot see: a manifest that grows an upward or a
    // transport dependency. Each layer may use the FusionLoc crates below
    // it and nothing that opens a socket, runs an async runtime or talks to
    // a store.
    let transport = [
        "zenoh",
        "tokio",
        "axum",
        "hyper",
        "hyper-util",
        "tower",
        "reqwest",
        "object_store",
        "fusionloc",
    ];
    for (manifest, allowed) in [
        ("crates/sensor/Cargo.toml", &[][..]),
        ("crates/wire/Cargo.toml", &["fusionloc-sensor"][..]),
        ("crates/model/Cargo.toml", &["fusionloc-sensor"][..]),
    ] {
        let deps = crate_dependencies(manifest);
        let bad: Vec<_> = deps
            .iter()
            .filter(|d| {
                (d.starts_with("fusionloc") && !allowed.contains(&d.as_str()))
                    || transport.contains(&d.as_str())
            })
            .collect();
        assert!(
            bad.is_empty(),
            "rule broken: {manifest} depends on {bad:?} (allowed FusionLoc crates: {allowed:?}; no transport, runtime or store)"
        );
    }
    // And the workspace is what the docs say it is.
    let root: toml::Table = std::fs::read_to_string(src().join("Cargo.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let members = root["workspace"]["members"].as_array().unwrap();
    assert_eq!(
        members.len(),
        3,
        "{members:?}: update docs/ARCHITECTURE.md and this rule"
    );
}
