//! `ridematch`: parse the command line and dispatch to its subcommand (`cli/`).

mod cli;

use anyhow::Result;
use clap::Parser;
use cli::{Cli, Command};

fn main() {
    let cli = match cli::ros_args::take_ros_args(std::env::args_os().collect()) {
        Ok(argv) => Cli::parse_from(argv),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    };
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Calibrate(args) => cli::calibrate::run(args),
        Command::Simulate(args) => cli::simulate::simulate(args),
        Command::Reproduce(a) => {
            cli::simulate::reproduce(&a.scenarios, a.episodes, a.seed, a.out.as_deref(), &a.data)
        }
        Command::TuneRule(args) => cli::tune::tune(args),
        Command::TunePairing(args) => cli::tune::tune_pairing(args),
        Command::Figures(args) => cli::figures::run(args),
        Command::Headroom(args) => cli::headroom::headroom(args),
        Command::Match(args) => cli::match_batch::run(args),
        Command::Map(args) => cli::mapfig::run(args),
        Command::Bench(args) => cli::bench::run(args),
        Command::Results(args) => cli::results::run(args),
        #[cfg(feature = "rl")]
        Command::Train(args) => cli::train::train(args),
        Command::Evaluate(args) => cli::evaluate::evaluate(args),
        Command::Topics => {
            print!("{}", ridematch::protocol::topics::markdown_table());
            Ok(())
        }
        Command::SecurityDocuments(a) => {
            cli::security::security_documents(&a.out, &a.deny, &a.not_before, &a.not_after)
        }
        #[cfg(feature = "ros")]
        Command::Node(cmd) => cli::node::node(cmd),
    }
}
