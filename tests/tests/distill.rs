//! `relform distill` end to end: two tiny teachers (2 and 3 agents in one 3-slot layout) are
//! trained, distilled into one student over the iceoryx2 transport, and the student runs the
//! adaptation experiment; teachers that cannot share a student are refused before training.

mod common;

use common::{
    TINY_TRAINING, adaptation_eval, json_lines, relform, run_files, scratch, stdout_of,
    tiny_scenario,
};
use std::path::{Path, PathBuf};

/// Trains a teacher for `agents` agents in `slots` observation slots for `steps` env steps.
fn teacher(dir: &Path, agents: usize, slots: usize, steps: &str) -> PathBuf {
    let name = format!("teacher-{agents}-of-{slots}");
    let scenario = dir.join(format!("{name}.toml"));
    let training = dir.join("training.toml");
    std::fs::write(&scenario, tiny_scenario(agents, slots)).unwrap();
    std::fs::write(&training, TINY_TRAINING).unwrap();
    let run = dir.join(&name);
    stdout_of(
        &relform()
            .args([
                "train",
                "--no-progress",
                "--seed",
                "2",
                "--total-env-steps",
                steps,
            ])
            .args(run_files(&scenario, &training, &run))
            .output()
            .unwrap(),
    );
    run
}

fn kls(run: &Path) -> Vec<serde_json::Value> {
    json_lines(&run.join("distill.jsonl"))
}

/// `relform distill --teacher A --teacher B ...` with small rollouts.
fn distill(teachers: &[&Path], run: &Path, extra: &[&str]) -> std::process::Output {
    let mut cmd = relform();
    cmd.args([
        "distill",
        "--no-progress",
        "--envs-per-actor",
        "8",
        "--seed",
        "3",
    ]);
    for t in teachers {
        cmd.arg("--teacher").arg(t);
    }
    cmd.arg("--run-dir").arg(run).args(extra).output().unwrap()
}

#[test]
fn distilling_two_tiny_teachers_lowers_the_kl_and_the_student_runs_the_adaptation_experiment() {
    let dir = scratch("distill");
    let (two, three) = (teacher(&dir, 2, 3, "40k"), teacher(&dir, 3, 3, "40k"));

    // Teachers drive: 2 actors × 8 environments, a 100-step chunk each, 16 episodes an
    // iteration; 30 iterations after the first, whose episodes are the staggered warm-ups
    // (cut short, not counted).
    let student = dir.join("student");
    stdout_of(&distill(
        &[&two, &three],
        &student,
        &["--episodes", "480", "--convergence-tolerance", "0"],
    ));
    let lines = kls(&student);
    assert_eq!(lines.len(), 31, "{lines:?}");
    assert_eq!(lines[0]["episodes"], 0, "the warm-ups are not counted");
    let kl = |l: &serde_json::Value| l["kl"].as_f64().unwrap();
    let first = kl(&lines[0]);
    let last = lines[lines.len() - 5..].iter().map(kl).sum::<f64>() / 5.0;
    assert!(
        last < 0.5 * first,
        "KL(teacher ‖ student) fell from {first} only to {last}"
    );
    for l in &lines {
        let by = l["kl_by_agents"].as_object().unwrap();
        assert!(by.contains_key("2") && by.contains_key("3"), "{l}");
    }

    // The student is a policy like any: the adaptation experiment, 3 agents losing one.
    let adaptation = dir.join("adaptation.toml");
    std::fs::write(
        &adaptation,
        format!(
            "{}[disconnection]\nschedule = [{{ step = 30, agent = 2 }}]\n",
            tiny_scenario(3, 3)
        ),
    )
    .unwrap();
    let plot = dir.join("adaptation.png");
    let out = stdout_of(
        &adaptation_eval(&student, 3)
            .arg("--json")
            .arg("--config")
            .arg(&adaptation)
            .arg("--plot")
            .arg(&plot)
            .output()
            .unwrap(),
    );
    let summary: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(summary["episodes"], 3);
    assert_eq!(
        summary["events"], 3,
        "one disconnection per episode: {summary}"
    );
    for key in [
        "recovered_within_60_rate",
        "recovery_steps_mean",
        "recovery_steps_p95",
        "collision_free_rate",
        "collision_free_after_events_rate",
    ] {
        assert!(summary[key].is_number(), "{key} in {summary}");
    }
    assert_eq!(summary["by_team"][0]["agents"], 2);
    assert_eq!(summary["by_team"][0]["step_mean"], 30.0);
    assert!(std::fs::metadata(&plot).unwrap().len() > 0);

    // The student drives and agents disconnect: every step is labelled by the teacher of the
    // team present, so both teachers' KL is reported.
    let sampled = dir.join("student-sampled");
    stdout_of(&distill(
        &[&two, &three],
        &sampled,
        &[
            "--student-sampled",
            "--disconnect-rate",
            "0.05",
            "--episodes",
            "48",
        ],
    ));
    let lines = kls(&sampled);
    assert_eq!(
        lines.len(),
        4,
        "three iterations after the staggered warm-ups'"
    );
    assert!(lines.iter().all(|l| l["kl"].as_f64().unwrap().is_finite()));
}

#[test]
fn teachers_that_cannot_share_one_student_are_refused_before_training() {
    let dir = scratch("distill-refused");
    let three_of_three = teacher(&dir, 3, 3, "1");
    let three_of_four = teacher(&dir, 3, 4, "1");
    let two_of_three = teacher(&dir, 2, 3, "1");

    let err = |out: std::process::Output| {
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let run = dir.join("never");
    let layouts = err(distill(&[&two_of_three, &three_of_four], &run, &[]));
    assert!(
        layouts.contains("layouts differ")
            && layouts.contains("teacher-2-of-3")
            && layouts.contains("3 observation slots")
            && layouts.contains("4 observation slots"),
        "{layouts}"
    );
    let twice = err(distill(&[&three_of_three, &three_of_three], &run, &[]));
    assert!(twice.contains("both for 3 agents"), "{twice}");
    let (two_of_four, four_of_four) = (teacher(&dir, 2, 4, "1"), teacher(&dir, 4, 4, "1"));
    let gap = err(distill(
        &[&two_of_four, &four_of_four],
        &run,
        &["--student-sampled"],
    ));
    assert!(gap.contains("no teacher is for 3 agents"), "{gap}");

    let small = dir.join("student-of-2.toml");
    std::fs::write(&small, tiny_scenario(2, 2)).unwrap();
    let too_many = err(distill(
        &[&three_of_three],
        &run,
        &["--config", small.to_str().unwrap()],
    ));
    assert!(
        too_many.contains("for 3 agents, more than the student's N_max = 2"),
        "{too_many}"
    );
    // Teachers of the default order (nearest first) cannot label a packed student's rows.
    let packed = dir.join("student-packed.toml");
    std::fs::write(
        &packed,
        tiny_scenario(3, 3) + "[observation]\nneighbour_order = \"packed\"\n",
    )
    .unwrap();
    let unsorted = err(distill(
        &[&two_of_three, &three_of_three],
        &run,
        &["--config", packed.to_str().unwrap()],
    ));
    assert!(
        unsorted.contains("neighbour_order = `by_range`") && unsorted.contains("`packed`"),
        "{unsorted}"
    );
    assert!(!run.join("checkpoint.safetensors").exists());
}
