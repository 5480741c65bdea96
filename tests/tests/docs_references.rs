//! The documentation names files and tests of the repository: `runtime/src/pipeline.rs`,
//! `cargo test --test yaw_average`, `pty_serve_stopped_by_a_signal_...` (a test named by its
//! start). Each such name in an inline code span of the README, `docs/*.md` and the model's
//! training report must still exist, so that a renamed file or test does not leave the reader a
//! dead reference. Paths that commands write (`out/`, `benches/jetson/`, the export's cache) are
//! outputs, not references.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};

use mosaic_tests::repo_root;

/// Top-level folders of the repository whose paths the documents refer to.
const TOPS: &[&str] = &[
    "benches",
    "capi",
    "data",
    "docs",
    "export",
    "firmware-host",
    "fuzz",
    "models",
    "runtime",
    "scripts",
    "sched",
    "tests",
];
/// Prefixes of paths that commands write: outputs, not references.
const OUTPUTS: &[&str] = &["benches/jetson/", "export/.cache/"];

/// The documents checked.
fn documents(root: &Path) -> Vec<PathBuf> {
    let mut docs = vec![root.join("README.md"), root.join("models/mosaic-v1/training_report.md")];
    let mut more: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    more.sort();
    docs.extend(more);
    docs
}

/// The inline code spans of a Markdown text (fenced blocks left out).
fn inline_code(text: &str) -> Vec<String> {
    let mut prose = String::new();
    let mut fenced = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
        } else if !fenced {
            prose.push_str(line);
            prose.push('\n');
        }
    }
    prose.split('`').skip(1).step_by(2).map(|s| s.replace('\n', " ")).collect()
}

/// The words of a span that are repository paths: `TOP/...`, without placeholders.
fn repo_paths(span: &str) -> Vec<String> {
    span.split_whitespace()
        .map(|w| w.trim_matches(|c: char| matches!(c, ',' | ';' | ':' | '(' | ')' | '"' | '\'')))
        .filter(|w| !w.contains(['<', '>', '*', '{', '}', '$', '[', ']', '=']))
        .filter(|w| w.split('/').next().is_some_and(|top| TOPS.contains(&top)) && w.contains('/'))
        .filter(|w| !OUTPUTS.iter().any(|o| w.starts_with(o)))
        .map(str::to_string)
        .collect()
}

/// The tests a span names by their start (`name_...`).
fn test_prefixes(span: &str) -> Vec<String> {
    span.split_whitespace()
        .filter_map(|w| w.strip_suffix("_..."))
        .filter(|w| !w.is_empty() && w.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_'))
        .map(str::to_string)
        .collect()
}

/// The test targets a span names with `--test NAME`.
fn test_targets(span: &str) -> Vec<String> {
    let words: Vec<&str> = span.split_whitespace().collect();
    words.windows(2).filter(|w| w[0] == "--test").map(|w| w[1].to_string()).collect()
}

/// Every `.rs` and `.py` file under the repository's source folders.
fn sources(root: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else { return };
        for e in entries {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            if p.is_dir() {
                if !name.starts_with('.') && name != "target" && name != "__pycache__" {
                    walk(&p, out);
                }
            } else if name.ends_with(".rs") || name.ends_with(".py") {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    for top in TOPS {
        walk(&root.join(top), &mut out);
    }
    out
}

#[test]
fn files_and_tests_named_in_the_documents_exist() {
    let root = repo_root();
    let code: Vec<String> = sources(&root).iter().map(|p| std::fs::read_to_string(p).unwrap_or_default()).collect();
    let defines = |name: &str| {
        let (rs, py) = (format!("fn {name}"), format!("def {name}"));
        code.iter().any(|text| text.contains(&rs) || text.contains(&py))
    };
    let is_target = |name: &str| {
        ["runtime", "firmware-host", "capi", "tests", "benches"]
            .iter()
            .any(|c| root.join(c).join("tests").join(format!("{name}.rs")).exists())
    };
    let (mut checked, mut dead) = (0usize, Vec::new());
    for doc in documents(&root) {
        let text = std::fs::read_to_string(&doc).unwrap_or_else(|e| panic!("{}: {e}", doc.display()));
        let shown = doc.strip_prefix(&root).unwrap_or(&doc).display().to_string();
        for span in inline_code(&text) {
            for p in repo_paths(&span) {
                checked += 1;
                if !root.join(p.trim_end_matches('/')).exists() {
                    dead.push(format!("{shown}: file `{p}`"));
                }
            }
            for t in test_prefixes(&span) {
                checked += 1;
                if !defines(&t) {
                    dead.push(format!("{shown}: test `{t}_...`"));
                }
            }
            for t in test_targets(&span) {
                checked += 1;
                if !is_target(&t) {
                    dead.push(format!("{shown}: test target `--test {t}`"));
                }
            }
        }
    }
    eprintln!("{checked} references checked");
    // The documents do refer to files and tests: a parser that found none would pass anything.
    assert!(checked > 50, "only {checked} references found");
    assert!(dead.is_empty(), "{} dead references:\n{}", dead.len(), dead.join("\n"));
}

#[test]
fn the_parsers_find_paths_tests_and_targets() {
    let spans = inline_code("see `runtime/src/pipeline.rs`,\n```sh\n`not/this`\n```\n`cargo test pty_serve_x_...`");
    assert_eq!(spans, ["runtime/src/pipeline.rs", "cargo test pty_serve_x_..."]);
    assert_eq!(
        repo_paths("--out out/demo DIR/imu.csv data/eval/<seq> export/.cache/w docs/jetson.md,"),
        ["docs/jetson.md"]
    );
    assert_eq!(test_prefixes("cargo test pty_serve_x_..."), ["pty_serve_x"]);
    assert_eq!(test_targets("cargo test -p a --test yaw_average --test b"), ["yaw_average", "b"]);
}
