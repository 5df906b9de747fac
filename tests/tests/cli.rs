//! The `relform` binary end to end: what a user runs from the README.
//!
//! One `mod` per subcommand; each test runs the real binary in its own temporary directory.

mod common;

use common::{adaptation_eval, relform, repo, scratch, stdout_of};
use std::path::{Path, PathBuf};

/// The JSON objects a successful command printed, one per line.
fn json_lines(out: &std::process::Output) -> Vec<serde_json::Value> {
    stdout_of(out)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

mod sim {
    use super::*;

    #[test]
    fn sim_writes_a_trace_with_the_documented_keys_and_pictures() {
        let dir = scratch("trace");
        let (trace, gif, frame) = (dir.join("t.jsonl"), dir.join("e.gif"), dir.join("f.svg"));
        let out = relform()
            .args(["sim", "--config"])
            .arg(repo("configs/mpe-5-adaptation.toml"))
            .args(["--level", "2", "--episodes", "2", "--seed", "11", "--trace"])
            .arg(&trace)
            .arg("--render")
            .arg(&gif)
            .arg("--frame")
            .arg(&frame)
            .output()
            .unwrap();
        stdout_of(&out);

        let lines: Vec<serde_json::Value> = std::fs::read_to_string(&trace)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let episodes: Vec<&serde_json::Value> =
            lines.iter().filter(|l| l["type"] == "episode").collect();
        assert_eq!(episodes.len(), 2);
        let e = episodes[0];
        for key in [
            "seed",
            "level",
            "obstacle_density",
            "obstacle_region",
            "kinematics",
            "agent_body",
            "margins",
            "lidar",
            "alpha",
            "beta",
            "navigation",
            "ideal",
            "obstacles",
            "destination",
        ] {
            assert!(!e[key].is_null(), "episode line lacks `{key}`");
        }
        for key in ["wheelbase", "v_max", "steer_max", "dt", "substeps"] {
            assert!(e["kinematics"][key].is_number(), "kinematics lacks `{key}`");
        }
        assert_eq!(e["navigation"], "centroid", "the default reward's r_navi");
        assert_eq!(e["seed"], 11);
        assert_eq!(e["level"], 2);
        assert_eq!(e["ideal"].as_array().unwrap().len(), 5);
        assert!(
            !e["obstacles"].as_array().unwrap().is_empty(),
            "level 2 has obstacles"
        );

        let steps: Vec<&serde_json::Value> = lines.iter().filter(|l| l["type"] == "step").collect();
        // Two 500-step episodes, each with its t = 0 line.
        assert_eq!(steps.len(), 2 * 501);
        let s = steps[1];
        for key in [
            "t",
            "formation_error",
            "formation_error_normalized",
            "agents",
        ] {
            assert!(!s[key].is_null(), "step line lacks `{key}`");
        }
        let a = &s["agents"][0];
        for key in [
            "id",
            "x",
            "y",
            "theta",
            "v",
            "steer",
            "active",
            "action",
            "reward",
            "collisions",
        ] {
            assert!(!a[key].is_null(), "agent entry lacks `{key}`");
        }
        for key in ["form", "navi", "avoid", "total"] {
            assert!(a["reward"][key].is_number());
        }
        // The schedule disconnects agent 4 at step 144: it leaves after acting at step 143, so
        // the line of t = 144 (after 144 steps) carries the new ideal.
        let after = steps.iter().find(|s| s["t"] == 144).unwrap();
        assert_eq!(after["ideal"].as_array().unwrap().len(), 4);
        assert_eq!(after["agents"][4]["active"], false);

        let gif_bytes = std::fs::read(&gif).unwrap();
        assert_eq!(&gif_bytes[..3], b"GIF");
        let svg = std::fs::read_to_string(&frame).unwrap();
        assert!(svg.contains("<svg") && svg.contains("polygon"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn sim_refuses_an_unknown_config_key_naming_it() {
        let dir = scratch("badkey");
        let config = dir.join("bad.toml");
        std::fs::write(&config, "agents = 4\n[lidar]\nray_count = 12\n").unwrap();
        let out = relform()
            .args(["sim", "--config"])
            .arg(&config)
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("ray_count"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_command_prints_no_iceoryx2_start_up_warning() {
        let dir = scratch("quiet");
        let out = relform()
            .args(["sim", "--episodes", "1", "--trace"])
            .arg(dir.join("t.jsonl"))
            .output()
            .unwrap();
        stdout_of(&out);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("No config file was loaded"), "{err}");
    }

    #[test]
    fn sim_refuses_an_unknown_controller() {
        let out = relform()
            .args(["sim", "--controller", "telepathy"])
            .output()
            .unwrap();
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("telepathy"));
    }
}

mod bench {
    use super::*;

    #[test]
    fn bench_sim_prints_one_json_object_per_measurement_with_the_documented_keys() {
        let out = relform()
            .args([
                "bench",
                "sim",
                "--envs",
                "1,8",
                "--threads",
                "1,2",
                "--seconds",
                "0.05",
                "--rays",
                "12",
                "--level",
                "1",
            ])
            .output()
            .unwrap();
        let lines = json_lines(&out);
        assert_eq!(lines.len(), 4);
        for l in &lines {
            for key in [
                "agents",
                "rays",
                "level",
                "envs",
                "threads",
                "env_steps_per_s",
                "agent_steps_per_s",
            ] {
                assert!(!l[key].is_null(), "missing `{key}` in {l}");
            }
            assert_eq!(l["rays"], 12);
            assert!(l["env_steps_per_s"].as_f64().unwrap() > 0.0);
        }
    }

    #[test]
    fn bench_train_reports_real_training_runs_with_their_profile() {
        let out = relform()
            .args([
                "bench",
                "train",
                "--actors",
                "1",
                "--threads",
                "1,2",
                "--iterations",
                "2",
                "--envs-per-actor",
                "2",
            ])
            .output()
            .unwrap();
        let lines = json_lines(&out);
        assert_eq!(lines.len(), 2, "one line per thread count");
        for (l, threads) in lines.iter().zip([1, 2]) {
            assert_eq!(l["actors"], 1);
            assert_eq!(l["threads"], threads);
            // 2 envs × 100-step chunks × 4 agents.
            assert_eq!(l["samples_per_iteration"], 800);
            assert_eq!(l["iterations_measured"], 1);
            for key in [
                "env_steps_per_s",
                "learner_samples_per_s",
                "collect_s",
                "passes_s",
                "forward_s",
                "backward_s",
                "optimizer_s",
            ] {
                assert!(l[key].as_f64().unwrap() > 0.0, "`{key}` in {l}");
            }
        }
        let out = relform()
            .args(["bench", "train", "--iterations", "1"])
            .output()
            .unwrap();
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("--iterations 1"));
    }

    #[test]
    fn bench_transport_prints_both_transports_and_the_rollout_share() {
        let out = relform()
            .args([
                "bench",
                "transport",
                "--seconds",
                "0.2",
                "--chunk-bytes",
                "65536",
                "--actors",
                "1",
                "--rollout-envs",
                "1",
            ])
            .output()
            .unwrap();
        let lines = json_lines(&out);
        assert_eq!(lines.len(), 3, "iceoryx2, uds, rollout");
        for l in &lines {
            for key in [
                "transport",
                "chunk_bytes",
                "actors",
                "chunks_per_s",
                "gb_per_s",
            ] {
                assert!(!l[key].is_null(), "missing `{key}` in {l}");
            }
            assert!(l["chunks_per_s"].as_f64().unwrap() > 0.0, "{l}");
        }
        assert_eq!(lines[0]["transport"], "iceoryx2");
        assert_eq!(lines[1]["transport"], "uds");
        let share = lines[2]["transport_fraction"].as_f64().unwrap();
        assert!((0.0..1.0).contains(&share));
        assert!(lines[2]["agent_steps_per_s"].as_f64().unwrap() > 0.0);
    }
}

mod eval {
    use super::*;
    use std::sync::Arc;

    const LEADER_FOLLOWER_MODEL: &str = "models/leader-follower-4-square.safetensors";

    /// A short obstacle-free scenario: 4 agents, 15 s episodes.
    fn short_scenario(dir: &Path) -> PathBuf {
        let path = dir.join("short.toml");
        std::fs::write(
            &path,
            "agents = 4\n[scenario]\nlevel = 0\nepisode_length = 150\n",
        )
        .unwrap();
        path
    }

    /// Every baseline, for one short episode on an empty map, forms without a collision: its
    /// final E/G is a fraction of the spawn's and under the convergence bar.
    #[test]
    fn each_baseline_forms_without_colliding_on_an_empty_map() {
        let dir = scratch("baselines");
        let seed = 21;
        let spawn = {
            let config = ::sim::SimConfig {
                agents: 4,
                ..Default::default()
            };
            let params = Arc::new(::sim::WorldParams::new(config).unwrap());
            ::sim::World::new(params, 0, seed)
                .unwrap()
                .normalized_formation_error()
        };
        let controllers = [
            "mpc".to_string(),
            "fuzzy".to_string(),
            format!("leader-follower:{}", repo(LEADER_FOLLOWER_MODEL).display()),
        ];
        let mut command = relform();
        command
            .args(["eval", "--config"])
            .arg(short_scenario(&dir))
            .args(["--episodes", "1", "--seed", &seed.to_string(), "--json"]);
        for c in &controllers {
            command.args(["--controller", c]);
        }
        let lines = json_lines(&command.output().unwrap());
        assert_eq!(lines.len(), controllers.len());
        for (l, name) in lines.iter().zip(&controllers) {
            assert_eq!(l["controller"].as_str(), Some(name.as_str()));
            assert_eq!(l["collision_free_rate"], 1.0, "{l}");
            let end = l["final_formation_error_normalized"].as_f64().unwrap();
            assert!(
                end < 0.05 && end < 0.1 * spawn,
                "{name}: E/G {spawn:.3} → {end:.3}"
            );
            for key in [
                "mean_formation_error_normalized",
                "arrival_rate",
                "mean_progress_mps",
                "convergence_step_mean",
            ] {
                assert!(l[key].is_number(), "`{key}` in {l}");
            }
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Bad controllers are refused before any episode runs, naming what does not fit.
    #[test]
    fn eval_refuses_unknown_controllers_and_checkpoints_that_do_not_fit() {
        let run = |args: &[&str]| {
            let out = relform().arg("eval").args(args).output().unwrap();
            assert!(!out.status.success(), "{args:?} succeeded");
            String::from_utf8_lossy(&out.stderr).to_string()
        };
        let err = run(&["--controller", "pid"]);
        assert!(
            err.contains("`pid`") && err.contains("leader-follower:RUN_DIR"),
            "{err}"
        );

        let lf = repo(LEADER_FOLLOWER_MODEL);
        let err = run(&["--controller", &format!("policy:{}", lf.display())]);
        assert!(
            err.contains("scenario.task = `leader_follower`") && err.contains("needs `formation`"),
            "{err}"
        );

        let model = repo("models/mpe-4-square.safetensors");
        let err = run(&[
            "--controller",
            &format!("policy:{}", model.display()),
            "--agents",
            "3",
        ]);
        assert!(
            err.contains("3 agents, 3 observation slots of 17 floats")
                && err.contains("4 agents, 4 observation slots of 21 floats"),
            "{err}"
        );
    }

    /// The shipped student runs the adaptation experiment: two disconnections per episode, at
    /// the built-in scenario's steps, each into the next team size; a scenario without any
    /// disconnection is refused for it.
    #[test]
    fn the_shipped_student_runs_the_adaptation_experiment() {
        let model = repo("models/adaptation-student.safetensors");
        let out = adaptation_eval(&model, 3).arg("--json").output().unwrap();
        let summary: serde_json::Value = serde_json::from_str(stdout_of(&out).trim()).unwrap();
        assert_eq!(summary["events"], 6, "{summary}");
        let teams: Vec<(u64, f64)> = summary["by_team"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| {
                (
                    t["agents"].as_u64().unwrap(),
                    t["step_mean"].as_f64().unwrap(),
                )
            })
            .collect();
        assert_eq!(teams, vec![(4, 144.0), (3, 263.0)]);
        // The shipped student recovers (back under 0.05 and staying there) from 98.5 % of the
        // disconnections over 100 episodes (docs/RESULTS.md); on these three, from all of them.
        let rate = summary["recovered_within_60_rate"].as_f64().unwrap();
        let steps = summary["recovery_steps_mean"].as_f64().unwrap();
        assert!(
            rate >= 0.8 && steps < 60.0,
            "recovery: {rate} in {steps} steps, {summary}"
        );

        let out = adaptation_eval(&model, 1)
            .arg("--config")
            .arg(repo("configs/mpe-4-square.toml"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains("[disconnection] schedule is empty"),
            "{err}"
        );
    }

    /// `--plot` draws every controller's curves into one PNG.
    #[test]
    fn eval_plots_the_controllers_side_by_side() {
        let dir = scratch("compare-plot");
        let png = dir.join("compare.png");
        let out = relform()
            .args(["eval", "--config"])
            .arg(short_scenario(&dir))
            .args([
                "--controller",
                "mpc",
                "--controller",
                "fuzzy",
                "--episodes",
                "1",
            ])
            .arg("--plot")
            .arg(&png)
            .output()
            .unwrap();
        let table = stdout_of(&out);
        assert!(
            table.contains("| mpc |") && table.contains("| fuzzy |"),
            "{table}"
        );
        assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// `--act dither` drives the learned controllers on their distributions' mean command: the
    /// policy forms as it does sampled, on other actions, and the report names how each
    /// controller acted (MPC computes its own actions).
    #[test]
    fn a_dithered_policy_forms_and_the_report_says_it_was_dithered() {
        let dir = scratch("dither");
        let eval = |act: &str| {
            let out = relform()
                .args(["eval", "--config"])
                .arg(short_scenario(&dir))
                .arg("--controller")
                .arg(format!(
                    "policy:{}",
                    repo("models/mpe-4-square.safetensors").display()
                ))
                .args(["--controller", "mpc", "--episodes", "2", "--seed", "23"])
                .args(["--act", act, "--json"])
                .output()
                .unwrap();
            json_lines(&out)
        };
        let dithered = eval("dither");
        let (policy, mpc) = (&dithered[0], &dithered[1]);
        assert_eq!(policy["act"], "dither");
        assert_eq!(policy["label"], "policy:mpe-4-square (dither)");
        assert!(mpc["act"].is_null() && mpc["label"] == "mpc", "{mpc}");
        let sampled = &eval("sample")[0];
        assert_eq!(sampled["label"], "policy:mpe-4-square");
        for summary in [policy, sampled] {
            let error = summary["final_formation_error_normalized"]
                .as_f64()
                .unwrap();
            assert!(error < 0.05, "{summary}");
        }
        assert_ne!(policy["mean_return"], sampled["mean_return"]);
        std::fs::remove_dir_all(&dir).ok();
    }
}

/// Values that would panic, hang or write a useless run are refused by name, before anything is
/// written.
mod refusals {
    use super::*;

    /// The command's stderr, asserting that it failed without a panic.
    fn refused(args: &[&str]) -> String {
        let out = relform().args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        err
    }

    #[test]
    fn an_empty_fixed_schedule_is_refused_by_name() {
        let dir = scratch("empty-schedule");
        let file = dir.join("train.toml");
        std::fs::write(&file, "[curriculum]\nfixed = []\n").unwrap();
        let run = dir.join("run");
        let err = refused(&[
            "train",
            "--train-config",
            file.to_str().unwrap(),
            "--run-dir",
            run.to_str().unwrap(),
        ]);
        assert!(err.contains("curriculum.fixed"), "{err}");
        assert!(!run.exists(), "nothing is written");
    }

    #[test]
    fn a_budget_of_zero_or_beyond_any_run_is_refused() {
        let dir = scratch("budgets");
        let run = dir.join("run");
        let run = run.to_str().unwrap();
        let err = refused(&["train", "--total-env-steps", "0", "--run-dir", run]);
        assert!(err.contains("total_env_steps = 0"), "{err}");
        let err = refused(&["train", "--total-env-steps", "1e23", "--run-dir", run]);
        assert!(err.contains("1e23") && err.contains("at most"), "{err}");
        assert!(!dir.join("run").exists(), "nothing is written");
    }

    #[test]
    fn a_rollout_chunk_that_would_fill_shared_memory_is_refused() {
        let dir = scratch("huge-chunk");
        let run = dir.join("run");
        let err = refused(&[
            "train",
            "--actors",
            "1",
            "--envs-per-actor",
            "100000",
            "--run-dir",
            run.to_str().unwrap(),
        ]);
        assert!(
            err.contains("rollout.envs") && err.contains("GB of shared memory"),
            "{err}"
        );
        assert!(!run.exists(), "nothing is written");
    }

    #[test]
    fn an_evaluation_of_no_episodes_is_refused() {
        let err = refused(&["eval", "--episodes", "0"]);
        assert!(err.contains("--episodes 0"), "{err}");
    }

    #[test]
    fn benchmarks_refuse_empty_measurements() {
        assert!(refused(&["bench", "sim", "--seconds", "nan"]).contains("--seconds NaN"));
        assert!(refused(&["bench", "transport", "--chunk-bytes", "0"]).contains("--chunk-bytes 0"));
        assert!(refused(&["bench", "transport", "--actors", "0"]).contains("--actors 0"));
    }
}
