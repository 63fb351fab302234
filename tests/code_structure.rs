//! The code's shape, checked: ARCHITECTURE.md states these as invariants and a refactor must not
//! quietly undo them.
//! - No file-level import cycles inside any crate (a file's edges are its `crate::…`,
//!   `super::…` and child-module paths outside `#[cfg(test)]`).
//! - The non-neural baselines are a registry: outside `model/src/baselines/` no product code
//!   names one of them, so adding a baseline is its file, its registry line and (for the
//!   report) its method row.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn repo_root() -> PathBuf {
    // This test belongs to the cli package; the workspace root is its parent.
    let cli = Path::new(env!("CARGO_MANIFEST_DIR"));
    cli.parent().expect("cli/ has a parent").to_path_buf()
}

/// The workspace's crates: directories with a `src/lib.rs` or `src/main.rs`.
fn crate_dirs() -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(repo_root())
        .expect("the repository root")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("src/lib.rs").is_file() || p.join("src/main.rs").is_file())
        .collect();
    out.sort();
    out
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir)
        .expect("a source directory")
        .flatten()
    {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The file's text up to its unit tests (by this project's convention they come last), with
/// `//` comments removed.
fn product_code(path: &Path) -> String {
    let text = std::fs::read_to_string(path).expect("a source file");
    let text = text.split("#[cfg(test)]\nmod ").next().unwrap_or("");
    text.lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Module path of a file under `src` (`["a", "b"]` for `src/a/b.rs` or `src/a/b/mod.rs`).
fn module_path(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).expect("under src");
    let mut parts: Vec<String> = rel
        .iter()
        .map(|c| c.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    if matches!(
        parts.last().map(String::as_str),
        Some("lib" | "main" | "mod")
    ) {
        parts.pop();
    }
    parts
}

/// Every `a::b::c` path starting at `at` in `code` (identifiers and `::` only).
fn paths_after<'a>(code: &'a str, prefix: &str) -> Vec<Vec<&'a str>> {
    let mut out = Vec::new();
    let bytes = code.as_bytes();
    let mut from = 0;
    while let Some(i) = code[from..].find(prefix) {
        let start = from + i;
        from = start + prefix.len();
        let before = start.checked_sub(1).map(|k| bytes[k]);
        if before.is_some_and(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b':') {
            continue;
        }
        let rest = &code[from..];
        let end = rest
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':'))
            .unwrap_or(rest.len());
        let segs: Vec<&str> = rest[..end].split("::").filter(|s| !s.is_empty()).collect();
        out.push(segs);
        // `use crate::{a, b::c}`: each name in the group.
        if rest[end..].starts_with('{') {
            let group = &rest[end + 1..rest[end..].find('}').map_or(rest.len(), |k| end + k)];
            for item in group.split(',') {
                let item = item.trim();
                let mut segs: Vec<&str> =
                    rest[..end].split("::").filter(|s| !s.is_empty()).collect();
                segs.extend(item.split("::").map(str::trim).filter(|s| !s.is_empty()));
                out.push(segs);
            }
        }
    }
    out
}

/// The longest module of `modules` that `path` starts with.
fn resolve(modules: &BTreeSet<Vec<String>>, path: &[String]) -> Option<Vec<String>> {
    (1..=path.len())
        .rev()
        .map(|n| path[..n].to_vec())
        .find(|p| modules.contains(p))
}

/// File-level import graph of one crate: module path → modules it refers to.
fn import_graph(src: &Path) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeSet<Vec<String>> = files.iter().map(|f| module_path(src, f)).collect();
    let mut graph = BTreeMap::new();
    for f in &files {
        let me = module_path(src, f);
        let code = product_code(f);
        let mut edges = BTreeSet::new();
        let mut add = |target: Vec<String>| {
            if let Some(m) = resolve(&modules, &target)
                && m != me
                && !m.is_empty()
            {
                edges.insert(m);
            }
        };
        for segs in paths_after(&code, "crate::") {
            add(segs.iter().map(|s| s.to_string()).collect());
        }
        for segs in paths_after(&code, "super::") {
            let mut base = me.clone();
            base.pop();
            let mut rest = segs.as_slice();
            while rest.first() == Some(&"super") {
                base.pop();
                rest = &rest[1..];
            }
            base.extend(rest.iter().map(|s| s.to_string()));
            add(base);
        }
        // A child module used by its bare name (`child::Item`).
        for m in modules
            .iter()
            .filter(|m| m.len() == me.len() + 1 && m.starts_with(&me))
        {
            let name = m.last().expect("a child has a name");
            let used = !paths_after(&code, &format!("{name}::")).is_empty();
            if used {
                add(m.clone());
            }
        }
        graph.insert(me, edges);
    }
    graph
}

/// A cycle through `start`, if there is one.
fn cycle_from(
    graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
    start: &Vec<String>,
) -> Option<Vec<Vec<String>>> {
    let mut stack = vec![(start.clone(), vec![start.clone()])];
    let mut seen = BTreeSet::new();
    while let Some((node, trail)) = stack.pop() {
        for next in graph.get(&node).into_iter().flatten() {
            if next == start {
                return Some(trail.clone());
            }
            if seen.insert(next.clone()) {
                let mut t = trail.clone();
                t.push(next.clone());
                stack.push((next.clone(), t));
            }
        }
    }
    None
}

#[test]
fn no_crate_has_a_file_level_import_cycle() {
    let mut cycles = Vec::new();
    for dir in crate_dirs() {
        let graph = import_graph(&dir.join("src"));
        assert!(!graph.is_empty(), "{} has no sources", dir.display());
        for start in graph.keys().filter(|m| !m.is_empty()) {
            if let Some(c) = cycle_from(&graph, start) {
                let names: Vec<String> = c.iter().map(|m| m.join("::")).collect();
                cycles.push(format!("{}: {}", dir.display(), names.join(" → ")));
            }
        }
    }
    assert!(cycles.is_empty(), "import cycles:\n{}", cycles.join("\n"));
}

#[test]
fn the_import_graph_sees_the_edges_it_must() {
    // The check above is only as good as its edges: a known child → sibling and parent → child
    // pair of the baseline registry must be found.
    let graph = import_graph(&repo_root().join("model/src"));
    let m = |s: &str| s.split("::").map(str::to_string).collect::<Vec<_>>();
    let of = |s: &str| graph.get(&m(s)).cloned().unwrap_or_default();
    assert!(
        of("baselines").contains(&m("baselines::static_gaussian")),
        "{graph:?}"
    );
    assert!(of("baselines::static_gaussian").contains(&m("baselines::spec")));
    assert!(of("baselines::static_gaussian").contains(&m("snapshot")));
    // And a planted cycle is reported.
    let mut planted = graph.clone();
    planted
        .entry(m("snapshot"))
        .or_default()
        .insert(m("baselines::static_gaussian"));
    assert!(cycle_from(&planted, &m("snapshot")).is_some());
}

#[test]
fn no_product_code_outside_the_registry_names_a_baseline() {
    let root = repo_root();
    let registry = root.join("model/src/baselines");
    let registry_file = root.join("model/src/baselines.rs");
    // The paper's two baselines have named constants beside the other methods of `Algo`.
    let named_methods = root.join("learner/src/config.rs");
    let names = [
        "StaticGaussian",
        "MixtureRegression",
        "KIND_SG",
        "KIND_MR",
        "static_gaussian::",
        "mixture::",
    ];
    let mut found = Vec::new();
    for dir in crate_dirs() {
        let mut files = Vec::new();
        rust_files(&dir.join("src"), &mut files);
        for f in files {
            if f.starts_with(&registry) || f == registry_file || f == named_methods {
                continue;
            }
            let code = product_code(&f);
            for n in names {
                if code.contains(n) {
                    found.push(format!("{} names {n}", f.display()));
                }
            }
        }
    }
    assert!(found.is_empty(), "{}", found.join("\n"));
}

#[test]
fn the_learner_knows_nothing_of_grpc() {
    // The training code is driven through its RolloutSource; transport lives in the service
    // crate. A dependency on any of these would let gRPC types leak into the algorithms.
    let manifest = std::fs::read_to_string(repo_root().join("learner/Cargo.toml"))
        .expect("learner/Cargo.toml");
    let deps: Vec<&str> = manifest
        .lines()
        .skip_while(|l| l.trim() != "[dependencies]")
        .skip(1)
        .take_while(|l| !l.starts_with("[dev-dependencies]"))
        .filter_map(|l| l.split(['.', ' ', '=']).next())
        .filter(|n| !n.is_empty() && !n.starts_with('#') && !n.starts_with('['))
        .collect();
    assert!(deps.contains(&"magail-model"), "parsed {deps:?}");
    for banned in [
        "tokio",
        "tokio-stream",
        "tonic",
        "prost",
        "magail-proto",
        "magail-client",
    ] {
        assert!(
            !deps.contains(&banned),
            "the learner depends on {banned}: {deps:?}"
        );
    }
}

#[test]
fn the_worked_example_adds_a_baseline_in_three_files_and_still_applies() {
    // docs/examples/adding-a-baseline.patch is the ridge-regression baseline of ARCHITECTURE.md
    // ("Adding a baseline"): its file, its registry line, its report row. If the registry's
    // shape changes, the example must be redone rather than silently go stale.
    let root = repo_root();
    let patch = root.join("docs/examples/adding-a-baseline.patch");
    let text = std::fs::read_to_string(&patch).expect("the worked example");
    let files: Vec<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("diff --git a/"))
        .collect();
    assert_eq!(files.len(), 3, "{files:?}");
    let out = std::process::Command::new("git")
        .args(["apply", "--check"])
        .arg(&patch)
        .current_dir(&root)
        .output()
        .expect("git runs (the tests need it to check the worked example)");
    assert!(
        out.status.success(),
        "the worked example no longer applies:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
