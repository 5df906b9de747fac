"""`relform train` and `relform distill` write their metrics as TensorBoard scalars: read back
with TensorBoard's own event reader, every number of every metrics line is there, at its env
steps, and a resumed run keeps the file in step with its metrics."""

import json
import subprocess

import pytest

event_accumulator = pytest.importorskip(
    "tensorboard.backend.event_processing.event_accumulator", reason="pip install './python[test]'"
)

TINY_SCENARIO = "agents = 3\n[lidar]\nrays = 8\n[formation]\nside = 2.0\n[scenario]\nepisode_length = 100\n"
TINY_TRAINING = "[rollout]\nactors = 1\nenvs_per_actor = 16\nchunk_steps = 50\n[mappo]\nepochs = 2\n"


def numbers(record, prefix=""):
    """The scalars TensorBoard should hold for one metrics line: every number and boolean, by
    its path."""
    if isinstance(record, bool):
        yield prefix, float(record)
    elif isinstance(record, (int, float)):
        yield prefix, float(record)
    elif isinstance(record, dict):
        for k, v in record.items():
            yield from numbers(v, f"{prefix}/{k}" if prefix else k)
    elif isinstance(record, list):
        for k, v in enumerate(record):
            yield from numbers(v, f"{prefix}/{k}" if prefix else str(k))


def read_events(run_dir):
    acc = event_accumulator.EventAccumulator(str(run_dir), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def expected_scalars(metrics_file):
    lines = [json.loads(l) for l in open(metrics_file)]
    expected = {}
    for line in lines:
        for tag, value in numbers(line):
            expected.setdefault(tag, []).append((line["env_steps"], value))
    return lines, expected


def assert_same(events, expected):
    assert set(events) == set(expected), set(events) ^ set(expected)
    for tag, points in expected.items():
        assert [s for s, _ in events[tag]] == [s for s, _ in points], tag
        assert [v for _, v in events[tag]] == pytest.approx([v for _, v in points], rel=1e-6, abs=1e-6), tag


def train(relform_binary, tmp_path, run, *extra):
    (tmp_path / "scenario.toml").write_text(TINY_SCENARIO)
    (tmp_path / "training.toml").write_text(TINY_TRAINING)
    subprocess.run(
        [relform_binary, "train", "--no-progress", "--seed", "3", "--curriculum", "0:1M",
         "--config", tmp_path / "scenario.toml", "--train-config", tmp_path / "training.toml",
         "--run-dir", run, *extra],
        check=True, capture_output=True, timeout=600,
    )


def test_a_training_runs_event_file_holds_every_metric_at_its_env_steps(relform_binary, tmp_path):
    run = tmp_path / "run"
    train(relform_binary, tmp_path, run, "--total-env-steps", "3200")
    lines, expected = expected_scalars(run / "metrics.jsonl")
    assert len(lines) == 4 and "formation_error_second_half" in expected
    assert_same(read_events(run), expected)
    # A line past the last checkpoint, as a killed run leaves: the resumed run drops it from
    # both files, redoes the iteration and goes on to its new budget.
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({**lines[-1], "iteration": 5, "env_steps": 4000, "policy_loss": 123.0}) + "\n")
    subprocess.run(
        [relform_binary, "train", "--no-progress", "--resume", run, "--total-env-steps", "6400"],
        check=True, capture_output=True, timeout=600,
    )
    lines, expected = expected_scalars(run / "metrics.jsonl")
    assert [l["iteration"] for l in lines] == list(range(1, 9))
    assert 123.0 not in [v for _, v in expected["policy_loss"]]
    assert_same(read_events(run), expected)


def test_a_distillation_runs_event_file_holds_its_metrics(relform_binary, tmp_path):
    teachers = []
    for agents in (3, 4):
        teacher = tmp_path / f"teacher-{agents}"
        (tmp_path / "scenario.toml").write_text(TINY_SCENARIO.replace("agents = 3", f"agents = {agents}\nmax_agents = 4"))
        (tmp_path / "training.toml").write_text(TINY_TRAINING)
        subprocess.run(
            [relform_binary, "train", "--no-progress", "--total-env-steps", "800", "--curriculum", "0:1M",
             "--config", tmp_path / "scenario.toml", "--train-config", tmp_path / "training.toml", "--run-dir", teacher],
            check=True, capture_output=True, timeout=600,
        )
        teachers += ["--teacher", teacher]
    run = tmp_path / "student"
    subprocess.run(
        [relform_binary, "distill", "--no-progress", *teachers, "--episodes", "40", "--envs-per-actor", "8",
         "--run-dir", run],
        check=True, capture_output=True, timeout=600,
    )
    lines, expected = expected_scalars(run / "distill.jsonl")
    assert lines and "kl" in expected and "kl_by_agents/3" in expected
    assert_same(read_events(run), expected)
