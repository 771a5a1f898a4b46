//! Every code has a page with the expected sections, its bad example emits
//! the code, and its fix emits neither the code nor any error (rustc's
//! `compile_fail,E0382` idea).

use arpc_compiler::diagnostics::{Code, Group};
use arpc_compiler::{FileLoader, check_file};

struct Missing;

impl FileLoader for Missing {
    fn load(&self, _from: &str, path: &str) -> Result<(String, String), String> {
        Err(format!("`{path}`: not found"))
    }
}

fn blocks(page: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur: Option<String> = None;
    for line in page.lines() {
        match (&mut cur, line.trim_start().starts_with("```")) {
            (None, true) if line.contains("arpseq") => cur = Some(String::new()),
            (Some(_), true) => out.extend(cur.take()),
            (Some(buf), false) => {
                buf.push_str(line);
                buf.push('\n');
            }
            _ => {}
        }
    }
    out
}

/// `arpc check` of an example; the page of `dataset-mismatch` checks its
/// examples against the store its text names (`--data`), as that page says.
fn diagnose(code: Code, text: &str) -> arpc_compiler::Checked {
    let mut c = check_file("example.arpseq", text, &Missing);
    if code == Code::DatasetMismatch
        && let Some(spec) = &c.spec
    {
        let store = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/store.zarr");
        c.diagnostics
            .extend(arpc_compiler::dataset::check_store(spec, &store));
    }
    c
}

#[test]
fn pages_prove_their_codes() {
    let mut problems = Vec::new();
    for code in Code::ALL {
        let info = code.info();
        let page = info.page;
        for heading in [
            "## What it does",
            "## Why is this bad?",
            "## Example",
            "Use instead:",
        ] {
            if !page.contains(heading) {
                problems.push(format!("{}: page lacks `{heading}`", info.code));
            }
        }
        if !page.starts_with(&format!("# {}: {}", info.code, info.name)) {
            problems.push(format!(
                "{}: page title must be `# {}: {}`",
                info.code, info.code, info.name
            ));
        }
        let b = blocks(page);
        let [bad, fix] = b.as_slice() else {
            problems.push(format!(
                "{}: page needs exactly two arpseq blocks, has {}",
                info.code,
                b.len()
            ));
            continue;
        };
        let c = diagnose(*code, bad);
        if !c.diagnostics.iter().any(|d| d.code == *code) {
            problems.push(format!(
                "{}: bad example does not emit it; got {:?}",
                info.code,
                c.diagnostics
                    .iter()
                    .map(|d| d.code.info().code)
                    .collect::<Vec<_>>()
            ));
        }
        let c = diagnose(*code, fix);
        let bad_fix: Vec<_> = c
            .diagnostics
            .iter()
            .filter(|d| d.code == *code || d.is_error())
            .map(|d| d.message.clone())
            .collect();
        if !bad_fix.is_empty() {
            problems.push(format!("{}: the fix still reports {bad_fix:?}", info.code));
        }
        if info.group == Group::Lint && !c.diagnostics.is_empty() {
            problems.push(format!(
                "{}: the fix of a lint must be clean, got {:?}",
                info.code, c.diagnostics
            ));
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}
