//! `VecEnv` with one thread steps on the caller's thread: not on rayon's global pool, which the
//! network uses (a process's own file: it sets up the global pool).

use std::sync::Arc;
use std::sync::mpsc;
use std::time::Duration;

use sim::{SimConfig, StepBuffers, VecEnv, WorldParams};

#[test]
fn one_thread_steps_on_the_callers_thread_while_the_global_pool_is_busy() {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global()
        .unwrap();
    // The global pool's only thread waits until the step is done.
    let (release, blocked) = mpsc::channel::<()>();
    rayon::spawn(move || blocked.recv().unwrap());
    let (done, finished) = mpsc::channel();
    std::thread::spawn(move || {
        let params = Arc::new(WorldParams::new(SimConfig::default()).unwrap());
        let mut env = VecEnv::new(params, 64, 1, 0, 1).unwrap();
        let (o, s, r, d) = env.buffer_lengths();
        let (mut obs, mut shared, mut rewards) = (vec![0.0; o], vec![0.0; s], vec![0.0; r]);
        let (mut active, mut dones) = (vec![0; r], vec![0; d]);
        let out = StepBuffers {
            obs: &mut obs,
            shared_obs: &mut shared,
            rewards: &mut rewards,
            active: &mut active,
            dones: &mut dones,
        };
        done.send(env.step(&vec![1; r], out).is_ok()).unwrap();
    });
    let stepped = finished.recv_timeout(Duration::from_secs(30));
    release.send(()).unwrap();
    assert_eq!(stepped, Ok(true), "the step waited for rayon's global pool");
}
