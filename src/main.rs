//! `arpc`: the command-line front of the arpc compiler.
//!
//! This binary is the only place that prints. Exit codes: 0 success, 1 the
//! input has errors (or `fmt --check` found unformatted files), 2 the command
//! could not run (unreadable file, bad arguments).

#![allow(
    clippy::print_stdout,
    clippy::print_stderr,
    reason = "the binary is where printing belongs"
)]

use arpc_compiler::diagnostics::{CODES, Code, Group, RenderOptions, render_human, to_json};
use arpc_compiler::{FsLoader, check_file};
use clap::{Parser, Subcommand, ValueEnum};

mod canvas;
mod masks_png;
#[cfg(feature = "runtime")]
mod plot;
#[cfg(feature = "runtime")]
mod run;
#[cfg(feature = "runtime")]
mod video;
use std::io::IsTerminal;
use std::process::ExitCode;

/// The system allocator, counting while `arpc train` measures what a
/// training sample needs in memory (`arpc_runtime::allocator::watch`).
#[cfg(feature = "runtime")]
#[global_allocator]
static ALLOCATOR: arpc_runtime::allocator::Counting = arpc_runtime::allocator::Counting;

#[derive(Parser)]
#[command(
    name = "arpc",
    version,
    about = "Compiler for autoregressive robot policies (.arpseq specs)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Human,
    Json,
}

#[derive(Clone, Copy, ValueEnum)]
enum Color {
    Auto,
    Always,
    Never,
}

#[derive(Clone, Copy, ValueEnum)]
enum Emit {
    Layout,
    Masks,
    Heads,
    Schedule,
    Cost,
}

#[derive(Subcommand)]
enum Command {
    /// Check specs and print every diagnostic (exit 1 on errors).
    Check {
        /// Spec files, or folders of them.
        #[arg(required = true)]
        files: Vec<String>,
        /// Output format.
        #[arg(long, value_enum, default_value = "human")]
        format: Format,
        /// Colour in human output.
        #[arg(long, value_enum, default_value = "auto")]
        color: Color,
        /// Treat warnings as errors.
        #[arg(long)]
        deny_warnings: bool,
        /// Also check each spec's `dataset` block against this replay
        /// buffer (its zarr metadata and chunk files: fields, per-step
        /// shapes, row counts, element types, codecs, missing chunks), and
        /// the values of every field that declares `limits` against them,
        /// before any training.
        #[arg(long, value_name = "STORE")]
        data: Option<String>,
    },
    /// Rewrite specs in the canonical layout (comments kept).
    Fmt {
        /// Spec files, or folders of them.
        #[arg(required = true)]
        files: Vec<String>,
        /// Do not write; exit 1 if a file is not formatted.
        #[arg(long)]
        check: bool,
    },
    /// Lower a spec to the CCT IR (JSON with a schema version).
    Compile {
        /// Spec file.
        file: String,
        /// Write the IR JSON here (default: print it).
        #[arg(short, long)]
        output: Option<String>,
        /// Print one part readably instead of the JSON.
        #[arg(long, value_enum)]
        emit: Option<Emit>,
    },
    /// Draw the attention masks as text grids.
    Masks {
        /// Spec file.
        file: String,
        /// Only the programs of this branch choice or stage (`command=reach` or `reach`, `act`).
        #[arg(long)]
        branch: Option<String>,
        /// Also draw the masks as a PNG image at this path.
        #[arg(long)]
        png: Option<String>,
    },
    /// Train a spec's policy (its first program, if it branches) on a Diffusion Policy replay buffer
    /// (progress bar, checkpoints, metrics, loss curve).
    #[cfg(feature = "runtime")]
    Train(run::TrainArgs),
    /// Evaluate a checkpoint closed loop in Push-T: success rate and mean max coverage.
    #[cfg(feature = "runtime")]
    Eval(run::EvalArgs),
    /// Score demonstrations: the likelihood of their windows under a checkpoint.
    #[cfg(feature = "runtime")]
    Score(run::ScoreArgs),
    /// Serve a checkpoint: observations in, decoded actions out, one JSON line each way
    /// (stdin and stdout, or TCP with `--listen`), for a robot's control loop.
    #[cfg(feature = "runtime")]
    Serve(run::ServeArgs),
    /// Describe a checkpoint: its spec, model, what it reads and generates, its normalisation
    /// statistics and how it was trained.
    #[cfg(feature = "runtime")]
    Info(run::InfoArgs),
    /// Summarise a replay buffer: its episodes, and every field's per-step shape and statistics.
    #[cfg(feature = "runtime")]
    Data(run::DataArgs),
    /// Time a checkpoint's decisions on this machine, as `arpc serve` answers them (or a spec's
    /// generation, before training), and with `--rate` that latency in control steps against
    /// what the spec's chunks allow.
    #[cfg(feature = "runtime")]
    Latency(run::LatencyArgs),
    /// The main job: train the state-variant Push-T policy for a few minutes, then evaluate it.
    #[cfg(feature = "runtime")]
    Demo(run::DemoArgs),
    /// Print the page of a diagnostic code (`ARP1101` or its name).
    Explain {
        /// The code or name; omit with `--list`.
        code: Option<String>,
        /// List every code.
        #[arg(long)]
        list: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    #[cfg(feature = "runtime")]
    if matches!(cli.command, Command::Train(_) | Command::Demo(_)) {
        // training's big tensors stay in the heap instead of fresh mmaps
        // (a third of a step's time otherwise); on failure, train untuned
        let _ = arpc_runtime::allocator::reexec_with_tuned_malloc();
    }
    match cli.command {
        Command::Check {
            files,
            format,
            color,
            deny_warnings,
            data,
        } => check(&files, format, color, deny_warnings, data.as_deref()),
        Command::Fmt { files, check } => fmt(&files, check),
        Command::Explain { code, list } => explain(code.as_deref(), list),
        Command::Compile { file, output, emit } => {
            compile(&file, output.as_deref(), emit, None, None)
        }
        #[cfg(feature = "runtime")]
        Command::Train(args) => match lowered(&args.spec) {
            Ok(ir) => run::train(&args, &ir),
            Err(code) => code,
        },
        #[cfg(feature = "runtime")]
        Command::Eval(args) => run::eval(&args),
        #[cfg(feature = "runtime")]
        Command::Score(args) => run::score(&args),
        #[cfg(feature = "runtime")]
        Command::Demo(args) => run::demo(&args),
        #[cfg(feature = "runtime")]
        Command::Serve(args) => run::serve(&args),
        #[cfg(feature = "runtime")]
        Command::Info(args) => run::info(&args),
        #[cfg(feature = "runtime")]
        Command::Data(args) => run::data(&args),
        #[cfg(feature = "runtime")]
        Command::Latency(args) => {
            if args.target.ends_with(".arpseq") {
                match lowered(&args.target) {
                    Ok(ir) => run::latency(&args, Some(ir)),
                    Err(code) => code,
                }
            } else {
                run::latency(&args, None)
            }
        }
        Command::Masks { file, branch, png } => compile(
            &file,
            None,
            Some(Emit::Masks),
            branch.as_deref(),
            png.as_deref(),
        ),
    }
}

fn read(path: &str) -> Result<String, ExitCode> {
    arpc_compiler::read_spec_text(std::path::Path::new(path)).map_err(|e| {
        eprintln!("error: cannot read `{path}`: {e}");
        ExitCode::from(2)
    })
}

/// The files named, each folder replaced by the `.arpseq` files under it
/// (sorted; hidden entries skipped); `true` marks a file found in a folder.
/// A folder that cannot be listed stays as named, for `read` to report;
/// one that holds no spec is warned about.
fn spec_files(args: &[String]) -> Vec<(String, bool)> {
    fn walk(dir: &std::path::Path, depth: usize, out: &mut Vec<(String, bool)>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            out.push((dir.to_string_lossy().into_owned(), false));
            return;
        };
        let mut paths: Vec<std::path::PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                !p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with('.'))
            })
            .collect();
        paths.sort();
        for p in paths {
            if p.is_dir() {
                // a bound against symbolic-link cycles
                if depth < 32 {
                    walk(&p, depth + 1, out);
                }
            } else if p.extension().is_some_and(|e| e == "arpseq") {
                out.push((p.to_string_lossy().into_owned(), true));
            }
        }
    }
    let mut out = Vec::new();
    for a in args {
        if std::path::Path::new(a).is_dir() {
            let before = out.len();
            walk(std::path::Path::new(a), 0, &mut out);
            if out.len() == before {
                // a folder named by mistake (or a wrong one) is not a pass
                // that checked nothing in silence
                eprintln!("warning: no `.arpseq` files under `{a}`");
            }
        } else {
            out.push((a.clone(), false));
        }
    }
    out
}

fn check(
    files: &[String],
    format: Format,
    color: Color,
    deny_warnings: bool,
    data: Option<&str>,
) -> ExitCode {
    let color = match color {
        Color::Always => true,
        Color::Never => false,
        Color::Auto => std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none(),
    };
    let opts = RenderOptions {
        width: terminal_width(),
        color,
    };
    let mut failed = false;
    // an unreadable file is named and the others are still checked
    let mut unreadable = None;
    let mut json_items: Vec<serde_json::Value> = Vec::new();
    let mut results = Vec::new();
    for (f, walked) in spec_files(files) {
        match read(&f) {
            Ok(text) => {
                let mut checked = check_file(&f, &text, &FsLoader);
                if let (Some(store), Some(spec)) = (data, &checked.spec) {
                    let store = std::path::Path::new(store);
                    let found = arpc_compiler::dataset::check_store(spec, store);
                    // the values, once the metadata agrees (a build without
                    // the runtime reads no chunk)
                    #[cfg(feature = "runtime")]
                    let values = !found.iter().any(|d| d.is_error());
                    checked.diagnostics.extend(found);
                    #[cfg(feature = "runtime")]
                    if values {
                        checked.diagnostics.extend(run::check_limits(spec, store));
                    }
                }
                results.push((f, walked, checked));
            }
            Err(code) => unreadable = Some(code),
        }
    }
    // a file found in a folder that another file includes is checked as
    // part of it (alone, an included fragment holds no spec)
    let canonical = |name: &str| std::fs::canonicalize(name).ok();
    let included: std::collections::HashSet<std::path::PathBuf> = results
        .iter()
        .flat_map(|(_, _, c)| {
            c.sources
                .files()
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != c.root.0 as usize)
                .filter_map(|(_, src)| canonical(&src.name))
        })
        .collect();
    for (f, walked, checked) in &results {
        if *walked && canonical(f).is_some_and(|p| included.contains(&p)) {
            continue;
        }
        let errors = checked.diagnostics.iter().filter(|d| d.is_error()).count();
        let warnings = checked.diagnostics.len() - errors;
        failed |= errors > 0 || (deny_warnings && warnings > 0);
        match format {
            Format::Human => {
                if !checked.diagnostics.is_empty() {
                    eprint!(
                        "{}",
                        render_human(&checked.diagnostics, &checked.sources, opts)
                    );
                    eprintln!("{f}: {errors} error(s), {warnings} warning(s)");
                }
            }
            Format::Json => {
                json_items.extend(to_json(&checked.diagnostics, &checked.sources));
            }
        }
    }
    if let Format::Json = format {
        println!(
            "{}",
            serde_json::to_string_pretty(&json_items).unwrap_or_else(|_| "[]".into())
        );
    }
    if let Some(code) = unreadable {
        code
    } else if failed {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    }
}

fn lowered(file: &str) -> Result<arpc_compiler::ir::Ir, ExitCode> {
    let text = read(file)?;
    let checked = check_file(file, &text, &FsLoader);
    let opts = RenderOptions {
        width: terminal_width(),
        color: std::io::stderr().is_terminal(),
    };
    if !checked.diagnostics.is_empty() {
        eprint!(
            "{}",
            render_human(&checked.diagnostics, &checked.sources, opts)
        );
    }
    let Some(spec) = checked.spec else {
        eprintln!("{file}: not compiled: it has errors (see above)");
        return Err(ExitCode::from(1));
    };
    arpc_compiler::ir::lower(&spec).map_err(|errs| {
        for e in errs {
            eprintln!("error: lowering failed: {e}");
        }
        ExitCode::from(1)
    })
}

/// What `--branch` matches a program by: its whole name
/// (`command=reach,grip=open`), one of its parts (`command=reach`), or an
/// arm's class alone (`reach`).
fn selectors(program: &str) -> impl Iterator<Item = &str> {
    let parts = program.split(',');
    std::iter::once(program)
        .chain(parts.clone())
        .chain(parts.filter_map(|x| x.split_once('=').map(|(_, class)| class)))
}

fn compile(
    file: &str,
    output: Option<&str>,
    emit: Option<Emit>,
    only: Option<&str>,
    png: Option<&str>,
) -> ExitCode {
    let ir = match lowered(file) {
        Ok(ir) => ir,
        Err(code) => return code,
    };
    use arpc_compiler::ir::render;
    let part = |v: serde_json::Result<String>| v.unwrap_or_else(|e| format!("error: {e}"));
    match emit {
        Some(Emit::Layout) => print!("{}", render::layout_text(&ir)),
        Some(Emit::Cost) => print!("{}", render::cost_text(&ir)),
        Some(Emit::Heads) => print!("{}", render::heads_text(&ir)),
        Some(Emit::Schedule) => print!("{}", render::schedule_text(&ir)),
        Some(Emit::Masks) => {
            let progs: Vec<_> = ir
                .programs
                .iter()
                .filter(|p| only.is_none_or(|o| selectors(&p.name).any(|x| x == o)))
                .collect();
            if progs.is_empty() {
                let names: Vec<&str> = ir.programs.iter().map(|p| p.name.as_str()).collect();
                let parts = names.iter().flat_map(|n| selectors(n));
                let near = arpc_compiler::diagnostics::did_you_mean(only.unwrap_or(""), parts)
                    .map(|d| format!(" ({d})"))
                    .unwrap_or_default();
                eprintln!(
                    "error: no program `{}`{near}; the spec has {}",
                    only.unwrap_or(""),
                    names.join(", ")
                );
                return ExitCode::from(2);
            }
            for p in &progs {
                println!("{}", render::masks_text(p));
            }
            if let Some(path) = png {
                let bytes = match masks_png::render(&progs) {
                    Ok(b) => b,
                    Err(e) => {
                        eprintln!("error: cannot draw the masks: {e}");
                        return ExitCode::from(2);
                    }
                };
                if let Err(code) = write_atomic(path, &bytes) {
                    return code;
                }
                eprintln!("wrote {path}");
            }
        }
        None => {
            let json = part(serde_json::to_string_pretty(&ir));
            match output {
                Some(path) => {
                    if let Err(code) = write_atomic(path, (json + "\n").as_bytes()) {
                        return code;
                    }
                    eprintln!(
                        "wrote {path} (IR schema {}, {} programs)",
                        ir.schema_version,
                        ir.programs.len()
                    );
                }
                None => println!("{json}"),
            }
        }
    }
    ExitCode::SUCCESS
}

/// Writes beside the target, then renames: a kill never leaves half a file.
/// An existing file keeps its permissions, and a symbolic link stays one:
/// the file it points to is replaced.
fn write_atomic(path: &str, bytes: &[u8]) -> Result<(), ExitCode> {
    let target = std::fs::canonicalize(path).unwrap_or_else(|_| path.into());
    let mut tmp = target.clone().into_os_string();
    tmp.push(".arpc-tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let permissions = std::fs::metadata(&target).map(|m| m.permissions()).ok();
    std::fs::write(&tmp, bytes)
        .and_then(|()| match permissions {
            Some(p) => std::fs::set_permissions(&tmp, p),
            None => Ok(()),
        })
        .and_then(|()| std::fs::rename(&tmp, &target))
        .map_err(|e| {
            eprintln!("error: cannot write `{path}`: {e}");
            let _ = std::fs::remove_file(&tmp);
            ExitCode::from(2)
        })
}

fn terminal_width() -> usize {
    std::env::var("COLUMNS")
        .ok()
        .and_then(|c| c.parse().ok())
        .unwrap_or(100)
}

fn fmt(files: &[String], check_only: bool) -> ExitCode {
    let mut status = ExitCode::SUCCESS;
    // an unreadable file is named and the others are still formatted
    let mut unreadable = None;
    for (f, _) in spec_files(files) {
        let f = &f;
        let text = match read(f) {
            Ok(t) => t,
            Err(code) => {
                unreadable = Some(code);
                continue;
            }
        };
        match arpc_compiler::fmt::format_source(&text) {
            Err(diags) => {
                let mut map = arpc_compiler::source::SourceMap::new();
                map.add(f.clone(), text);
                eprint!(
                    "{}",
                    render_human(
                        &diags,
                        &map,
                        RenderOptions {
                            width: terminal_width(),
                            color: false
                        }
                    )
                );
                eprintln!("{f}: not formatted: it has syntax errors");
                status = ExitCode::from(1);
            }
            Ok(out) if out == text => {}
            Ok(out) => {
                if check_only {
                    eprintln!("{f}: not formatted (run `arpc fmt {f}`)");
                    status = ExitCode::from(1);
                } else {
                    if let Err(code) = write_atomic(f, out.as_bytes()) {
                        return code;
                    }
                    eprintln!("formatted {f}");
                }
            }
        }
    }
    unreadable.unwrap_or(status)
}

fn explain(code: Option<&str>, list: bool) -> ExitCode {
    if list || code.is_none() {
        for c in CODES {
            let group = match c.group {
                Group::Syntax => "syntax",
                Group::Semantic => "error",
                Group::Lint => "lint",
            };
            println!("{}  {:<7} {:<30} {}", c.code, group, c.name, c.summary);
        }
        return ExitCode::SUCCESS;
    }
    let text = code.unwrap_or_default();
    match Code::lookup(text) {
        Some(c) => {
            print!("{}", c.info().page);
            ExitCode::SUCCESS
        }
        None => {
            // names only: a mistyped number is as near to several codes
            let near = arpc_compiler::diagnostics::suggest(text, CODES.iter().map(|c| c.name));
            if let Some(n) = near {
                eprintln!("error: `{text}` is not a diagnostic code or name; did you mean `{n}`?");
                return ExitCode::from(2);
            }
            eprintln!(
                "error: `{text}` is not a diagnostic code or name; `arpc explain --list` lists them"
            );
            ExitCode::from(2)
        }
    }
}
