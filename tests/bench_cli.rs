//! Black-box test of `magail bench pipeline`: real `train` and `launch` child processes on
//! the tiny preset (learner and actor on 127.0.0.1), figures read back from the JSON.

use std::process::Command;

#[test]
fn pipeline_bench_measures_in_process_and_launch_and_prints_the_ratio() {
    let dir = tempfile::tempdir().expect("tmp");
    let json = dir.path().join("pipeline.json");
    let out = Command::new(env!("CARGO_BIN_EXE_magail"))
        .args([
            "bench",
            "pipeline",
            "--preset",
            "tiny",
            "--iterations",
            "2",
            "--actors",
            "1",
            "--json",
        ])
        .arg(&json)
        .current_dir(dir.path())
        .output()
        .expect("the magail binary runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("ratio to in-process"), "{stdout}");
    assert!(stdout.contains("load average"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("JSON");
    let setups = v["setups"].as_array().expect("setups");
    assert_eq!(setups.len(), 2);
    assert_eq!(setups[0]["setup"], "in-process");
    assert_eq!(setups[1]["setup"], "launch --actors 1");
    assert_eq!(setups[0]["ratio_to_in_process"], 1.0);
    for s in setups {
        assert!(s["frames_per_sec"]["median"].as_f64().expect("median") > 0.0);
        assert!(s["frames_per_iteration"].as_f64().expect("frames") > 0.0);
    }
    assert!(v["machine"]["cores"].as_u64().expect("cores") >= 1);
}
