//! The `arpc` binary as a user runs it: exit codes, JSON output, fmt, explain.

use std::process::Command;

fn arpc(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_arpc"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output();
    match out {
        Ok(o) => (
            o.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        ),
        Err(e) => (-1, String::new(), e.to_string()),
    }
}

#[test]
fn check_clean_spec_is_silent() {
    let (code, out, err) = arpc(&["check", "specs/pusht.arpseq", "specs/aloha.arpseq"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.is_empty() && err.is_empty(), "{out}{err}");
}

#[test]
fn check_reports_errors_with_exit_1() {
    let (code, _, err) = arpc(&[
        "check",
        "--color",
        "never",
        "tests/ui/ARP1101_chunk_does_not_divide.arpseq",
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("ARP1101") && err.contains("chunk size 4 does not divide 6 tokens"),
        "{err}"
    );
}

/// `arpc check --data` reads the values of every field that declares
/// `limits` and names the first one outside them, at the declaration, as
/// `arpc train` would refuse it; Diffusion Policy's store lies inside
/// gym-pusht's 0..512.
#[test]
fn check_data_finds_demonstrations_outside_their_limits() {
    let store = "../shared/data/pusht/pusht_cchi_v7_replay.zarr";
    let (code, _, err) = arpc(&["check", "specs/pusht_state.arpseq", "--data", store]);
    assert_eq!(code, 0, "{err}");
    let dir = std::env::temp_dir().join(format!("arpc-cli-limits-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("common")).unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let data = std::fs::read_to_string(root.join("specs/common/pusht_data.arpseq")).unwrap();
    assert!(data.contains("limits 0..512"), "{data}");
    std::fs::write(
        dir.join("common/pusht_data.arpseq"),
        data.replace("limits 0..512", "limits [0..512, 0..400]"),
    )
    .unwrap();
    std::fs::copy(
        root.join("specs/pusht_state.arpseq"),
        dir.join("pusht_state.arpseq"),
    )
    .unwrap();
    let spec = dir.join("pusht_state.arpseq");
    let (code, _, err) = arpc(&[
        "check",
        "--color",
        "never",
        &spec.to_string_lossy(),
        "--data",
        store,
    ]);
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(code, 1, "{err}");
    for want in [
        "ARP1123",
        "`data/action` in `../shared/data/pusht/pusht_cchi_v7_replay.zarr` leaves its limits",
        "outside 0..400",
        "values outside in all",
        "limits [0..512, 0..400]",
        "declared here",
        "widen the limits",
    ] {
        assert!(err.contains(want), "{want}: {err}");
    }
}

#[test]
fn check_json_lists_every_diagnostic() {
    let (code, out, _) = arpc(&["check", "--format", "json", "tests/ui/many_errors.arpseq"]);
    assert_eq!(code, 1);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap_or_default();
    let items = v.as_array().cloned().unwrap_or_default();
    assert!(items.len() >= 5, "{out}");
    for it in &items {
        for key in [
            "code", "name", "severity", "message", "file", "line", "column", "labels",
        ] {
            assert!(it.get(key).is_some(), "missing {key} in {it}");
        }
    }
}

#[test]
fn warnings_pass_unless_denied() {
    let (code, _, err) = arpc(&["check", "tests/ui/ARP2001_unused_token.arpseq"]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("ARP2001"));
    let (code, _, _) = arpc(&[
        "check",
        "--deny-warnings",
        "tests/ui/ARP2001_unused_token.arpseq",
    ]);
    assert_eq!(code, 1);
}

#[test]
fn missing_file_is_exit_2() {
    let (code, _, err) = arpc(&["check", "no/such/file.arpseq"]);
    assert_eq!(code, 2);
    assert!(err.contains("cannot read"));
    // the files after it are still checked
    let (code, _, err) = arpc(&[
        "check",
        "no/such/file.arpseq",
        "tests/ui/ARP1101_chunk_does_not_divide.arpseq",
    ]);
    assert_eq!(code, 2);
    assert!(
        err.contains("cannot read") && err.contains("ARP1101"),
        "{err}"
    );
    // a file that is not text, or endless, is refused, not read to the end
    let bin = std::env::temp_dir().join(format!("arpc-bin-{}.arpseq", std::process::id()));
    std::fs::write(&bin, [b's', b'p', 0xff, 0xfe]).unwrap();
    let (code, _, err) = arpc(&["check", &bin.to_string_lossy()]);
    assert_eq!(code, 2);
    assert!(err.contains("not UTF-8 text (byte 2"), "{err}");
    let _ = std::fs::remove_file(&bin);
    #[cfg(target_os = "linux")]
    {
        let (code, _, err) = arpc(&["check", "/dev/zero"]);
        assert_eq!(code, 2);
        assert!(err.contains("more than 16 MiB"), "{err}");
    }
}

/// A folder stands for the `.arpseq` files under it; a fragment another of
/// them includes is checked as part of it, not alone.
#[test]
fn folders_are_walked() {
    let (code, out, err) = arpc(&["check", "specs"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.is_empty() && err.is_empty(), "{out}{err}");
    let (code, _, err) = arpc(&["fmt", "--check", "specs"]);
    assert_eq!(code, 0, "{err}");
    let dir = std::env::temp_dir().join(format!("arpc-walk-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("common")).unwrap();
    std::fs::create_dir_all(dir.join(".hidden")).unwrap();
    let good = "spec a {\n  include \"common/tok.arpseq\"\n  sequence { t x4 chunk 2 }\n  model { layers 2 dim 32 heads 4 }\n}\n";
    std::fs::write(dir.join("a.arpseq"), good).unwrap();
    std::fs::write(
        dir.join("common/tok.arpseq"),
        "token t: continuous[2]   head gmm(1)\n",
    )
    .unwrap();
    std::fs::write(dir.join("b.arpseq"), good.replace("chunk 2", "chunk 3")).unwrap();
    std::fs::write(dir.join(".hidden/c.arpseq"), "not a spec").unwrap();
    std::fs::write(dir.join("notes.txt"), "not a spec").unwrap();
    let d = dir.to_string_lossy().into_owned();
    // a folder without specs is said so, not passed in silence
    std::fs::create_dir_all(dir.join("empty/.hidden")).unwrap();
    std::fs::write(dir.join("empty/.hidden/c.arpseq"), "not a spec").unwrap();
    let empty = dir.join("empty").to_string_lossy().into_owned();
    for cmd in ["check", "fmt"] {
        let (code, _, err) = arpc(&[cmd, &empty]);
        assert_eq!(code, 0, "{err}");
        assert!(err.contains("no `.arpseq` files under"), "{err}");
    }
    let (code, _, err) = arpc(&["check", "--color", "never", &d]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("b.arpseq: 1 error(s)"), "{err}");
    assert!(
        !err.contains("a.arpseq:") && !err.contains("tok.arpseq:"),
        "{err}"
    );
    assert!(!err.contains("hidden") && !err.contains("notes"), "{err}");
    // fmt formats every file found, fragments too
    let (code, _, err) = arpc(&["fmt", &d]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("tok.arpseq"), "{err}");
    let tok = std::fs::read_to_string(dir.join("common/tok.arpseq")).unwrap();
    assert_eq!(tok, "token t: continuous[2] head gmm(1)\n");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fmt_check_and_rewrite() {
    let dir = std::env::temp_dir().join(format!("arpc-fmt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::create_dir_all(&dir);
    let f = dir.join("messy.arpseq");
    let messy = "spec a {  token t:continuous[2]   head gmm(1) // keep me\n sequence { t x4 chunk 2 }\n model { layers 2; dim 32; heads 4 } }\n";
    let _ = std::fs::write(&f, messy);
    let path = f.to_string_lossy().into_owned();
    let (code, _, _) = arpc(&["fmt", "--check", &path]);
    assert_eq!(code, 1);
    assert_eq!(
        std::fs::read_to_string(&f).unwrap_or_default(),
        messy,
        "--check must not write"
    );
    let (code, _, _) = arpc(&["fmt", &path]);
    assert_eq!(code, 0);
    let formatted = std::fs::read_to_string(&f).unwrap_or_default();
    assert!(formatted.contains("// keep me"));
    let (code, _, _) = arpc(&["fmt", "--check", &path]);
    assert_eq!(code, 0, "formatting must be idempotent:\n{formatted}");
    // through a symbolic link: the link stays, the file it points to is
    // rewritten and keeps its permissions
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::write(&f, messy);
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).unwrap();
        let link = dir.join("link.arpseq");
        std::os::unix::fs::symlink("messy.arpseq", &link).unwrap();
        let (code, _, err) = arpc(&["fmt", &link.to_string_lossy()]);
        assert_eq!(code, 0, "{err}");
        assert!(link.symlink_metadata().unwrap().file_type().is_symlink());
        assert_eq!(std::fs::read_to_string(&f).unwrap(), formatted);
        let mode = std::fs::metadata(&f).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn explain_prints_pages() {
    let (code, out, _) = arpc(&["explain", "ARP1203"]);
    assert_eq!(code, 2, "unknown codes are refused");
    let (code, out2, _) = arpc(&["explain", "ARP1101"]);
    assert_eq!(code, 0);
    assert!(out2.starts_with("# ARP1101: chunk-does-not-divide") && out2.contains("Use instead:"));
    let (code, out3, _) = arpc(&["explain", "unused-token"]);
    assert_eq!(code, 0);
    assert!(out3.contains("ARP2001"));
    let (code, list, _) = arpc(&["explain", "--list"]);
    assert_eq!(code, 0);
    assert!(list.lines().count() >= 36 && out.is_empty());
    // a mistyped name gets the nearest one
    let (code, _, err) = arpc(&["explain", "chunk-does-not-dvide"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("did you mean `chunk-does-not-divide`?"),
        "{err}"
    );
}

#[test]
fn masks_png_is_written() {
    let dir = std::env::temp_dir().join(format!("arpc-png-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let png = dir.join("masks.png");
    let path = png.to_string_lossy().into_owned();
    let (code, out, err) = arpc(&[
        "masks",
        "specs/rlbench.arpseq",
        "--branch",
        "act",
        "--png",
        &path,
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("inference step 9: generate chunk 9 (2 tokens)"),
        "{out}"
    );
    let bytes = std::fs::read(&png).unwrap_or_default();
    assert_eq!(bytes.get(..8), Some(&b"\x89PNG\r\n\x1a\n"[..]), "not a PNG");
    let dims = |at: usize| {
        bytes
            .get(at..at + 4)
            .map(|b| u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
            .unwrap_or(0)
    };
    assert!(
        dims(16) >= 760 && dims(20) > 500,
        "unexpected size {}x{}",
        dims(16),
        dims(20)
    );
    let (code, _, err) = arpc(&["masks", "specs/rlbench.arpseq", "--branch", "nope"]);
    assert_eq!(code, 2);
    assert!(err.contains("no program `nope`"), "{err}");
    let (code, _, err) = arpc(&[
        "masks",
        "specs/nut_screw.arpseq",
        "--branch",
        "command=rech",
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("(did you mean `command=reach`?)"), "{err}");
    // a branch arm by its class alone, as by `selector=class`
    let (code, by_class, err) = arpc(&["masks", "specs/nut_screw.arpseq", "--branch", "reach"]);
    assert_eq!(code, 0, "{err}");
    let (_, by_name, _) = arpc(&[
        "masks",
        "specs/nut_screw.arpseq",
        "--branch",
        "command=reach",
    ]);
    assert!(by_class.starts_with("program command=reach\n") && by_class == by_name);
    assert!(!by_class.contains("command=adjust"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[cfg(feature = "runtime")]
#[test]
fn train_writes_a_checkpoint_and_metrics_and_refuses_unbuilt_encoders() {
    let out = std::env::temp_dir().join(format!("arpc-cli-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let out_s = out.to_string_lossy().into_owned();
    let data = "../shared/data/pusht/pusht_cchi_v7_replay.zarr";
    // `arpc train SPEC --data DATA --out OUT` and the rest
    let train = |spec: &str, data: &str, rest: &[&str]| {
        let head = ["train", spec, "--data", data, "--out", &out_s];
        arpc(&[&head[..], rest].concat())
    };
    let (code, stdout, err) = train(
        "tests/data/tiny_state.arpseq",
        data,
        &["--steps", "2", "--batch", "2"],
    );
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("trained 2 steps"), "{stdout}");
    assert!(err.contains("step      2/2"), "progress on stderr: {err}");
    assert!(out.join("checkpoint.safetensors").exists());
    let metrics = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 2);
    assert!(metrics.contains("\"loss\""));
    assert!(out.join("loss.png").exists(), "the loss curve");
    // the checkpoint describes itself: spec, model, inputs, outputs,
    // statistics and how it was trained
    let ckpt_path = out.join("checkpoint.safetensors");
    let (code, stdout, err) = arpc(&["info", &ckpt_path.to_string_lossy()]);
    assert_eq!(code, 0, "{err}");
    for want in [
        "`tiny_state`",
        "after 2 steps of batch 2 (sampling seed 0)",
        "pusht_cchi_v7_replay.zarr",
        "reads       state [5], action [2]",
        "action (16 positions, 8 executed)",
        "statistics  action: min [12, 25] max [511, 511]",
        "limits      action 0..512 (every value): generation draws inside them",
    ] {
        assert!(stdout.contains(want), "{want}: {stdout}");
    }
    assert!(!stdout.contains("evaluated"), "{stdout}");
    let (code, stdout, err) = arpc(&["info", &ckpt_path.to_string_lossy(), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["provenance"]["steps"], 2);
    assert_eq!(v["fields"]["state"]["shape"], serde_json::json!([5]));
    assert!(v["model"]["parameters"].as_u64().unwrap() > 0);
    let (code, _, err) = arpc(&["info", "tests/data/tiny_state.arpseq"]);
    assert_eq!(code, 1);
    assert!(err.contains("tiny_state.arpseq"), "{err}");
    // closed-loop evaluation of that checkpoint, table and JSON
    let ckpt = out
        .join("checkpoint.safetensors")
        .to_string_lossy()
        .into_owned();
    let (code, stdout, err) = arpc(&[
        "eval",
        &ckpt,
        "--episodes",
        "2",
        "--max-steps",
        "16",
        "--strip",
        "1",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("mean max coverage") && stdout.contains("rust"),
        "{stdout}"
    );
    assert!(out.join("eval.json").exists() && out.join("strip.png").exists());
    // a video of the strip's episode: the start and each of the 16 steps,
    // one control period (10 Hz) each, the last held
    let (code, _, err) = arpc(&[
        "eval",
        &ckpt,
        "--episodes",
        "2",
        "--max-steps",
        "16",
        "--strip",
        "1",
        "--video",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("episode-100000.gif") && !err.contains("episode-100001"),
        "{err}"
    );
    let gif = std::fs::File::open(out.join("episode-100000.gif")).unwrap();
    let mut frames = gif::DecodeOptions::new().read_info(gif).unwrap();
    let mut delays = Vec::new();
    while let Some(f) = frames.read_next_frame().unwrap() {
        delays.push(f.delay);
    }
    assert_eq!(delays.len(), 17);
    assert!(
        delays[..16].iter().all(|&d| d == 10) && delays[16] == 150,
        "{delays:?}"
    );
    // one short episode, no strip, with these flags
    let eval_one = |steps: &str, flags: &[&str]| {
        arpc(
            &[
                &[
                    "eval",
                    &ckpt,
                    "--episodes",
                    "1",
                    "--max-steps",
                    steps,
                    "--strip",
                    "0",
                ],
                flags,
            ]
            .concat(),
        )
    };
    // constrained decoding: the spec's limits, or a deployment's instead
    let (code, stdout, err) = eval_one("16", &[]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("drawn inside the limits of `action` 0..512"),
        "{stdout}"
    );
    let summary = |out: &std::path::Path| -> serde_json::Value {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
        v["summary"].clone()
    };
    assert_eq!(
        summary(&out)["limits"]["action"],
        serde_json::json!([[0.0, 512.0], [0.0, 512.0]])
    );
    let (code, stdout, err) = eval_one("16", &["--limits", "action=[200..300, 150..350]"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("drawn inside the limits of `action` [200..300, 150..350]"),
        "{stdout}"
    );
    let (code, stdout, err) = eval_one("16", &["--limits", "action=none"]);
    assert_eq!(code, 0, "{err}");
    assert!(!stdout.contains("drawn inside"), "{stdout}");
    assert!(summary(&out).get("limits").is_none());
    let (code, _, err) = eval_one("16", &["--limits", "actions=0..1"]);
    assert_eq!(code, 1);
    assert!(
        err.contains("limits `actions=0..1`: no field `actions`"),
        "{err}"
    );
    // with inference latency: the table says so, and that in this spec's
    // one action chunk the committed actions condition nothing else
    let (code, stdout, err) = eval_one("16", &["--delay", "3"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout
            .contains("delay of 3 control steps, each chunk conditioned on the committed actions"),
        "{stdout}"
    );
    assert!(
        err.contains("conditioning on them changes no executed action"),
        "{err}"
    );
    let (code, _, err) = arpc(&["eval", &ckpt, "--delay", "8"]);
    assert_eq!(code, 1);
    assert!(
        err.contains("d <= s <= H - d") && err.contains("at most 7"),
        "{err}"
    );
    let (code, _, err) = arpc(&["eval", &ckpt, "--naive-splice"]);
    assert_eq!(code, 2, "{err}");
    // ACT's temporal ensembling: ACT's coefficient without a number, a
    // re-plan every step (16 here); not with a delay
    let (code, stdout, err) = eval_one("16", &["--temporal-ensemble"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("temporal ensembling (ACT)") && stdout.contains("exp(-0.01 i)"),
        "{stdout}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
    assert_eq!(json["summary"]["temporal_ensemble"], 0.01);
    assert_eq!(json["episodes"][0]["replans"], 16);
    let (code, stdout, err) = eval_one("4", &["--temporal-ensemble", "-0.5"]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("weighted exp(0.5 i)"), "{stdout}");
    let (code, _, err) = arpc(&["eval", &ckpt, "--temporal-ensemble", "--delay", "3"]);
    assert_eq!(code, 2, "{err}");
    // a checkpoint after the flag is read as its coefficient: the error says
    // what to write
    let (code, _, err) = arpc(&["eval", "--temporal-ensemble", &ckpt]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("write `--temporal-ensemble 0.01 "), "{err}");
    // likelihood reranking of sampled draws; greedy decoding has none
    let (code, stdout, err) = eval_one("8", &["--best-of", "3"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("best of 3 draws at each re-plan"),
        "{stdout}"
    );
    let (code, _, err) = arpc(&["eval", &ckpt, "--best-of", "3", "--greedy"]);
    assert_eq!(code, 2, "{err}");
    for (flags, want) in [
        (["--strip", "0"], "`--strip 0` draws none"),
        (["--env", "gym-pusht"], "evaluate with `--env rust`"),
    ] {
        let (code, _, err) = arpc(&[&["eval", &ckpt, "--video"], &flags[..]].concat());
        assert_eq!(code, 1);
        assert!(err.contains(want), "{err}");
    }
    let (code, stdout, err) = arpc(&[
        "eval",
        &ckpt,
        "--episodes",
        "1",
        "--max-steps",
        "8",
        "--json",
        "--greedy",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["episodes"], 1);
    assert!(v["success_rate"].as_f64().is_some() && v["mean_max_coverage"].as_f64().is_some());
    // several checkpoints (here one twice, as two training seeds would be):
    // the same episodes each, a folder each in `--out`, their mean and spread
    let (code, _, err) = arpc(&["eval", &ckpt, &ckpt, "--episodes", "1"]);
    assert_eq!(code, 1);
    assert!(err.contains("would both write their results in"), "{err}");
    let several = out.join("several");
    let several_s = several.to_string_lossy().into_owned();
    let (code, stdout, err) = arpc(&[
        "eval",
        &ckpt,
        &ckpt,
        "--episodes",
        "2",
        "--max-steps",
        "8",
        "--out",
        &several_s,
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("mean ± std") && stdout.contains("over the 2 checkpoints"),
        "{stdout}"
    );
    let name = format!("{}-checkpoint", out.file_name().unwrap().to_string_lossy());
    for k in ["1", "2"] {
        let dir = several.join(format!("{k}-{name}"));
        assert!(dir.join("eval.json").exists(), "{}", dir.display());
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(several.join("evals.json")).unwrap())
            .unwrap();
    assert_eq!(v["checkpoints"].as_array().unwrap().len(), 2);
    assert_eq!(v["checkpoints"][1]["checkpoint"], ckpt.as_str());
    // the same weights on the same episodes: no spread
    assert_eq!(v["std"]["mean_max_coverage"], 0.0);
    assert_eq!(
        v["mean"]["mean_max_coverage"],
        v["checkpoints"][0]["summary"]["mean_max_coverage"]
    );
    // a decision's latency on this machine, in control steps: at 0.1 Hz
    // any decision (of a debug build) fits in one step; at 10 MHz none fits
    // real-time chunking
    let (code, stdout, err) = arpc(&["latency", &ckpt, "--runs", "3", "--rate", "0.1"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("3 sampled runs, 2 generation passes")
            && stdout.contains("a decision spans d = 1 step")
            && stdout.contains("real-time chunking fits")
            && stdout.contains("`arpc eval --delay 1` evaluates it"),
        "{stdout}"
    );
    let (code, stdout, err) = arpc(&["latency", &ckpt, "--runs", "3", "--rate", "1e7"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("too slow for real-time chunking"),
        "{stdout}"
    );
    let (code, stdout, err) = arpc(&["latency", &ckpt, "--runs", "2", "--json", "--greedy"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(
        (
            v["runs"].as_u64(),
            v["sampled"].as_bool(),
            v["timed"].as_str()
        ),
        (Some(2), Some(false), Some("decisions"))
    );
    assert!(v["median_ms"].as_f64().unwrap() > 0.0 && v["delay_steps"].is_null());
    // the layers' work beside the time, as the compiler counts it
    assert!(
        v["layer_rows"].as_u64().unwrap() > 0
            && v["layer_gflop"].as_f64().unwrap() > 0.0
            && v["pass_weights_mb"].as_f64().unwrap() > 0.0,
        "{stdout}"
    );
    let (code, _, err) = arpc(&["latency", &ckpt, "--rate", "-3"]);
    assert_eq!(code, 2, "{err}");
    // a spec before training: its generation alone
    let (code, stdout, err) = arpc(&[
        "latency",
        "tests/data/tiny_state.arpseq",
        "--runs",
        "2",
        "--rate",
        "10",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("its generation alone, before training") && stdout.contains("at 10 Hz"),
        "{stdout}"
    );
    // the policy served: JSON lines on stdin and stdout, then over TCP
    serving::serve_answers_requests(&ckpt);
    // likelihood of demonstration windows, least likely episodes listed
    let (code, stdout, err) = arpc(&[
        "score",
        &ckpt,
        "--data",
        data,
        "--episodes",
        "3",
        "--stride",
        "40",
        "--worst",
        "2",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("least likely episodes"), "{stdout}");
    assert!(stdout.contains("log p per generated token"), "{stdout}");
    let score: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("score.json")).unwrap()).unwrap();
    assert_eq!(score["least_likely"].as_array().unwrap().len(), 2);
    // an output that is a file is refused before the work
    let file = out.join("metrics.jsonl").to_string_lossy().into_owned();
    for args in [
        vec!["eval", &ckpt, "--episodes", "1", "--out", &file],
        vec!["score", &ckpt, "--data", data, "--out", &file],
        vec![
            "train",
            "tests/data/tiny_state.arpseq",
            "--data",
            data,
            "--out",
            &file,
        ],
    ] {
        let (code, _, err) = arpc(&args);
        assert_eq!(code, 1, "{args:?}: {err}");
        assert!(err.contains("metrics.jsonl is a file"), "{args:?}: {err}");
        assert!(
            !err.contains("evaluating") && !err.contains("scoring"),
            "{err}"
        );
    }
    // a Python without gym-pusht is named, with how it ended
    let (code, _, err) = arpc(&[
        "eval",
        &ckpt,
        "--episodes",
        "1",
        "--env",
        "gym-pusht",
        "--python",
        "false",
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("`false` did not start gym-pusht")
            && err.contains("exit status: 1")
            && err.contains("pip install gym-pusht"),
        "{err}"
    );
    // a file that is not a checkpoint is refused by name
    let (code, _, err) = arpc(&["eval", "tests/data/tiny_state.arpseq"]);
    assert_eq!(code, 1);
    assert!(err.contains("tiny_state.arpseq"), "{err}");
    // a second run into the same folder is refused, naming the way out
    let (code, _, err) = train("tests/data/tiny_state.arpseq", data, &["--steps", "1"]);
    assert_eq!(code, 1);
    assert!(err.contains("already holds a training run"), "{err}");
    assert!(
        err.contains("--resume") && err.contains("--overwrite"),
        "{err}"
    );
    // ALOHA's transformer encoder (`act`) is not built by the runtime yet
    // (refused before the run in the folder is replaced)
    let (code, _, err) = train("specs/aloha.arpseq", data, &["--steps", "1", "--overwrite"]);
    assert_eq!(code, 1);
    assert!(
        err.contains("(act) is not built by the runtime yet"),
        "{err}"
    );
    // a batch whose activations the memory cannot hold is refused before
    // the step (the kernel would kill it), naming the batch that fits
    let (code, _, err) = train(
        "tests/data/tiny_state.arpseq",
        data,
        &["--batch", "1000000000000", "--overwrite"],
    );
    assert_eq!(code, 1);
    assert!(
        err.contains("a training step at batch 1000000000000 needs at least")
            && err.contains("use a smaller `--batch`"),
        "{err}"
    );
    // a missing dataset says where to get it
    let (code, _, err) = train(
        "tests/data/tiny_state.arpseq",
        "/nonexistent",
        &["--overwrite"],
    );
    assert_eq!(code, 1);
    assert!(err.contains("Diffusion Policy data site"), "{err}");
    // no failure touched the first run
    let kept = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert_eq!(kept, metrics);
    // evaluated along the way: the figures after each step, their curve and
    // the best weights, named at the end
    let evaluated = out.join("evaluated").to_string_lossy().into_owned();
    let (code, stdout, err) = arpc(&[
        "train",
        "tests/data/tiny_state.arpseq",
        "--data",
        data,
        "--out",
        &evaluated,
        "--steps",
        "2",
        "--batch",
        "2",
        "--eval-every",
        "1",
        "--eval-episodes",
        "2",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("eval after step      2: success"), "{err}");
    assert!(
        stdout.contains("best mean score") && stdout.contains("best.safetensors"),
        "{stdout}"
    );
    let evaluated = std::path::Path::new(&evaluated);
    let evals = std::fs::read_to_string(evaluated.join("evals.jsonl")).unwrap();
    assert_eq!(evals.lines().count(), 2, "{evals}");
    assert!(evaluated.join("eval.png").exists() && evaluated.join("best.safetensors").exists());
    // the best weights say which evaluation made them the best
    let best = evaluated
        .join("best.safetensors")
        .to_string_lossy()
        .into_owned();
    let (code, stdout, err) = arpc(&["info", &best]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("the run's best: mean score")
            && stdout.contains("(2 episodes from seed 100000)"),
        "{stdout}"
    );
    // evaluation settings without evaluations are a usage error
    let (code, _, err) = train(
        "tests/data/tiny_state.arpseq",
        data,
        &["--eval-episodes", "2", "--overwrite"],
    );
    assert_eq!(code, 2);
    assert!(err.contains("--eval-every"), "{err}");
    let _ = std::fs::remove_dir_all(&out);
}

#[cfg(feature = "runtime")]
#[test]
fn demo_runs_end_to_end_on_scripted_data_without_the_demonstrations() {
    let out = std::env::temp_dir().join(format!("arpc-cli-demo-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let out_s = out.to_string_lossy().into_owned();
    let (code, stdout, err) = arpc(&[
        "demo",
        "--data",
        "/nonexistent/pusht.zarr",
        "--out",
        &out_s,
        "--minutes",
        "0.02",
        "--episodes",
        "2",
        "--scripted-episodes",
        "3",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("diffusion-policy.cs.columbia.edu"),
        "says where to get the data: {err}"
    );
    assert!(err.contains("scripted"), "{err}");
    assert!(out.join("scripted_pusht.zarr").is_dir());
    assert!(out.join("train/checkpoint.safetensors").exists());
    for seed in [100_000, 100_001] {
        assert!(out.join(format!("episode-{seed}.gif")).exists(), "{err}");
    }
    assert!(
        stdout.contains("success") && stdout.contains("mean max coverage"),
        "{stdout}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// `arpc train` killed (SIGKILL) in the middle of a run and resumed ends with
/// the checkpoint of an uninterrupted run: every tensor bit for bit, the same
/// metadata (burn-store writes the header's keys in a per-process order, so
/// the files are compared by content, not byte by byte).
#[cfg(feature = "runtime")]
#[test]
fn a_killed_training_run_resumes_bit_for_bit() {
    let root = std::env::temp_dir().join(format!("arpc-cli-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let data = "../shared/data/pusht/pusht_cchi_v7_replay.zarr";
    let args = |out: &std::path::Path| -> Vec<String> {
        [
            "train",
            "tests/data/tiny_state.arpseq",
            "--data",
            data,
            "--out",
            &out.to_string_lossy(),
            "--steps",
            "8",
            "--batch",
            "4",
            "--checkpoint-every",
            "2",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let whole = root.join("whole");
    let (code, _, err) = arpc(&args(&whole).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(code, 0, "{err}");
    let killed = root.join("killed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_arpc"))
        .args(args(&killed))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // wait for a saved state, then kill without warning
    let latest = killed.join("train_state/latest");
    let t0 = std::time::Instant::now();
    while !latest.exists() && t0.elapsed() < std::time::Duration::from_secs(120) {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    let _ = child.wait();
    let at = std::fs::read_to_string(&latest).unwrap();
    let done: u64 = at.trim().trim_start_matches("step-").parse().unwrap();
    assert!(done < 8, "the kill came before the end (state {at})");
    // resumed without `--batch`: the run's batch (4), not the spec's
    let mut resume = args(&killed);
    let at_batch = resume.iter().position(|a| a == "--batch").unwrap();
    resume.drain(at_batch..at_batch + 2);
    resume.push("--resume".into());
    let (code, _, err) = arpc(&resume.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(code, 0, "{err}");
    let read = |dir: &std::path::Path| {
        arpc_runtime::checkpoint::read_safetensors(&dir.join("checkpoint.safetensors")).unwrap()
    };
    let (a, b) = (read(&whole), read(&killed));
    assert_eq!(a.metadata, b.metadata, "resumed from {at}: metadata");
    assert_eq!(a.tensors.len(), b.tensors.len());
    for (name, t) in &a.tensors {
        let u = &b.tensors[name];
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert!(
            t.shape == u.shape && bits(&t.data) == bits(&u.data),
            "resumed from {at}: `{name}` differs"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// Ctrl-C (here SIGINT from `kill`) stops training after its step and writes
/// the checkpoint and the state to resume from, instead of losing the run
/// since its last checkpoint (none, without `--checkpoint-every`).
#[cfg(all(feature = "runtime", unix))]
#[test]
fn an_interrupted_training_run_saves_what_it_did() {
    let out = std::env::temp_dir().join(format!("arpc-cli-int-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let child = Command::new(env!("CARGO_BIN_EXE_arpc"))
        .args([
            "train",
            "tests/data/tiny_state.arpseq",
            "--data",
            "../shared/data/pusht/pusht_cchi_v7_replay.zarr",
            "--out",
            &out.to_string_lossy(),
            "--steps",
            "1000000",
            "--batch",
            "2",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // wait for a few steps, then interrupt
    let metrics = out.join("metrics.jsonl");
    let steps = || {
        std::fs::read_to_string(&metrics)
            .map(|m| m.lines().count())
            .unwrap_or(0)
    };
    let t0 = std::time::Instant::now();
    while steps() < 3 && t0.elapsed() < std::time::Duration::from_secs(120) {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let sent = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let done = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&done.stderr);
    assert_eq!(done.status.code(), Some(130), "{err}");
    assert!(
        err.contains("interrupted after step") && err.contains("--resume"),
        "{err}"
    );
    // the state is that of the last step done, and the checkpoint is written
    let latest = std::fs::read_to_string(out.join("train_state/latest")).unwrap();
    assert_eq!(latest.trim(), format!("step-{:08}", steps()), "{err}");
    assert!(out.join("checkpoint.safetensors").exists());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn counts_of_zero_are_refused_where_they_are_parsed() {
    let train = [
        "train",
        "specs/pusht_state_demo.arpseq",
        "--data",
        "x",
        "--out",
        "y",
    ];
    let train_with = |flag: &'static str| [&train[..], &[flag, "0"]].concat();
    let cases: Vec<Vec<&str>> = vec![
        train_with("--batch"),
        train_with("--steps"),
        train_with("--minutes"),
        vec!["eval", "ckpt", "--episodes", "0"],
        vec!["eval", "ckpt", "--threads", "0"],
        vec!["score", "ckpt", "--data", "x", "--stride", "0"],
        vec!["demo", "--minutes", "0"],
    ];
    for args in &cases {
        let (code, _, err) = arpc(args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(
            err.contains("must be at least 1") || err.contains("above 0"),
            "{args:?}: {err}"
        );
    }
    assert!(!std::path::Path::new("y").exists());
}

#[test]
fn check_data_compares_the_declared_dataset_with_a_store() {
    // the shipped Push-T specs agree with the real demonstrations
    let real = "../shared/data/pusht/pusht_cchi_v7_replay.zarr";
    let (code, out, err) = arpc(&[
        "check",
        "specs/pusht.arpseq",
        "specs/pusht_state.arpseq",
        "--data",
        real,
    ]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.is_empty() && err.is_empty(), "{out}{err}");
    // a store of other shapes and codecs is reported field by field, and
    // the spec alone still checks clean
    let (code, _, err) = arpc(&[
        "check",
        "tests/ui/ARP1123_dataset_mismatch.arpseq",
        "--data",
        "tests/data/store.zarr",
    ]);
    assert_eq!(code, 1, "{err}");
    assert_eq!(err.matches("ARP1123(dataset-mismatch)").count(), 6, "{err}");
    assert!(
        err.contains("is declared [2] a step, but `data/action`"),
        "{err}"
    );
    assert!(
        err.contains("6 error(s)") && err.contains("lacks 1 of its 2 chunks"),
        "{err}"
    );
    let (code, _, err) = arpc(&["check", "tests/ui/ARP1123_dataset_mismatch.arpseq"]);
    assert_eq!(code, 0, "{err}");
    // a spec of another dataset format cannot be checked against a store
    let (code, _, err) = arpc(&["check", "specs/aloha.arpseq", "--data", real]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("only `zarr_replay` datasets"), "{err}");
}

/// A helper of the training test, which has a checkpoint to serve (in a
/// `cfg(test)` module, so that it may unwrap as tests do).
#[cfg(test)]
#[cfg(feature = "runtime")]
mod serving {
    use super::*;

    /// `arpc serve CKPT`: a hello line, then an answer a request line, errors
    /// included, on stdin and stdout and over TCP (`--listen`).
    pub fn serve_answers_requests(ckpt: &str) {
        use std::io::{BufRead, BufReader, Write};
        let request = r#"{"id": 1, "fields": {"state": [[222, 97, 222, 200, 0.5]], "action": [[222, 97]]}, "greedy": true}"#;
        let exchange =
            |input: &mut dyn Write, output: &mut dyn BufRead| -> Vec<serde_json::Value> {
                let mut got = Vec::new();
                let mut line = String::new();
                for text in ["", request, "not json", ""] {
                    if !text.is_empty() {
                        writeln!(input, "{text}").unwrap();
                        input.flush().unwrap();
                    }
                    if got.is_empty() || !text.is_empty() {
                        line.clear();
                        output.read_line(&mut line).unwrap();
                        got.push(serde_json::from_str(&line).unwrap());
                    }
                }
                got
            };
        let check = |got: &[serde_json::Value]| {
            assert_eq!(got.len(), 3, "{got:?}");
            assert_eq!(got[0]["spec"], "tiny_state", "{}", got[0]);
            assert_eq!(got[1]["id"], 1, "{}", got[1]);
            assert!(
                !got[1]["execute"].as_array().unwrap().is_empty(),
                "{}",
                got[1]
            );
            assert!(
                got[2]["error"]
                    .as_str()
                    .unwrap()
                    .contains("request 2 is not JSON"),
                "{}",
                got[2]
            );
        };
        // `arpc serve ARGS` on pipes: the process, its input and its output
        let spawn = |args: &[&str]| {
            let mut child = Command::new(env!("CARGO_BIN_EXE_arpc"))
                .args([&["serve"], args].concat())
                .stdin(std::process::Stdio::piped())
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap();
            let stdin = child.stdin.take().unwrap();
            let stdout = BufReader::new(child.stdout.take().unwrap());
            (child, stdin, stdout)
        };
        let (mut child, mut stdin, mut stdout) = spawn(&[ckpt]);
        check(&exchange(&mut stdin, &mut stdout));
        // a line over 64 MiB is refused unread (and skipped without being
        // held), and the next request is answered
        let long = vec![b'x'; (64 << 20) + 1000];
        stdin.write_all(&long).unwrap();
        writeln!(stdin, "\n{request}").unwrap();
        stdin.flush().unwrap();
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        assert!(
            line.contains("a request line is at most 67108864 bytes"),
            "{line}"
        );
        line.clear();
        stdout.read_line(&mut line).unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        assert_eq!(v["id"], 1, "{line}");
        drop(stdin); // the end of the input ends the server
        assert!(child.wait().unwrap().success());

        // a deployment's limits: the hello line gives them, every answered
        // action lies inside
        let (mut child, mut stdin, mut stdout) = spawn(&[ckpt, "--limits", "action=200..210"]);
        let sampled = request.replace(r#""greedy": true"#, r#""seed": 4"#);
        writeln!(stdin, "{request}\n{sampled}").unwrap();
        drop(stdin);
        let lines: Vec<serde_json::Value> = (&mut stdout)
            .lines()
            .map(|l| serde_json::from_str(&l.unwrap()).unwrap())
            .collect();
        assert_eq!(lines.len(), 3, "{lines:?}");
        assert_eq!(
            lines[0]["fields"]["action"]["limits"],
            serde_json::json!([[200.0, 210.0], [200.0, 210.0]]),
            "{}",
            lines[0]
        );
        for a in &lines[1..] {
            let xs: Vec<f64> = a["tokens"]["action"]
                .as_array()
                .unwrap_or_else(|| panic!("{a}"))
                .iter()
                .flat_map(|v| v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
                .collect();
            assert!(
                xs.len() == 32 && xs.iter().all(|x| (199.999..=210.001).contains(x)),
                "{a}"
            );
        }
        assert!(child.wait().unwrap().success());

        let mut child = Command::new(env!("CARGO_BIN_EXE_arpc"))
            .args(["serve", ckpt, "--listen", "127.0.0.1:0"])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut stderr = BufReader::new(child.stderr.take().unwrap());
        let mut line = String::new();
        stderr.read_line(&mut line).unwrap();
        // "serving `tiny_state` at 127.0.0.1:PORT: one client at a time, ..."
        let addr = line
            .split(" at ")
            .nth(1)
            .and_then(|r| r.split(": ").next())
            .unwrap_or_default()
            .to_string();
        // two clients one after the other
        for _ in 0..2 {
            let stream = std::net::TcpStream::connect(&addr)
                .unwrap_or_else(|e| panic!("{addr}: {e} ({line})"));
            let mut reader = BufReader::new(stream.try_clone().unwrap());
            let mut writer = stream;
            check(&exchange(&mut writer, &mut reader));
        }
        // a client that falls silent (a controller that crashed, a dropped
        // link) holds the server only until the next one connects: that one
        // takes over, and the silent one's connection is closed
        let silent = std::net::TcpStream::connect(&addr).unwrap();
        let mut silent = BufReader::new(silent);
        let mut hello = String::new();
        silent.read_line(&mut hello).unwrap();
        assert!(hello.contains("tiny_state"), "{hello}");
        let stream = std::net::TcpStream::connect(&addr).unwrap();
        // (a server that kept serving the silent one fails here, not hangs)
        stream
            .set_read_timeout(Some(std::time::Duration::from_secs(120)))
            .unwrap();
        let mut reader = BufReader::new(stream.try_clone().unwrap());
        let mut writer = stream;
        check(&exchange(&mut writer, &mut reader));
        let mut rest = String::new();
        assert_eq!(silent.read_line(&mut rest).unwrap(), 0, "{rest}");
        drop(writer);
        // the Python client of examples/, over TCP, then spawning the
        // server itself: its example calls, checked by its `--check`
        let step = r#"{"state": [230, 240, 222, 200, 0.5], "action": [231, 242]}"#;
        let client = |args: &[&str]| {
            let out = Command::new("python3")
                .arg("examples/serve_client.py")
                .args(args)
                .args(["--check", "--step", step])
                .current_dir(env!("CARGO_MANIFEST_DIR"))
                .output()
                .unwrap();
            let (stdout, stderr) = (
                String::from_utf8_lossy(&out.stdout).into_owned(),
                String::from_utf8_lossy(&out.stderr).into_owned(),
            );
            assert!(out.status.success(), "{stdout}{stderr}");
            assert!(
                stdout.starts_with("ok: `tiny_state` executes 8 values"),
                "{stdout}"
            );
            // its box on `action` was checked, not skipped
            assert!(
                stdout.trim_end().ends_with(", 1 field(s) narrowed"),
                "{stdout}"
            );
        };
        client(&["--address", &addr]);
        let _ = child.kill();
        let _ = child.wait();
        client(&["--arpc", env!("CARGO_BIN_EXE_arpc"), ckpt]);
        // a checkpoint that does not load is refused before the server starts
        let (code, _, err) = arpc(&["serve", "tests/data/tiny_state.arpseq"]);
        assert_eq!(code, 1);
        assert!(err.contains("tiny_state.arpseq"), "{err}");
    }
}

/// `arpc data`: what a replay buffer holds, read whole, with dimensions that
/// never change pointed out and bad values named.
#[cfg(feature = "runtime")]
#[test]
fn data_summarises_a_replay_buffer() {
    let real = "../shared/data/pusht/pusht_cchi_v7_replay.zarr";
    // (the images are left out: a debug build reads them for minutes)
    let (code, out, err) = arpc(&["data", real, "--fields", "action,keypoint"]);
    assert_eq!(code, 0, "{err}");
    for want in [
        "episodes    206, 25650 steps; 49 to 246 steps long",
        "action      [2] a step: min [12, 25] max [511, 511]",
        "keypoint    [9, 2] a step (18 values), over all of them: min",
    ] {
        assert!(out.contains(want), "{want}: {out}");
    }
    assert!(!out.contains("img") && !out.contains("state"), "{out}");
    // the states drawn as scenes: how the demonstrations end
    let (code, out, err) = arpc(&["data", real, "--fields", "state"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("last recorded state 0.772 to 0.901 (median 0.850), 0 of 206 above 0.95")
            && out.contains("lowest: episodes 153 (0.772)"),
        "{out}"
    );
    let (code, _, err) = arpc(&["data", real, "--fields", "actions"]);
    assert_eq!(code, 1);
    assert!(
        err.contains("`data/actions`: missing (the store has"),
        "{err}"
    );
    let dir = std::env::temp_dir().join(format!("arpc-cli-data-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // the second dimension never changes; one episode of 3 steps, one of 2
    let field = |values: Vec<f32>| arpc_runtime::data::Field {
        shape: vec![5, 2],
        data: values,
    };
    let steady = field(vec![1.0, 7.0, 2.0, 7.0, 3.0, 7.0, 4.0, 7.0, 5.0, 7.0]);
    let store = dir.join("steady.zarr");
    arpc_runtime::data::write_replay_buffer(&store, &[("action", &steady)], &[3, 5]).unwrap();
    let (code, out, err) = arpc(&["data", &store.to_string_lossy(), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["episode_length"]["min"], 2);
    assert_eq!(v["fields"]["action"]["mean"], serde_json::json!([3.0, 7.0]));
    assert_eq!(
        v["fields"]["action"]["constant_dimensions"],
        serde_json::json!([1])
    );
    let (_, out, _) = arpc(&["data", &store.to_string_lossy()]);
    assert!(out.contains("never changes in dimension 1"), "{out}");
    // an episode filmed: a frame a recorded step; a store without Push-T
    // states, or an episode past the last, refused
    let films = dir.join("films").to_string_lossy().into_owned();
    let (code, out, err) = arpc(&["data", real, "--video", "0", "--out", &films]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("episode 0: 161 steps (rows 0..161), coverage"),
        "{out}"
    );
    let gif = std::fs::File::open(dir.join("films").join("episode-0.gif")).unwrap();
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let mut frames = options.read_info(gif).unwrap();
    let mut n = 0;
    while let Some(f) = frames.read_next_frame().unwrap() {
        // what a frame shows: the scene drawn from the recorded state, and
        // beside it the store's own camera image of the same step; the block
        // and the agent stand at the same place in both
        if n % 40 == 0 {
            let (w, h) = (usize::from(f.width), usize::from(f.height));
            assert_eq!(f.buffer.len(), w * h * 4, "frame {n}");
            let px = |x: usize, y: usize| &f.buffer[(y * w + x) * 4..(y * w + x) * 4 + 3];
            for (colour, what, least) in [
                ([143u8, 163, 184], "the block", 300),
                ([65, 105, 225], "the agent", 20),
            ] {
                // the pixels of that colour in one half of the scene, below
                // the two lines of text
                let centroid = |x0: usize| {
                    let (mut sx, mut sy, mut count) = (0.0, 0.0, 0usize);
                    for y in 20..h {
                        for x in x0..x0 + 192 {
                            let c = px(x, y);
                            if c.iter().zip(colour).all(|(&a, b)| a.abs_diff(b) <= 24) {
                                sx += x as f64 - x0 as f64;
                                sy += y as f64;
                                count += 1;
                            }
                        }
                    }
                    assert!(
                        count >= least,
                        "frame {n}: {count} pixels of {what} at x {x0}"
                    );
                    (sx / count as f64, sy / count as f64)
                };
                let (drawn, recorded) = (centroid(0), centroid(196));
                assert!(
                    (drawn.0 - recorded.0).abs() < 4.0 && (drawn.1 - recorded.1).abs() < 4.0,
                    "frame {n}: {what} drawn at {drawn:?}, the store's image shows it at \
                     {recorded:?}"
                );
            }
        }
        n += 1;
    }
    assert_eq!(n, 161);
    let (code, _, err) = arpc(&["data", real, "--video", "206", "--out", &films]);
    assert_eq!(code, 1);
    assert!(err.contains("holds episodes 0 to 205"), "{err}");
    let (code, _, err) = arpc(&["data", &store.to_string_lossy(), "--video", "0"]);
    assert_eq!(code, 1);
    assert!(err.contains("has none"), "{err}");
    // a NaN is named with its array and row
    let mut bad = steady.clone();
    bad.data[6] = f32::NAN;
    let store = dir.join("nan.zarr");
    arpc_runtime::data::write_replay_buffer(&store, &[("action", &bad)], &[3, 5]).unwrap();
    let (code, _, err) = arpc(&["data", &store.to_string_lossy()]);
    assert_eq!(code, 1);
    assert!(err.contains("data/action") && err.contains("NaN"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
