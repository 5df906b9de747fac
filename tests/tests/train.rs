//! `relform train`, `eval`, `render` and `plot` end to end: a seeded run that must learn, a run
//! killed with SIGKILL and resumed, and the errors a user can provoke.

mod common;

use common::{TINY_TRAINING, json_lines, relform, run_files, scratch, stdout_of, tiny_scenario};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn write_configs(dir: &Path) -> (PathBuf, PathBuf) {
    let (scenario, training) = (dir.join("scenario.toml"), dir.join("training.toml"));
    std::fs::write(&scenario, tiny_scenario(3, 3)).unwrap();
    std::fs::write(&training, TINY_TRAINING).unwrap();
    (scenario, training)
}

fn metrics(run: &Path) -> Vec<serde_json::Value> {
    json_lines(&run.join("metrics.jsonl"))
}

fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = xs.collect();
    v.iter().sum::<f64>() / v.len() as f64
}

/// The learning smoke test: seeded and in sync mode, so the run is deterministic.
#[test]
fn a_tiny_run_learns_to_hold_the_formation_then_eval_render_and_plot_use_it() {
    let dir = scratch("smoke");
    let (scenario, training) = write_configs(&dir);
    let run = dir.join("run");
    stdout_of(
        &relform()
            .args([
                "train",
                "--no-progress",
                "--seed",
                "1",
                "--total-env-steps",
                "240k",
                "--curriculum",
                "0:1M",
            ])
            .args(run_files(&scenario, &training, &run))
            .output()
            .unwrap(),
    );

    let lines = metrics(&run);
    assert_eq!(lines.len(), 300, "240 k env steps of 800 per iteration");
    let errors: Vec<f64> = lines
        .iter()
        .filter_map(|m| m["formation_error_mean"].as_f64())
        .collect();
    let (first, last) = (
        mean(errors[..10].iter().copied()),
        mean(errors[errors.len() - 10..].iter().copied()),
    );
    assert!(
        last < 0.5 * first,
        "E/G fell from {first:.3} only to {last:.3}"
    );

    // Four seeded episodes of a policy, without the fields that name it.
    let eval = |checkpoint: &Path| {
        let out = stdout_of(
            &relform()
                .args([
                    "eval",
                    "--episodes",
                    "4",
                    "--seed",
                    "7",
                    "--json",
                    "--checkpoint",
                ])
                .arg(checkpoint)
                .output()
                .unwrap(),
        );
        let mut summary: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
        summary["controller"] = serde_json::Value::Null;
        summary["label"] = serde_json::Value::Null;
        summary
    };
    let summary = eval(&run);
    assert_eq!(summary["episodes"], 4);
    for key in [
        "mean_formation_error_normalized",
        "final_formation_error_normalized",
        "collision_free_rate",
        "arrival_rate",
        "mean_progress_mps",
    ] {
        assert!(summary[key].is_number(), "{key} in {summary}");
    }
    assert!(summary["mean_formation_error_normalized"].as_f64().unwrap() < first);

    let gif = dir.join("episode.gif");
    stdout_of(
        &relform()
            .args(["render", "--checkpoint"])
            .arg(&run)
            .arg("--output")
            .arg(&gif)
            .output()
            .unwrap(),
    );
    assert!(std::fs::read(&gif).unwrap().starts_with(b"GIF89a"));

    let out = stdout_of(&relform().arg("plot").arg(&run).output().unwrap());
    assert_eq!(out.lines().count(), 5, "{out}");
    for png in out.lines() {
        assert!(std::fs::read(png).unwrap().starts_with(b"\x89PNG"), "{png}");
    }
    let groups = dir.join("groups.png");
    let mut group = std::ffi::OsString::from("tiny=");
    group.push(&run);
    stdout_of(
        &relform()
            .args(["plot", "--group"])
            .arg(&group)
            .arg("--out")
            .arg(&groups)
            .output()
            .unwrap(),
    );
    assert!(std::fs::read(&groups).unwrap().starts_with(b"\x89PNG"));

    // Fine-tuning starts from the run's networks: after one iteration that trains only the
    // critic, the new run's policy drives the same episodes exactly as the run's.
    let tuned = dir.join("tuned");
    let warm_up = dir.join("warm-up.toml");
    std::fs::write(
        &warm_up,
        format!("{TINY_TRAINING}critic_warmup_iterations = 10\n"),
    )
    .unwrap();
    stdout_of(
        &relform()
            .args([
                "train",
                "--no-progress",
                "--total-env-steps",
                "1",
                "--init-from",
            ])
            .arg(&run)
            .args(run_files(&scenario, &warm_up, &tuned))
            .output()
            .unwrap(),
    );
    assert_eq!(eval(&tuned), summary);
    let four = dir.join("four.toml");
    std::fs::write(&four, tiny_scenario(4, 4)).unwrap();
    let refused = relform()
        .args(["train", "--no-progress", "--init-from"])
        .arg(&run)
        .args(run_files(&four, &training, &dir.join("never")))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success()
            && stderr.contains("3 observation slots")
            && stderr.contains("4 observation slots"),
        "{stderr}"
    );
}

fn children(pid: u32) -> Vec<u32> {
    std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
        .unwrap_or_default()
        .split_whitespace()
        .map(|p| p.parse().unwrap())
        .collect()
}

fn alive(pid: u32) -> bool {
    // A zombie (exited, not yet reaped) counts as gone; the state follows the name in parentheses.
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|stat| {
        stat.rsplit_once(')')
            .is_some_and(|(_, rest)| !rest.trim_start().starts_with('Z'))
    })
}

fn wait_for(what: &str, limit: Duration, mut ready: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ready() {
        assert!(start.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_run_killed_between_checkpoints_resumes_where_its_checkpoint_left_off() {
    let dir = scratch("resume");
    let (scenario, training) = write_configs(&dir);
    let run = dir.join("run");
    let checkpoint = run.join("checkpoint.safetensors");
    let mut learner = relform()
        .args([
            "train",
            "--no-progress",
            "--seed",
            "2",
            "--checkpoint-every",
            "3",
            "--curriculum",
            "0:4k,1:1M",
        ])
        .args(["--total-env-steps", "1M"])
        .args(run_files(&scenario, &training, &run))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let pid = learner.id();
    // Past the second checkpoint (iteration 6) and into the next interval.
    wait_for("iteration 7", Duration::from_secs(240), || {
        metrics(&run).len() >= 7
    });
    // A second learner on the same run directory, resuming it or starting afresh, is refused
    // naming the one that holds it, and changes nothing.
    let lines_before = std::fs::read(run.join("metrics.jsonl")).unwrap();
    for second in [
        relform()
            .args(["train", "--no-progress", "--resume"])
            .arg(&run)
            .output()
            .unwrap(),
        relform()
            .args(["train", "--no-progress", "--run-dir"])
            .arg(&run)
            .output()
            .unwrap(),
    ] {
        let err = String::from_utf8_lossy(&second.stderr);
        assert!(!second.status.success());
        assert!(err.contains(&format!("pid {pid}")), "{err}");
    }
    let lines_after = std::fs::read(run.join("metrics.jsonl")).unwrap();
    assert!(
        lines_after.starts_with(&lines_before),
        "the running learner's metrics are whole"
    );
    let actors = children(pid);
    assert_eq!(actors.len(), 1, "one actor process");
    // The kill lands between checkpoints (every 3 iterations): not just after one.
    wait_for(
        "an iteration between checkpoints",
        Duration::from_secs(240),
        || !metrics(&run).len().is_multiple_of(3),
    );
    learner.kill().unwrap(); // SIGKILL
    learner.wait().unwrap();
    wait_for(
        "the orphaned actor to exit",
        Duration::from_secs(10),
        || !actors.iter().any(|&a| alive(a)),
    );

    let before =
        learner::run::checkpoint::Checkpoint::load(&checkpoint).expect("a whole checkpoint");
    let done = before.state.iteration;
    assert!(
        done >= 6 && done.is_multiple_of(3),
        "checkpointed at iteration {done}"
    );
    assert!(
        metrics(&run).len() as u64 > done,
        "the kill came between checkpoints"
    );
    assert_eq!(
        before.state.curriculum.level, 1,
        "the schedule moved to level 1 at 4 k steps"
    );
    assert!(!std::fs::read_dir(&run).unwrap().any(|e| {
        e.unwrap()
            .file_name()
            .to_string_lossy()
            .ends_with(".partial")
    }));

    let budget = before.state.env_steps + 3 * 800;
    stdout_of(
        &relform()
            .args(["train", "--no-progress", "--resume"])
            .arg(&run)
            .args(["--total-env-steps", &budget.to_string()])
            .output()
            .unwrap(),
    );
    let after = learner::run::checkpoint::Checkpoint::load(&checkpoint).unwrap();
    assert_eq!(after.state.iteration, done + 3);
    assert_eq!(after.state.env_steps, budget);
    assert_eq!(
        after.state.agent_steps,
        before.state.agent_steps + 3 * 800 * 3
    );
    // 4 epochs × 4 minibatches (the default) per iteration, for each network's optimizer.
    assert_eq!(
        after.state.adam_steps_actor,
        before.state.adam_steps_actor + 3 * 4 * 4
    );
    assert_eq!(
        after.state.adam_steps_critic,
        before.state.adam_steps_critic + 3 * 4 * 4
    );
    assert_eq!(after.state.curriculum.level, 1);
    assert_eq!(
        after.state.curriculum.steps_per_level[1],
        before.state.curriculum.steps_per_level[1] + 3 * 800
    );
    assert!(
        after.state.normalizer.debias > before.state.normalizer.debias,
        "PopArt went on"
    );
    // The metrics redo the lost iterations: one line per iteration, in order, without gaps.
    let lines = metrics(&run);
    let iterations: Vec<u64> = lines
        .iter()
        .map(|m| m["iteration"].as_u64().unwrap())
        .collect();
    assert_eq!(iterations, (1..=done + 3).collect::<Vec<_>>());
    // The one actor slot's chunks over the run, carried across the kill by the checkpoint: one
    // an iteration (sync mode), none lost.
    let slots = lines.last().unwrap()["actors"].as_array().unwrap().clone();
    assert_eq!(slots.len(), 1, "{slots:?}");
    assert_eq!(slots[0]["chunks"].as_u64(), Some(done + 3), "{slots:?}");
    assert_eq!(slots[0]["lost"].as_u64(), Some(0), "{slots:?}");
}

#[test]
fn bad_training_input_is_refused_by_name() {
    let dir = scratch("bad");
    let (scenario, _) = write_configs(&dir);
    let training = dir.join("typo.toml");
    std::fs::write(&training, "[mappo]\nepoch = 3\n").unwrap();
    let out = relform()
        .args(["train", "--no-progress"])
        .arg("--train-config")
        .arg(&training)
        .arg("--run-dir")
        .arg(dir.join("run"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("epoch"), "{err}");

    std::fs::write(&training, "[mappo]\ndata_chunk_length = 7\n").unwrap();
    let out = relform()
        .args(["train", "--no-progress"])
        .arg("--train-config")
        .arg(&training)
        .arg("--run-dir")
        .arg(dir.join("run"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("data_chunk_length = 7"),
        "{err}"
    );

    let out = relform()
        .args(["train", "--resume"])
        .arg(dir.join("nothing"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("reading checkpoint"),
        "{err}"
    );

    // A policy export cannot be resumed, and refusing it writes nothing beside it.
    let models = dir.join("models");
    std::fs::create_dir_all(&models).unwrap();
    let export = models.join("policy.safetensors");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mpe-4-square.safetensors"),
        &export,
    )
    .unwrap();
    let out = relform()
        .args(["train", "--resume"])
        .arg(&export)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("policy export"),
        "{err}"
    );
    let left: Vec<_> = std::fs::read_dir(&models)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        left,
        ["policy.safetensors"],
        "nothing written beside the export"
    );

    // The shipped 4-agent model cannot drive the 3-agent scenario: the tensor is named.
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mpe-4-square.safetensors");
    let out = relform()
        .args(["eval", "--episodes", "1", "--checkpoint"])
        .arg(&model)
        .arg("--config")
        .arg(&scenario)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("actor.input_norm.weight"),
        "{err}"
    );
}

fn signal(name: &str, pid: u32) {
    let sent = Command::new("kill")
        .args([&format!("-{name}"), &pid.to_string()])
        .status()
        .unwrap();
    assert!(sent.success(), "kill -{name} {pid}");
}

/// A stopped (SIGSTOP) actor does not end the run: continued, it goes on delivering; stopped
/// again, the learner still answers Ctrl-C at once instead of after its 300-s collect timeout.
#[test]
fn a_stopped_actor_goes_on_when_continued_and_does_not_deafen_the_learner() {
    let dir = scratch("sigstop");
    let (scenario, training) = write_configs(&dir);
    let run = dir.join("run");
    let mut learner = relform()
        .args([
            "train",
            "--no-progress",
            "--seed",
            "4",
            "--checkpoint-every",
            "1000",
            "--total-env-steps",
            "1M",
        ])
        .args(run_files(&scenario, &training, &run))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let pid = learner.id();
    wait_for("iteration 2", Duration::from_secs(240), || {
        metrics(&run).len() >= 2
    });
    let actor = children(pid)[0];
    signal("STOP", actor);
    std::thread::sleep(Duration::from_secs(2));
    signal("CONT", actor);
    let resumed_at = metrics(&run).len();
    wait_for("iterations after SIGCONT", Duration::from_secs(120), || {
        metrics(&run).len() >= resumed_at + 2
    });
    assert!(
        alive(actor),
        "the continued actor went on; it was not replaced"
    );

    signal("STOP", actor);
    std::thread::sleep(Duration::from_secs(1));
    signal("INT", pid);
    // Well inside the collect timeout (300 s): the wait looks at the interrupt flag.
    wait_for("the learner to stop", Duration::from_secs(60), || {
        !alive(pid)
    });
    let status = learner.wait().unwrap();
    assert!(
        status.success(),
        "an interrupted run ends cleanly: {status}"
    );
    // The learner's shutdown killed the stopped actor after its grace, or it exits once
    // continued and sees the learner gone.
    let _ = Command::new("kill")
        .args(["-CONT", &actor.to_string()])
        .status();
    let ckpt = learner::run::checkpoint::Checkpoint::load(&run).expect("a checkpoint on Ctrl-C");
    assert_eq!(ckpt.state.iteration, metrics(&run).len() as u64);
    wait_for("the actor to exit", Duration::from_secs(30), || {
        !alive(actor)
    });
}

#[test]
fn ctrl_c_checkpoints_and_stops_the_actors() {
    let dir = scratch("interrupt");
    let (scenario, training) = write_configs(&dir);
    let run = dir.join("run");
    let mut learner = relform()
        .args([
            "train",
            "--no-progress",
            "--seed",
            "3",
            "--checkpoint-every",
            "1000",
            "--total-env-steps",
            "1M",
        ])
        .args(run_files(&scenario, &training, &run))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let pid = learner.id();
    wait_for("iteration 2", Duration::from_secs(240), || {
        metrics(&run).len() >= 2
    });
    let actors = children(pid);
    assert_eq!(actors.len(), 1, "one actor process");
    signal("INT", pid);
    let status = learner.wait().unwrap();
    assert!(
        status.success(),
        "an interrupted run ends cleanly: {status}"
    );
    assert!(
        !actors.iter().any(|&a| alive(a)),
        "the actor stopped with the learner"
    );
    // No checkpoint was due before 1000 iterations: this one is Ctrl-C's, of the last iteration.
    let ckpt = learner::run::checkpoint::Checkpoint::load(&run).expect("a checkpoint on Ctrl-C");
    assert_eq!(ckpt.state.iteration, metrics(&run).len() as u64);
}

#[test]
fn async_actors_keep_the_policy_lag_at_most_one() {
    let dir = scratch("async");
    let (scenario, training) = write_configs(&dir);
    let run = dir.join("run");
    let out = relform()
        .args([
            "train",
            "--no-progress",
            "--async",
            "--actors",
            "2",
            "--total-env-steps",
            "16k",
        ])
        .args(run_files(&scenario, &training, &run))
        .output()
        .unwrap();
    stdout_of(&out);
    let lines = metrics(&run);
    // Two actors of 800 env steps a chunk: 1600 an iteration.
    assert_eq!(lines.len(), 10);
    for m in &lines {
        assert!(m["policy_lag"].as_u64().unwrap() <= 1, "{m}");
    }
    // A chunk dropped for staleness was received: the next one's sequence is no jump.
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("rollout sequence jumped"), "{err}");
}

/// A seed is one run: the same flags give the same update bit for bit, whatever order the
/// actors' chunks arrive in and across a rise of the curriculum's level (the level rides with the
/// weights; sent apart, it raced the actors' next chunk); and one actor or two sharing the same
/// environments sample the same actions in the same episodes, so their updates agree to float
/// rounding (the actors' inference batches differ in size, and with them the last bits of the
/// critic's values).
#[test]
fn a_seed_trains_the_same_update_every_time_and_with_any_number_of_actors() {
    let dir = scratch("same-update");
    let (scenario, _) = write_configs(&dir);
    let training = dir.join("training.toml");
    std::fs::write(
        &training,
        "[rollout]\nenvs = 16\nchunk_steps = 50\n[mappo]\nepochs = 2\nminibatches = 4\n",
    )
    .unwrap();
    let figures = [
        "policy_loss",
        "value_loss",
        "entropy",
        "approx_kl",
        "popart_mean",
    ];
    let updates = |name: &str, actors: &str| -> Vec<Vec<f64>> {
        let run = dir.join(name);
        stdout_of(
            &relform()
                .args(["train", "--no-progress", "--seed", "3", "--actors", actors])
                .args(["--total-env-steps", "3200", "--curriculum", "0:1600,1:1M"])
                .args(run_files(&scenario, &training, &run))
                .output()
                .unwrap(),
        );
        let lines = metrics(&run);
        let levels: Vec<u64> = lines.iter().map(|m| m["level"].as_u64().unwrap()).collect();
        assert_eq!(
            levels,
            [0, 0, 1, 1],
            "{name}: level 1 after 1 600 env steps"
        );
        lines
            .iter()
            .map(|m| figures.map(|k| m[k].as_f64().unwrap()).to_vec())
            .collect()
    };
    let two = updates("two-actors", "2");
    assert_eq!(two.len(), 4, "3 200 env steps of 800 per iteration");
    assert_eq!(
        two,
        updates("two-actors-again", "2"),
        "the same flags, the same run"
    );
    let one = updates("one-actor", "1");
    for (iteration, (a, b)) in one.iter().zip(&two).enumerate() {
        for ((name, x), y) in figures.iter().zip(a).zip(b) {
            assert!(
                (x - y).abs() <= 1e-4 * x.abs().max(1e-3),
                "iteration {}: {name} {x} with one actor, {y} with two",
                iteration + 1
            );
        }
    }
}
