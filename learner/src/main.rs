//! The `relform` command line: parses arguments and hands them to the library.

fn main() -> anyhow::Result<()> {
    learner::cli::run(std::env::args_os())
}
