//! `relform drive`, the one-vehicle runtime, end to end: the hardware-in-the-loop stand-in (one
//! `relform drive` process per car, the simulator playing the cars) drives exactly as
//! `relform eval` does; bad messages stop the car and name the field; UDP works like stdin.

mod common;

use common::{RELFORM, relform, repo, scratch};
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::Stdio;

/// A message for the shipped 4-agent policy: three neighbour slots.
fn message(neighbours: &str) -> String {
    format!(
        r#"{{"neighbours": {neighbours}, "destination": {{"range": 40.0, "bearing": 0.1}}, "lidar": {{"range": 1.2, "bearing": -0.5}}}}"#
    )
}

/// One episode of `model` in `scenario` (seed `seed`) under `relform eval` and under one
/// `relform drive` per car: the traces are the same, and differ with other sampling draws.
fn assert_drives_as_eval(dir: &Path, model: &Path, scenario: &Path, seed: u64) {
    let eval_trace = dir.join("eval.jsonl");
    learner::run::drive::eval_trace(Path::new(RELFORM), model, Some(scenario), seed, &eval_trace)
        .unwrap();

    let hil_trace = dir.join("hil.jsonl");
    let hil = |sample_seed: u64| {
        let config = sim::SimConfig::from_file(scenario).unwrap();
        learner::run::drive::hardware_in_the_loop(
            Path::new(RELFORM),
            model,
            config,
            seed,
            sample_seed,
            &hil_trace,
        )
        .unwrap()
    };
    let stats = hil(seed);
    let diff = learner::run::drive::compare_traces(&eval_trace, &hil_trace).unwrap();
    assert_eq!(diff.steps, stats.length as usize + 1, "{diff:?}");
    assert_eq!(diff.length_difference, 0, "{diff:?}");
    assert_eq!(diff.action_mismatches, 0, "{diff:?}");
    assert!(diff.max_pose_difference < 1e-4, "{diff:?}");

    // The comparison sees a difference: other sampling draws drive otherwise.
    hil(seed + 1);
    let other = learner::run::drive::compare_traces(&eval_trace, &hil_trace).unwrap();
    assert!(other.action_mismatches > 0, "{other:?}");
}

#[test]
fn the_deployed_runtime_drives_as_eval_does() {
    let dir = scratch("hil");
    // The particle world at level 2, so the lidar sees obstacles; 120 steps keep it short.
    let scenario = dir.join("mpe.toml");
    std::fs::write(
        &scenario,
        "agents = 4\n[scenario]\nlevel = 2\nepisode_length = 120\n",
    )
    .unwrap();
    assert_drives_as_eval(
        &dir,
        &repo("models/mpe-4-square.safetensors"),
        &scenario,
        31,
    );
    // The Ackermann cars of the paper's hardware, in their room with obstacles.
    let cars = dir.join("mve.toml");
    let preset = std::fs::read_to_string(repo("configs/mve-3-triangle.toml")).unwrap();
    std::fs::write(&cars, preset.replace("[scenario]", "[scenario]\nlevel = 2")).unwrap();
    assert_drives_as_eval(&dir, &repo("models/mve-3-triangle.safetensors"), &cars, 32);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bad_message_stops_the_car_names_the_field_and_the_runtime_reads_on() {
    let mut child = relform()
        .args(["drive", "--agent", "2", "--checkpoint"])
        .arg(repo("models/mpe-4-square.safetensors"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut input = child.stdin.take().unwrap();
    for line in [
        message(r#"[{"range": 4.0, "bearing": 1.0}, null, null]"#),
        "{not json".to_string(),
        message("[null, null]"),
        message(r#"[{"range": -1.0, "bearing": 0.0}, null, null]"#),
        message("[null, null, null]"),
    ] {
        writeln!(input, "{line}").unwrap();
    }
    // Bytes that are not UTF-8 stop the car too, and the runtime reads on.
    input.write_all(b"\xff\xfe\n").unwrap();
    writeln!(input, "{}", message("[null, null, null]")).unwrap();
    drop(input);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let commands: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(commands.len(), 7, "one command per message");
    for k in [0, 4, 6] {
        assert_eq!(commands[k]["decided"], true, "{}", commands[k]);
        assert!(commands[k]["error"].is_null());
    }
    for k in [1, 2, 3, 5] {
        // The stop row of the MPE action table.
        assert_eq!(commands[k]["action"], 0, "{}", commands[k]);
        assert_eq!(
            (commands[k]["v"].as_f64(), commands[k]["steer"].as_f64()),
            (Some(0.0), Some(0.0))
        );
    }
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("field `neighbours`: 2 entries"), "{err}");
    assert!(err.contains("field `neighbours[0].range`: -1"), "{err}");
    assert!(err.contains("not UTF-8"), "{err}");
    assert!(err.matches("error:").count() >= 3, "{err}");
}

#[test]
fn the_runtime_answers_udp_datagrams_like_lines() {
    let mut child = relform()
        .args([
            "drive",
            "--agent",
            "0",
            "--udp",
            "127.0.0.1:0",
            "--checkpoint",
        ])
        .arg(repo("models/mpe-4-square.safetensors"))
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let address = loop {
        let mut line = String::new();
        assert!(stderr.read_line(&mut line).unwrap() > 0, "drive exited");
        if let Some(rest) = line.trim().split("listening on ").nth(1) {
            break rest.to_string();
        }
    };
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    socket
        .set_read_timeout(Some(std::time::Duration::from_secs(20)))
        .unwrap();
    let mut buffer = [0u8; 4096];
    for (msg, decided) in [
        (message("[null, null, null]"), true),
        (message("[]"), false),
    ] {
        socket.send_to(msg.as_bytes(), &address).unwrap();
        let (n, _) = socket.recv_from(&mut buffer).unwrap();
        let reply: serde_json::Value = serde_json::from_slice(&buffer[..n]).unwrap();
        assert_eq!(reply["decided"], decided, "{reply}");
    }
    child.kill().unwrap();
    child.wait().unwrap();
}
