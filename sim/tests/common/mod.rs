//! Shared by the gym-pusht comparison tests: runs `gym_pusht_replay.py`.

use std::io::Write;
use std::process::{Command, Stdio};

use serde_json::Value;

fn python() -> String {
    std::env::var("ARPC_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

/// Runs the replay script; panics with the install command when gym-pusht is missing.
pub fn gym_replay(request: &Value) -> Vec<Value> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/gym_pusht_replay.py");
    let probe = Command::new(python())
        .args(["-c", "import gym_pusht"])
        .output();
    match probe {
        Ok(out) if out.status.success() => {}
        _ => panic!(
            "gym-pusht is not importable by `{}`: run `pip install gym-pusht==0.1.8` (CI's .ci/run does)",
            python()
        ),
    }
    let mut child = Command::new(python())
        .arg(script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(request.to_string().as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "gym-pusht replay failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice::<Vec<Value>>(&out.stdout).unwrap()
}
