//! UI tests: every `tests/ui/*.arpseq` file marks the diagnostics it must
//! produce with `//~ ARPxxxx` comments on the line where each one starts
//! (several codes may share a line). The test asserts exactly those codes on
//! exactly those lines, and snapshots the full rendered output (no colour,
//! 80 columns) so that messages, spans and help lines are reviewed.

mod common;

use arpc_compiler::diagnostics::Code;
use std::collections::BTreeSet;

fn expected(text: &str) -> BTreeSet<(usize, String)> {
    let mut out = BTreeSet::new();
    for (i, line) in text.lines().enumerate() {
        if let Some(pos) = line.find("//~") {
            for word in line[pos + 3..].split_whitespace() {
                if word.starts_with("ARP") {
                    out.insert((i + 1, word.to_string()));
                }
            }
        }
    }
    out
}

#[test]
fn ui() {
    let files = common::files("tests/ui", "arpseq");
    assert!(
        files.len() >= 36,
        "expected a UI test per code, found {} files",
        files.len()
    );
    let mut failures = Vec::new();
    for f in &files {
        let rel = common::rel(f);
        let checked = common::check_path(&rel);
        // Markers count in every file the check read (includes too).
        let mut want = BTreeSet::new();
        let mut actual = BTreeSet::new();
        for (i, src) in checked.sources.files().iter().enumerate() {
            for (line, code) in expected(&src.text) {
                want.insert((src.name.clone(), line, code));
            }
            for d in checked
                .diagnostics
                .iter()
                .filter(|d| d.primary.span.file.0 as usize == i)
            {
                actual.insert((
                    src.name.clone(),
                    checked.sources.line_col(d.primary.span).0,
                    d.code.info().code.to_string(),
                ));
            }
        }
        if actual != want {
            failures.push(format!(
                "{}:\n  expected {:?}\n  actual   {:?}\n{}",
                rel.display(),
                want,
                actual,
                common::rendered(&checked)
            ));
        }
        let name = rel
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        insta::with_settings!({ snapshot_path => "snapshots/ui", prepend_module_to_snapshot => false, omit_expression => true }, {
            insta::assert_snapshot!(name, common::rendered(&checked));
        });
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn every_code_has_a_ui_test() {
    let mut seen = BTreeSet::new();
    let mut all = common::files("tests/ui", "arpseq");
    all.extend(common::files("tests/ui/parts", "arpseq"));
    for f in all {
        let text = std::fs::read_to_string(&f).unwrap_or_default();
        seen.extend(expected(&text).into_iter().map(|(_, c)| c));
    }
    let missing: Vec<&str> = Code::ALL
        .iter()
        .map(|c| c.info().code)
        .filter(|c| !seen.contains(*c))
        .collect();
    assert!(missing.is_empty(), "codes without a UI test: {missing:?}");
}

/// One typo, one diagnostic: every word of every shipped spec (outside
/// comments) misspelt in turn, by a letter added at its end and by its last
/// letter dropped, gives at most one error. A misspelt declaration's uses, a
/// misspelt key's "missing" value, a misspelt derivation's shape errors, a
/// misspelt class's branch arm would each be a second. (A count that loses
/// a digit, `x16` to `x1`, is another valid count, whose true consequences
/// may be several: counts are only lengthened.)
#[test]
fn one_typo_gives_at_most_one_error() {
    let mut specs: Vec<std::path::PathBuf> = std::fs::read_dir("specs")
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    specs.retain(|p| p.extension().is_some_and(|x| x == "arpseq"));
    specs.sort();
    assert!(specs.len() >= 8, "{specs:?}");
    for path in &specs {
        let path = path.to_str().unwrap_or_default();
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let mut words = Vec::new();
        for (l0, line) in text.split_inclusive('\n').scan(0, |at, l| {
            let start = *at;
            *at += l.len();
            Some((start, l))
        }) {
            let code = line.split("//").next().unwrap_or("");
            // each word's bytes (a name: a letter or `_`, then more)
            let mut start = None;
            for (i, c) in code.char_indices().chain([(code.len(), ' ')]) {
                let word_char = c.is_ascii_alphanumeric() || c == '_';
                match start {
                    Some(s) if !word_char => {
                        words.push((l0 + s, l0 + i));
                        start = None;
                    }
                    None if word_char && !c.is_ascii_digit() => start = Some(i),
                    _ => {}
                }
            }
        }
        assert!(words.len() > 80, "{path}: {} words", words.len());
        for (begin, end) in words {
            let word = &text[begin..end];
            let count = word.len() > 1 && word[1..].bytes().all(|b| b.is_ascii_digit());
            let mut typos = vec![(
                "a `q` added to",
                format!("{}q{}", &text[..end], &text[end..]),
            )];
            if !count && word.len() > 1 {
                let dropped = format!("{}{}", &text[..end - 1], &text[end..]);
                typos.push(("the last letter dropped from", dropped));
            }
            for (what, mutated) in typos {
                let checked = arpc_compiler::check_file(path, &mutated, &arpc_compiler::FsLoader);
                let errors = checked.error_messages();
                let line = text[..end].lines().count();
                assert!(
                    errors.len() <= 1,
                    "{path}:{line}: {what} `{word}` gives {errors:?}"
                );
            }
        }
    }
}
