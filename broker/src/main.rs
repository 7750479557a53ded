//! `mlcd`: parse the command line, run the command, print the error chain once, exit 0/1/2.

use clap::Parser;
use mlcd_broker::cli::{Cli, Command};
use mlcd_broker::command;
use mlcd_broker::exit_codes;

fn main() {
    // Like other Unix tools, end quietly when the reader of stdout goes away (`mlcd check | head`)
    // instead of panicking on a broken pipe.
    // SAFETY: called first thing in main, before any thread exists; SIG_DFL is always valid.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { exit_codes::BAD_INPUT } else { exit_codes::SUCCESS };
            let _ = e.print();
            std::process::exit(code);
        }
    };
    if cli.verbose && std::env::var_os(mlcd_agents::log::FILTER_ENV).is_none() {
        // Still single-threaded: nothing reads the environment concurrently. Children
        // (process mode) inherit it, threads (thread mode) read it.
        std::env::set_var(mlcd_agents::log::FILTER_ENV, "mlcd=debug");
    }
    let result = match &cli.command {
        Command::Check(a) => command::check::run(a),
        Command::Generate(a) => command::generate::run(a),
        Command::Plan(a) => command::plan::run(a),
        Command::Sim(a) => command::sim::run(a),
        Command::Report(a) => command::report::run(a),
        Command::Run(a) => command::run::run(a),
        Command::Replay(a) => command::replay::run(a),
        Command::Bench(crate_bench) => command::bench::run(crate_bench),
        Command::Schema(a) => command::schema::run(a),
        Command::Host(a) => mlcd_broker::hosts::hook::host(a),
        Command::Node(a) => command::node::run(a),
        Command::Launcher(a) => mlcd_broker::launch::launcher::serve(&a.spec, &a.logs),
        Command::Sentinel(a) => Ok(mlcd_broker::launch::sentinel::run(&a.run_id, &a.out, &a.mode, a.host.as_deref())),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("mlcd: {e}");
            std::process::exit(e.exit_code());
        }
    }
}
