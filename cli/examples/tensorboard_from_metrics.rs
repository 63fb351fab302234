//! Writes a TensorBoard event file into each run directory given, from its `metrics.jsonl`
//! (one event per GAIL iteration; `magail_learner::tensorboard`). For runs made before the
//! training loop wrote events itself, and for the Python package's test of the format.
//!
//! `cargo run --release -p magail --example tensorboard_from_metrics -- RUN_DIR...`

use magail_learner::tensorboard::TbWriter;
use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    let dirs: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    if dirs.is_empty() {
        eprintln!("usage: tensorboard_from_metrics RUN_DIR...");
        return ExitCode::from(2);
    }
    for dir in &dirs {
        match TbWriter::from_metrics_log(dir) {
            Ok(w) => println!("{}", w.path().display()),
            Err(e) => {
                eprintln!("tensorboard_from_metrics: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    ExitCode::SUCCESS
}
