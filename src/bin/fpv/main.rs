//! `fpv`: collect demonstrations, train, evaluate and report (see README.md).
//!
//! This file only parses the command line and hands each subcommand to its own module.

use clap::{Parser, Subcommand};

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
}

fn main() {
    let cli = Cli::parse();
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
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
