//! Helpers shared by the integration tests.
#![allow(dead_code, reason = "each test binary uses a subset")]

use arpc_compiler::diagnostics::{RenderOptions, render_human};
use arpc_compiler::{Checked, check_file};
use std::path::{Path, PathBuf};

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Files with this extension under `dir` (relative to the root), sorted.
pub fn files(dir: &str, ext: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root().join(dir))
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == ext))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Checks a file by its path relative to the root (the name diagnostics show).
pub fn check_path(rel: &Path) -> Checked {
    let text = std::fs::read_to_string(root().join(rel)).unwrap_or_default();
    // Includes resolve against the real location; names stay relative.
    let shown = rel.to_string_lossy().replace('\\', "/");
    let mut checked = check_file(&shown, &text, &RootLoader);
    // `// check --data STORE` on a line of its own: also checked against
    // that store (relative to the root), as `arpc check --data` does
    let store = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("// check --data "));
    if let (Some(store), Some(spec)) = (store, &checked.spec) {
        let found = arpc_compiler::dataset::check_store(spec, Path::new(store.trim()));
        checked.diagnostics.extend(found);
    }
    checked
}

struct RootLoader;

impl arpc_compiler::FileLoader for RootLoader {
    fn load(&self, from: &str, path: &str) -> Result<(String, String), String> {
        let base = Path::new(from)
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let rel = base.join(path);
        let name = rel.to_string_lossy().replace('\\', "/");
        std::fs::read_to_string(root().join(&rel))
            .map(|t| (name, t))
            .map_err(|e| e.kind().to_string())
    }
}

/// The deterministic rendering the snapshots pin.
pub fn rendered(c: &Checked) -> String {
    render_human(&c.diagnostics, &c.sources, RenderOptions::default())
}

/// Relative path of an absolute path under the root.
pub fn rel(p: &Path) -> PathBuf {
    p.strip_prefix(root())
        .map(Path::to_path_buf)
        .unwrap_or_else(|_| p.to_path_buf())
}
