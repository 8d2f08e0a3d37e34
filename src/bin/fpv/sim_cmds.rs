//! `fpv tasks` and `fpv expert`: list the 24 tasks; measure the scripted experts.

use anyhow::Context as _;
use clap::Args;
use fpvnet::sim::{self, Split};

/// Arguments of `fpv expert`.
#[derive(Args, Debug)]
pub struct ExpertArgs {
    /// Task name (see `fpv tasks`), or `all` for every task.
    #[arg(long)]
    pub task: String,
    /// Number of episodes per task.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Which kitchens and objects: train or eval.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// First episode seed; episode i uses seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one line per episode.
    #[arg(long)]
    pub verbose: bool,
}

/// Print the 24 tasks with group and horizon.
pub fn tasks() -> anyhow::Result<()> {
    println!("{:<24} {:<8} {:>7}", "task", "group", "horizon");
    for t in sim::all_tasks() {
        println!("{:<24} {:<8} {:>7}", t.name, t.group, t.horizon);
    }
    Ok(())
}

/// Run the expert for N episodes and print the success rate and mean episode length.
pub fn expert(a: &ExpertArgs) -> anyhow::Result<()> {
    let split: Split = a.split.parse()?;
    let names: Vec<&str> = if a.task == "all" {
        sim::all_tasks().iter().map(|t| t.name).collect()
    } else {
        vec![sim::task_by_name(&a.task)?.name]
    };
    if a.episodes == 0 {
        anyhow::bail!("--episodes must be at least 1 (found 0)");
    }
    println!("{:<24} {:>6} {:>9} {:>9} {:>9}", "task", "split", "episodes", "success", "mean_len");
    for name in names {
        let mut ok = 0usize;
        let mut len = 0usize;
        for i in 0..a.episodes {
            let seed = a.seed + i as u64;
            let o = sim::run_expert_episode(name, seed, split).with_context(|| format!("{name} seed {seed}"))?;
            if a.verbose {
                println!("  {name} seed {seed}: success={} steps={}", o.success, o.steps);
            }
            ok += o.success as usize;
            len += o.steps;
        }
        println!(
            "{:<24} {:>6} {:>9} {:>8.0}% {:>9.1}",
            name,
            split,
            a.episodes,
            100.0 * ok as f64 / a.episodes as f64,
            len as f64 / a.episodes as f64
        );
    }
    Ok(())
}
