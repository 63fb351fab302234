//! ARCHITECTURE.md's "Paper equations → code" table must name code that exists: every row's
//! Code cell is `` `crate_dir/src/file.rs` `fn_name` ``, and that file must define that function.

use std::path::{Path, PathBuf};

const SECTION: &str = "## Paper equations → code";

fn repo_root() -> PathBuf {
    // This test belongs to the cli package; the workspace root is its parent.
    let cli = Path::new(env!("CARGO_MANIFEST_DIR"));
    cli.parent().expect("cli/ has a parent").to_path_buf()
}

/// Splits a Markdown table row into its cells, keeping `\|` (an escaped pipe) inside a cell.
fn cells(row: &str) -> Vec<String> {
    let inner = row.trim().trim_start_matches('|').trim_end_matches('|');
    let mut out = vec![String::new()];
    let mut chars = inner.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\\' if chars.peek() == Some(&'|') => {
                chars.next();
                out.last_mut().expect("one cell at least").push('|');
            }
            '|' => out.push(String::new()),
            _ => out.last_mut().expect("one cell at least").push(c),
        }
    }
    out.into_iter().map(|c| c.trim().to_string()).collect()
}

/// The contents of the back-quoted spans of a cell, in order.
fn code_spans(cell: &str) -> Vec<&str> {
    cell.split('`')
        .enumerate()
        .filter(|(i, _)| i % 2 == 1)
        .map(|(_, s)| s)
        .collect()
}

/// One row's (path, function) pair, or why the Code cell is malformed.
fn parse_code_cell(cell: &str) -> Result<(String, String), String> {
    let spans = code_spans(cell);
    let [path, name] = spans.as_slice() else {
        return Err(format!(
            "expected `path` `fn_name`, found {} code spans",
            spans.len()
        ));
    };
    let mut parts = path.split('/');
    let well_formed = matches!(
        (parts.next(), parts.next()),
        (Some(krate), Some("src")) if !krate.is_empty()
    ) && path.ends_with(".rs")
        && !path.contains("..");
    if !well_formed {
        return Err(format!("{path:?} is not crate_dir/src/…/file.rs"));
    }
    let ident = !name.is_empty()
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        && !name.starts_with(|c: char| c.is_ascii_digit());
    if !ident {
        return Err(format!("{name:?} is not a function name"));
    }
    Ok((path.to_string(), name.to_string()))
}

/// Whether `source` defines `fn name` (any visibility, `const`/`unsafe`, generics) outside a
/// line comment.
fn defines_fn(source: &str, name: &str) -> bool {
    let needle = format!("fn {name}");
    source.lines().any(|line| {
        let code = line.split("//").next().unwrap_or("");
        code.match_indices(&needle).any(|(at, _)| {
            let before_ok = code[..at]
                .chars()
                .next_back()
                .is_none_or(|c| c.is_whitespace() || c == '(' || c == '{');
            let after = code[at + needle.len()..].chars().next();
            before_ok && matches!(after, Some('(') | Some('<') | None)
        })
    })
}

/// Whether a table line is the `|---|---|` row under the header.
fn is_separator(line: &str) -> bool {
    line.chars().all(|c| "-:| ".contains(c))
}

/// The data rows of the table: (line number, cells).
fn table_rows(architecture: &str) -> Vec<(usize, Vec<String>)> {
    let mut lines = architecture.lines().enumerate();
    assert!(
        lines.by_ref().any(|(_, l)| l.trim() == SECTION),
        "ARCHITECTURE.md has no {SECTION:?} section"
    );
    lines
        .take_while(|(_, l)| !l.starts_with("## "))
        .filter(|(_, l)| l.trim_start().starts_with('|'))
        .skip(1) // header row
        .filter(|(_, l)| !is_separator(l))
        .map(|(i, l)| (i + 1, cells(l)))
        .collect()
}

#[test]
fn every_function_of_the_equation_table_exists() {
    let root = repo_root();
    let architecture =
        std::fs::read_to_string(root.join("ARCHITECTURE.md")).expect("ARCHITECTURE.md reads");
    let rows = table_rows(&architecture);
    // The table covers the memory module, the networks, the rewards, GAE, TRPO and the
    // evaluation; far fewer rows means the parse went wrong, not that the table is done.
    assert!(rows.len() >= 30, "only {} rows parsed", rows.len());
    let mut problems = Vec::new();
    for (line, row) in &rows {
        if row.len() != 4 {
            problems.push(format!("line {line}: {} cells, expected 4", row.len()));
            continue;
        }
        let (path, name) = match parse_code_cell(&row[2]) {
            Ok(pair) => pair,
            Err(e) => {
                problems.push(format!("line {line}: {e}"));
                continue;
            }
        };
        match std::fs::read_to_string(root.join(&path)) {
            Ok(source) if defines_fn(&source, &name) => {}
            Ok(_) => problems.push(format!("line {line}: {path} defines no `fn {name}`")),
            Err(e) => problems.push(format!("line {line}: {path}: {e}")),
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_checker_accepts_real_definitions_and_refuses_lookalikes() {
    let src = "pub fn plain(x: f64) {}\n\
               pub(crate) fn scoped() {}\n\
               fn generic<T: Real>(t: T) {}\n\
               // fn commented(x: u8) {}\n\
               fn plainer() {}\n\
               let s = \"call(fn_ptr)\";\n";
    for name in ["plain", "scoped", "generic", "plainer"] {
        assert!(defines_fn(src, name), "{name}");
    }
    for name in ["commented", "plai", "ptr", "missing"] {
        assert!(!defines_fn(src, name), "{name}");
    }
    assert_eq!(
        parse_code_cell("`model/src/memory.rs` `slot_read`"),
        Ok(("model/src/memory.rs".into(), "slot_read".into()))
    );
    assert!(parse_code_cell("`model/src/memory.rs`").is_err());
    assert!(parse_code_cell("`memory.rs` `slot_read`").is_err());
    assert!(parse_code_cell("`model/src/../../x.rs` `f`").is_err());
    assert!(parse_code_cell("`model/src/memory.rs` `Type::method`").is_err());
    assert_eq!(
        cells("| `log Q(c \\| s)` | b | `x/src/y.rs` `z` | |"),
        vec!["`log Q(c | s)`", "b", "`x/src/y.rs` `z`", ""]
    );
}
