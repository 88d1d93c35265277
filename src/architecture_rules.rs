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
        ],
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
        &["serve/admin/tests.rs"],
        &[
            "crate::model",
            "Registry::",
            "registry::Registry;",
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
