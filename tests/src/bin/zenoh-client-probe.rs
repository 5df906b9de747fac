//! A bare Zenoh client for the remote-host tests: opens a session with the configuration file
//! given (JSON5) and exits 0 if the learner let it in, 1 if not. It logs in with whatever the
//! file says — in the tests, nothing.

use zenoh::Wait;

fn main() {
    let path = std::env::args().nth(1).expect("a Zenoh configuration file");
    let config = zenoh::Config::from_file(&path).expect("a valid Zenoh configuration");
    match zenoh::open(config).wait() {
        Ok(session) => {
            println!("session opened: {}", session.zid());
        }
        Err(e) => {
            eprintln!("no session: {e}");
            std::process::exit(1);
        }
    }
}
