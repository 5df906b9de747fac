"""relform's learner against PyTorch training the same networks the same way, in one run.

Runs `relform bench train` (real training runs: actor processes, shared memory, the MAPPO update
at the paper's settings), then `bench_train_torch.py` at the same shapes and batch (the
networks' input widths, the action count and the samples per iteration that relform reports),
for each thread count and both of PyTorch's GRU variants. This machine's speed drifts by tens of
percent from minute to minute, so the whole set runs --rounds times, interleaved, and the table
gives medians over the rounds. Prints every JSON line, then the Markdown table of
docs/BENCHMARKS.md.
"""

import argparse
import json
import pathlib
import statistics
import subprocess
import sys

HERE = pathlib.Path(__file__).parent


def run_json(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    lines = [json.loads(l) for l in out.splitlines() if l.startswith("{")]
    for line in lines:
        print(json.dumps(line), flush=True)
    return lines


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--relform", required=True)
    p.add_argument("--threads", default="1,2")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--rounds", type=int, default=5)
    a = p.parse_args()

    relform, torch = {}, {}
    for _ in range(a.rounds):
        for r in run_json(
            [a.relform, "bench", "train", "--actors", str(a.actors), "--threads", a.threads,
             "--iterations", str(a.iterations)]
        ):
            relform.setdefault(r["threads"], []).append(r)
            for gru in ("cell", "fused"):
                (t,) = run_json(
                    [sys.executable, str(HERE / "bench_train_torch.py"),
                     "--obs-width", str(r["obs_width"]), "--shared-width", str(r["shared_width"]),
                     "--actions", str(r["actions"]), "--samples", str(r["samples_per_iteration"]),
                     "--threads", str(r["threads"]), "--gru", gru]
                )
                torch.setdefault((r["threads"], gru), []).append(t["learner_samples_per_s"])

    def median(xs):
        return statistics.median(xs)

    print()
    print(f"Medians of {a.rounds} interleaved rounds.")
    print()
    print("| learner threads | batch (agent samples) | relform learner samples/s | PyTorch, GRU cell per step | PyTorch, fused nn.GRU | relform ÷ best PyTorch | relform end-to-end env-steps/s |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for threads, runs in relform.items():
        ours = median([r["learner_samples_per_s"] for r in runs])
        cell, fused = (median(torch[(threads, g)]) for g in ("cell", "fused"))
        print(
            f"| {threads} | {runs[0]['samples_per_iteration']:,} | {ours:,.0f} | {cell:,.0f} "
            f"| {fused:,.0f} | {ours / max(cell, fused):.2f}× "
            f"| {median([r['env_steps_per_s'] for r in runs]):,.0f} |"
        )


if __name__ == "__main__":
    main()
