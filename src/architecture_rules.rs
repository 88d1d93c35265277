//! The dependency rules of docs/ARCHITECTURE.md, checked on the source text:
//! each rule names the files it covers and the paths they must not use. A
//! rule broken in a new change fails `cargo test --lib architecture_rules`.

use std::path::{Path, PathBuf};

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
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
    assert!(!out.is_empty(), "no sources under src/{dir}");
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
                    hits.push(format!("src/{rel}:{n}: {bad}"));
                }
            }
        }
    }
    assert!(hits.is_empty(), "rule broken: {rule}\n{}", hits.join("\n"));
}

#[test]
fn model_knows_nothing_of_transport_files_on_a_site_or_the_service() {
    forbid(
        "model knows nothing of Zenoh, HTTP, the registry, the service or the client",
        "model",
        &[],
        &[
            "zenoh",
            "axum",
            "reqwest",
            "crate::serve",
            "crate::registry",
            "crate::client",
            "crate::proto",
            "crate::ros",
        ],
    );
}

#[test]
fn the_ros2_transport_enters_through_the_service() {
    forbid(
        "serve::ros2 is a transport: it reaches models only through Service (no model, batcher or site internals)",
        "serve/ros2",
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
        "serve/ros2/settings.rs",
        &[],
        &["zenoh", "super::super::service", "tokio"],
    );
}

#[test]
fn serve_sees_the_model_only_through_its_adapter() {
    forbid(
        "nothing in serve but serve/fusionloc.rs imports model beyond preprocess",
        "serve",
        &["serve/fusionloc.rs"],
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
        "serve/admin",
        // http.rs: the accept loop's hyper/tower `Service` adapter (the word,
        // not the relocalization service); it touches no lifecycle state.
        &["serve/admin/tests.rs", "serve/admin/http.rs"],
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
        "serve/service.rs",
        "serve/request.rs",
        "serve/site.rs",
        "serve/stats.rs",
        "serve/batcher.rs",
        "serve/fair.rs",
        "serve/outbox.rs",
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
        "serve/ros2",
        &[],
        &wire[..8],
    );
}

#[test]
fn config_and_batcher_depend_on_nothing_above_them() {
    forbid(
        "serve::config imports neither admin nor anything that runs",
        "serve/config.rs",
        &[],
        &["admin::", "super::service", "super::site"],
    );
    forbid(
        "the batcher knows no wire status and no site (no site <-> batcher cycle)",
        "serve/batcher.rs",
        &[],
        &["crate::proto", "super::site", "Status::"],
    );
}

#[test]
fn the_protocol_owns_keys_and_ids() {
    forbid(
        "client uses proto (keys, ids), never serve",
        "client",
        &[],
        &["crate::serve"],
    );
    forbid(
        "proto depends on sensor only",
        "proto",
        &[],
        &[
            "crate::serve",
            "crate::client",
            "crate::model",
            "crate::registry",
            "zenoh",
        ],
    );
    forbid(
        "one id validator: nobody else spells the id rule",
        "registry",
        &[],
        &["is_ascii_alphanumeric"],
    );
    forbid(
        "one id validator: nobody else spells the id rule",
        "serve",
        &[],
        &["is_ascii_alphanumeric"],
    );
}

#[test]
fn the_lower_layers_stay_lower() {
    forbid(
        "sensor is the bottom of the data path",
        "sensor",
        &[],
        &[
            "crate::model",
            "crate::serve",
            "crate::data",
            "crate::sim",
            "crate::train",
            "crate::proto",
            "crate::client",
            "crate::registry",
        ],
    );
    forbid(
        "registry knows no model, service or transport",
        "registry",
        &[],
        &["crate::model", "crate::serve", "zenoh", "axum"],
    );
    forbid(
        "sim is a library below training and serving",
        "sim",
        &[],
        &["crate::serve", "crate::train", "crate::client", "zenoh"],
    );
    forbid(
        "ros (ROS 2 messages, CDR, bags) sits on sensor only, shared by data, sim and transport",
        "ros",
        &[],
        &[
            "crate::model",
            "crate::serve",
            "crate::data",
            "crate::sim",
            "crate::train",
            "crate::client",
            "crate::registry",
            "zenoh",
        ],
    );
    forbid(
        "data knows no training, serving or transport",
        "data",
        &[],
        &["crate::train", "crate::serve", "crate::client", "zenoh"],
    );
}

#[test]
fn the_named_module_cycles_stay_broken() {
    forbid(
        "sim::site does not call back into sim::builtin",
        "sim/site.rs",
        &[],
        &["builtin::"],
    );
    forbid(
        "train::optim does not call back into train::checkpoint",
        "train/optim.rs",
        &[],
        &["checkpoint::"],
    );
    forbid(
        "serve::site is above serve::batcher",
        "serve/batcher.rs",
        &[],
        &["site::"],
    );
}

#[test]
fn which_inputs_a_model_reads_is_asked_of_its_config() {
    for dir in ["model", "serve", "train", "data", "cli", "sim", "client"] {
        forbid(
            "which inputs a model reads is answered by ModelConfig::inputs() alone",
            dir,
            &["model/config.rs"],
            &["uses_image(", "uses_scan("],
        );
    }
    forbid(
        "uses_image / uses_scan stay private to the config",
        "model/config.rs",
        &[],
        &["pub fn uses_image", "pub fn uses_scan"],
    );
}

#[test]
fn samples_are_prepared_only_through_the_input_spec() {
    for dir in ["serve", "train", "data", "cli", "sim", "client"] {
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
        "train",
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
    let known = [("data/mod.rs", "format")];
    for m in [
        "model/mod.rs",
        "data/mod.rs",
        "train/mod.rs",
        "sim/mod.rs",
        "client/mod.rs",
        "serve/mod.rs",
        "sensor/mod.rs",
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
                    hits.push(format!("src/{m}:{n}: {l}"));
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
