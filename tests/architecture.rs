//! The crate's layering (`docs/architecture.md`): each top-level module of `src/` may import only the
//! modules listed for it below, so numerics never import the service or the command line, and I/O never
//! imports the numerics above it. This test reads every source file and fails on an import outside its
//! layer's list, naming the file, the line and the rule.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The crate's top-level modules and what each may import (besides itself).
const LAYERS: &[(&str, &[&str])] = &[
    ("util", &[]),
    ("io", &["util"]),
    ("instrument", &["util", "io"]),
    ("profile", &["util", "io", "instrument"]),
    ("localize", &["util", "io", "instrument", "profile"]),
    (
        "calibrate",
        &["util", "io", "instrument", "profile", "localize"],
    ),
    (
        "depthmap",
        &["util", "io", "instrument", "profile", "localize"],
    ),
    ("analysis", &["util", "io", "instrument", "profile"]),
    (
        "service",
        &[
            "util",
            "io",
            "instrument",
            "profile",
            "localize",
            "calibrate",
            "depthmap",
            "analysis",
        ],
    ),
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The code of one line with `//` comments removed (string literals are kept; a `//` inside a string ends
/// the scan early, which can only hide an import, never invent one).
fn code_of(line: &str) -> &str {
    match line.find("//") {
        Some(i) => &line[..i],
        None => line,
    }
}

/// Every `crate::NAME` (library) or `ckm::NAME` (binary) reference on a line of code.
fn references<'a>(code: &'a str, prefix: &str) -> Vec<&'a str> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(i) = rest.find(prefix) {
        let before = rest[..i].chars().next_back();
        let after = &rest[i + prefix.len()..];
        let name_len = after
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or(after.len());
        if !before.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_') && name_len > 0 {
            out.push(&after[..name_len]);
        }
        rest = &after[name_len..];
    }
    out
}

#[test]
fn every_module_imports_only_the_layers_below_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let layers: BTreeMap<&str, &[&str]> = LAYERS.iter().copied().collect();
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut violations = Vec::new();
    let mut seen_layers = std::collections::BTreeSet::new();
    for file in &files {
        let rel = file.strip_prefix(&src).expect("under src");
        let top = rel
            .components()
            .next()
            .and_then(|c| c.as_os_str().to_str())
            .expect("a path component");
        let top = top.strip_suffix(".rs").unwrap_or(top);
        if matches!(top, "lib" | "main" | "cli") {
            // lib.rs only declares the modules; the binary (main.rs, cli/) may use everything.
            continue;
        }
        let allowed = layers
            .get(top)
            .unwrap_or_else(|| panic!("src/{top} is not in LAYERS (tests/architecture.rs)"));
        seen_layers.insert(top.to_string());
        let text = std::fs::read_to_string(file).expect("readable source");
        for (n, line) in text.lines().enumerate() {
            for name in references(code_of(line), "crate::") {
                if name != top && !allowed.contains(&name) {
                    violations.push(format!(
                        "src/{}:{}: `{top}` imports `{name}` (allowed: {allowed:?})",
                        rel.display(),
                        n + 1
                    ));
                }
            }
        }
    }
    assert!(
        violations.is_empty(),
        "layering violations:\n{}",
        violations.join("\n")
    );
    // Every layer exists, so a renamed folder cannot silently escape the check.
    for (name, _) in LAYERS {
        assert!(
            seen_layers.contains(*name),
            "no src/{name}/ (rename LAYERS too)"
        );
    }
}

#[test]
fn command_line_and_http_crates_stay_in_their_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    for file in &files {
        let rel = file.strip_prefix(&src).expect("under src");
        if rel.starts_with("cli") || rel == Path::new("main.rs") {
            continue;
        }
        let text = std::fs::read_to_string(file).expect("readable source");
        for (n, line) in text.lines().enumerate() {
            let code = code_of(line);
            assert!(
                !code.contains("clap::") && !code.contains("indicatif::"),
                "src/{}:{}: command-line crates belong in src/cli",
                rel.display(),
                n + 1
            );
            if !rel.starts_with("service") {
                for http in ["axum::", "tokio::", "tower::", "tower_http::", "hyper::"] {
                    assert!(
                        !code.contains(http),
                        "src/{}:{}: `{http}` outside src/service (numerics know nothing of HTTP)",
                        rel.display(),
                        n + 1
                    );
                }
            }
        }
    }
}

#[test]
fn the_reference_parser_finds_imports() {
    assert_eq!(
        references("use crate::io::tiff; x = crate::util::f(ckm::a)", "crate::"),
        ["io", "util"]
    );
    assert_eq!(references("notcrate::io", "crate::"), Vec::<&str>::new());
    assert_eq!(code_of("let a = 1; // crate::service"), "let a = 1; ");
}
