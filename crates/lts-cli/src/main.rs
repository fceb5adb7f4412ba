//! `lts`: long-term stability of LiDAR archives. See `lts --help`.

mod cli;
mod commands;
mod memory;
mod progress;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    // Every lts crate at info (warn with --quiet), dependencies only when they warn: a target
    // directive matches by prefix, so `lts` covers lts_cli, lts_prep and any crate added later.
    let filter = if args.quiet { "warn" } else { "warn,lts=info" };
    let env = tracing_subscriber::EnvFilter::try_from_env("LTS_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(filter));
    tracing_subscriber::fmt()
        .with_env_filter(env)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .without_time()
        .init();
    if let Some(n) = args.threads
        && let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .thread_name(|i| format!("lts-worker-{i}"))
            .build_global()
    {
        eprintln!("error: --threads: {e}");
        return ExitCode::from(2);
    }
    // Commands that run the network: keep freed tensor buffers for the next step.
    if matches!(
        args.command,
        cli::Command::Train(_)
            | cli::Command::Predict(_)
            | cli::Command::Run(_)
            | cli::Command::Demo(_)
            | cli::Command::Bench(cli::BenchArgs {
                what: cli::BenchWhat::Model { .. },
                ..
            })
    ) {
        memory::keep_freed_blocks();
    }
    let result = commands::run(args);
    // For benchmarks that run lts as a child: its own peak memory, which the parent cannot
    // read once it has exited.
    if std::env::var_os("LTS_REPORT_PEAK_MEMORY").is_some()
        && let Some(kib) = memory::peak_resident_kib()
    {
        eprintln!("lts: peak resident memory {kib} KiB");
    }
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if is_broken_pipe(&e) {
                return ExitCode::SUCCESS;
            }
            // One line: the chain of causes joined, the outermost first.
            let mut msg = e.to_string();
            for cause in e.chain().skip(1) {
                let c = cause.to_string();
                if !msg.contains(&c) {
                    msg.push_str(": ");
                    msg.push_str(&c);
                }
            }
            eprintln!("error: {}", msg.replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
