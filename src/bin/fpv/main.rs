//! `fpv`: collect demonstrations, train, evaluate and report (see README.md).
//!
//! This file only parses the command line and hands each subcommand to its own module.

use clap::{Parser, Subcommand};

#[cfg(feature = "sim")]
mod collect;
mod embed;
#[cfg(feature = "sim")]
mod learn;
#[cfg(feature = "sim")]
mod render;
#[cfg(feature = "sim")]
mod replay;
#[cfg(feature = "sim")]
mod sim_cmds;
#[cfg(feature = "sim")]
mod study;

#[derive(Parser)]
#[command(name = "fpv", version, about = "FPV-Net: point cloud + RGB imitation learning")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Show which compute device would be used (FPV_DEVICE=cpu|gpu|auto).
    Device,
    /// Print the frozen text encoder's embedding of each text, one JSON array per line.
    Embed(embed::EmbedCmd),
    /// Collect expert demonstrations into an HDF5 file (robomimic layout).
    #[cfg(feature = "sim")]
    Collect(collect::CollectArgs),
    /// Render a kitchen's cameras, depths and point cloud to PNG files.
    #[cfg(feature = "sim")]
    Render(render::RenderArgs),
    /// Replay a stored demo's states and write a GIF of one camera.
    #[cfg(feature = "sim")]
    Replay(replay::ReplayArgs),
    /// List the 24 tasks with their group and horizon.
    #[cfg(feature = "sim")]
    Tasks,
    /// Run the scripted expert and report its success rate.
    #[cfg(feature = "sim")]
    Expert(sim_cmds::ExpertArgs),
    /// Train a policy (FPV-Net or a comparison model) on HDF5 demos.
    #[cfg(feature = "sim")]
    Train(learn::TrainCmd),
    /// Evaluate a trained policy by rollouts and write the success table and chart.
    #[cfg(feature = "sim")]
    Eval(learn::EvalCmd),
    /// Compare a trained policy's actions with its demos' on the demos' own observations (open loop).
    #[cfg(feature = "sim")]
    Fit(learn::FitCmd),
    /// Run a study plan's grid of (variant, seed) cells and write the comparison table and chart.
    #[cfg(feature = "sim")]
    Study(study::StudyCmd),
    /// Any other name: without the simulator, explains how to get the simulator's commands.
    #[cfg(not(feature = "sim"))]
    #[command(external_subcommand)]
    WithoutSim(Vec<String>),
}

/// The subcommands that need MuJoCo (the `sim` feature).
#[cfg(not(feature = "sim"))]
const SIM_COMMANDS: [&str; 9] = ["collect", "render", "replay", "tasks", "expert", "train", "eval", "fit", "study"];

fn main() {
    let cli = Cli::parse();
    // An unknown FPV_DEVICE is an error for every command, not only for those that compute.
    if let Ok(v) = std::env::var("FPV_DEVICE") {
        if !matches!(v.trim().to_ascii_lowercase().as_str(), "cpu" | "gpu" | "auto" | "") {
            eprintln!("error: FPV_DEVICE={v:?}: expected one of cpu, gpu, auto (or unset)");
            std::process::exit(2);
        }
    }
    let result: anyhow::Result<()> = match cli.command {
        Command::Device => {
            let dev = fpvnet::Device::from_env();
            match dev {
                Ok(d) => {
                    println!("{}", d.describe());
                    Ok(())
                }
                Err(e) => Err(e.into()),
            }
        }
        Command::Embed(a) => embed::run(&a),
        #[cfg(feature = "sim")]
        Command::Collect(a) => collect::run(&a),
        #[cfg(feature = "sim")]
        Command::Render(a) => render::run(&a),
        #[cfg(feature = "sim")]
        Command::Replay(a) => replay::run(&a),
        #[cfg(feature = "sim")]
        Command::Tasks => sim_cmds::tasks(),
        #[cfg(feature = "sim")]
        Command::Expert(a) => sim_cmds::expert(&a),
        #[cfg(feature = "sim")]
        Command::Train(a) => learn::run_train(&a),
        #[cfg(feature = "sim")]
        Command::Fit(a) => learn::run_fit(&a),
        #[cfg(feature = "sim")]
        Command::Eval(a) => learn::run_eval(&a),
        #[cfg(feature = "sim")]
        Command::Study(a) => study::run(&a),
        #[cfg(not(feature = "sim"))]
        Command::WithoutSim(args) => {
            let name = args.first().map(String::as_str).unwrap_or("");
            if SIM_COMMANDS.contains(&name) {
                Err(anyhow::anyhow!(
                    "`fpv {name}` needs the MuJoCo simulator, and this fpv was built without it; build it with `make build` \
                     (or `bash scripts/fetch_mujoco.sh && cargo build --release --features sim --bin fpv`)"
                ))
            } else {
                Err(anyhow::anyhow!("unknown command {name:?}; see `fpv --help`"))
            }
        }
    };
    if let Err(e) = result {
        eprintln!("error: {}", error_chain(&e));
        std::process::exit(1);
    }
}

/// The error and its causes joined by ": ", leaving out a cause whose text the message already
/// holds (error types that print their source in their own message would repeat it, e.g. "No
/// such file or directory (os error 2)" twice).
fn error_chain(e: &anyhow::Error) -> String {
    let mut msg = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !msg.contains(&c) {
            msg.push_str(": ");
            msg.push_str(&c);
        }
    }
    msg
}
