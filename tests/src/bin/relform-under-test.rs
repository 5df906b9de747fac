//! The `relform` command line, built inside this package so its tests can run it as a process
//! (Cargo only tells a package's tests where that package's own binaries are).

fn main() -> anyhow::Result<()> {
    learner::cli::run(std::env::args_os())
}
