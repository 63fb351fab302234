//! The mean of a run's GAIL iterates as one policy: loads checkpoints FROM..=TO of a run
//! (with its config and demos), averages the policies' parameters, gives the mean to the last
//! state and rebuilds its global memory with the averaged encoder (MA-GAIL; the iterates'
//! memories hold different demos, so they cannot be averaged), and writes a checkpoint that
//! `magail eval --run RUN_DIR --checkpoint OUT` evaluates.
//!
//! With DRAW the memory's demos are drawn by a generator seeded DRAW instead of the state's;
//! with DEMOS the memory is written from that many demos (`[model] global_demos`: a window of
//! k_G / DEMOS frames of each at a random start) instead of the run's own count. (Session 22's
//! DEMOS figures in RESULTS.md came from c3eca62, where the window was each demo's first frames.)
//!
//!     cargo run --release -p magail-bench --example average_iterates RUN_DIR FROM TO OUT [DRAW [DEMOS]]

use magail_learner::checkpoint::{checkpoint_path, decode, encode};
use magail_learner::config::TrainConfig;
use magail_learner::data::ExpertData;
use magail_model::config::{ModelConfig, PolicyKind};
use magail_model::params::ModuleExt;
use magail_sim::demo::DemoSet;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (dir, from, to, out, draw, demos) = match args.as_slice() {
        [d, f, t, o] => (d, f, t, o, None, None),
        [d, f, t, o, r] => (d, f, t, o, Some(r.parse::<u64>()?), None),
        [d, f, t, o, r, n] => (
            d,
            f,
            t,
            o,
            Some(r.parse::<u64>()?),
            Some(n.parse::<usize>()?),
        ),
        _ => return Err("usage: average_iterates RUN_DIR FROM TO OUT [DRAW [DEMOS]]".into()),
    };
    let dir = PathBuf::from(dir);
    let (from, to): (usize, usize) = (from.parse()?, to.parse()?);
    if from > to {
        return Err(format!("FROM {from} is after TO {to}").into());
    }
    let cfg: TrainConfig = serde_json::from_slice(&std::fs::read(dir.join("config.json"))?)?;
    let load = |k: usize| -> Result<_, Box<dyn std::error::Error>> {
        let path = checkpoint_path(&dir, k);
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(decode(&bytes, &cfg)?)
    };
    let mut state = load(to)?;
    let mut mean = vec![0.0; state.policy.num_params()];
    for k in from..=to {
        for (m, v) in mean.iter_mut().zip(load(k)?.policy.flat_params()) {
            *m += v;
        }
    }
    let n = (to - from + 1) as f64;
    mean.iter_mut().for_each(|m| *m /= n);
    state
        .policy
        .set_flat_params(&mean)
        .map_err(|e| format!("{e:?}"))?;
    let config = state.policy.config().clone();
    if config.kind == PolicyKind::Magail && config.use_global {
        let data = ExpertData::from_demos(&DemoSet::load(&dir.join("demos.bin"))?);
        let mut rng = draw.map_or_else(|| state.rng.clone(), magail_rng::Rng::new);
        let written = ModelConfig {
            global_demos: demos.or(config.global_demos),
            ..config.clone()
        };
        let (gobs, n) = data.global_batch(&written, &mut rng);
        state.policy.rebuild_global(&gobs, n);
    }
    std::fs::write(out, encode(&state)?)?;
    println!(
        "{}: the mean of iterations {from}..={to} ({} parameters) -> {out}",
        dir.display(),
        mean.len()
    );
    Ok(())
}
