//! `cargo run --release -p magail-model --example bench_model [preset] [batch] [iters]`
use magail_bench::model::bench_policy_step;
use magail_model::config::ModelConfig;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let presets: Vec<String> = match args.get(1) {
        Some(p) => vec![p.clone()],
        None => vec!["quick".into(), "paper".into()],
    };
    let batch = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(16);
    let iters = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(300);
    for p in presets {
        match ModelConfig::preset(&p) {
            Some(cfg) => {
                println!("{}", bench_policy_step(&cfg, batch, iters));
                if std::env::var_os("BENCH_TRAIN").is_some() {
                    println!("{}", magail_bench::model::bench_train_step(&cfg, 4, 500));
                    let demos = (cfg.global_slots / 500).max(1);
                    println!(
                        "global memory build ({demos} demos, f64): {:.2} s",
                        magail_bench::model::bench_global_build(&cfg, demos)
                    );
                }
            }
            None => eprintln!("unknown preset {p}"),
        }
    }
}
