//! Links Debian's Chipmunk2D 7.0.3 (`libchipmunk-dev`), the engine version that
//! pymunk 6.11 (and so gym-pusht 0.1.8) bundles. `CHIPMUNK_LIB_DIR` overrides
//! the search.

use std::path::{Path, PathBuf};

#[allow(
    clippy::print_stderr,
    reason = "a build script reports its errors on stderr"
)]
fn main() {
    println!("cargo:rerun-if-env-changed=CHIPMUNK_LIB_DIR");
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Some(dir) = std::env::var_os("CHIPMUNK_LIB_DIR") {
        dirs.push(PathBuf::from(dir));
    }
    for dir in [
        "/usr/lib/x86_64-linux-gnu",
        "/usr/lib/aarch64-linux-gnu",
        "/usr/lib64",
        "/usr/lib",
        "/usr/local/lib",
        "/opt/homebrew/lib",
    ] {
        dirs.push(PathBuf::from(dir));
    }
    let found = dirs.iter().find(|dir| has_chipmunk(dir));
    match found {
        Some(dir) => {
            println!("cargo:rustc-link-search=native={}", dir.display());
            println!("cargo:rustc-link-lib=dylib=chipmunk");
        }
        None => {
            eprintln!(
                "error: the Chipmunk2D 7.0.3 library was not found (searched {}).\n\
                 help: install it with `apt-get install libchipmunk-dev` (Debian/Ubuntu), \
                 or set CHIPMUNK_LIB_DIR to the folder holding libchipmunk.so",
                dirs.iter()
                    .map(|d| d.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            std::process::exit(1);
        }
    }
}

fn has_chipmunk(dir: &Path) -> bool {
    ["libchipmunk.so", "libchipmunk.dylib", "libchipmunk.a"]
        .iter()
        .any(|name| dir.join(name).exists())
}
