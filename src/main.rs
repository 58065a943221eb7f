//! The `reflectrig` binary: parses the command line and hands each subcommand to the
//! library. Exit status: 0 done, 1 failed, 2 bad input or a subcommand not built yet.

use std::path::Path;
use std::process::ExitCode;

use clap::Parser;
use reflectrig::cli::{self, Cli, Command};
use reflectrig::rig::RigConfig;

/// The small simulated rig, built in so that `demo` runs from any directory.
const SIM_SMALL: &str = include_str!("../rig-configs/sim-small.toml");

fn main() -> ExitCode {
    let cli = Cli::parse();
    cli::logging::init(cli.log_format);
    match run(cli.command) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn run(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::CheckConfig { file } => Ok(match RigConfig::load(&file) {
            Ok(config) => {
                print!("{}", cli::check_config::summary(&config));
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(2)
            }
        }),
        Command::Demo { out: _ } => {
            let config = RigConfig::parse(Path::new("rig-configs/sim-small.toml"), SIM_SMALL)?;
            println!("reflectrig demo: the simulated rig it will capture\n");
            print!("{}", cli::check_config::summary(&config));
            println!(
                "\nNot built yet: the simulated world (issue 3), capture (issue 4), \
                 reconstruction and evaluation (issue 5), compression and relighting (issue 6).\n\
                 The demo will run the whole chain on this rig as each lands."
            );
            Ok(ExitCode::SUCCESS)
        }
        other => {
            let (name, issue) = cli::not_built(&other).unwrap_or(("this subcommand", "a later issue"));
            eprintln!("reflectrig {name}: not built yet; it comes with {issue}. Nothing was done.");
            Ok(ExitCode::from(2))
        }
    }
}
