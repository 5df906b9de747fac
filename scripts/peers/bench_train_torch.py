"""PyTorch training the same actor and critic as relform's learner, the same way, timed.

The networks are relform's (actors/src/policy.rs): LayerNorm on the input, 3 x (Linear 64, ReLU,
LayerNorm), GRU(64) with the state multiplied by the episode mask before each step, LayerNorm,
a Linear head (action logits, or one value). One pass is what relform's update does per epoch
with one minibatch: both networks forward over sequences of `--steps` steps, the PPO clipped
surrogate with entropy, the clipped Huber value loss, masked means over active agents, backward,
a global gradient-norm clip of 10 per network, and Adam (lr 7e-4, betas 0.9/0.98, eps 1e-3).

Two GRU variants: `cell` runs nn.GRUCell step by step with the masks (relform's computation);
`fused` runs nn.GRU over the segments between episode resets, as the MAPPO reference does.

Prints one JSON object per line: framework, gru, threads, samples_per_pass,
learner_samples_per_s (median over --windows windows of --passes passes).
"""

import argparse
import json
import statistics
import time

import torch
from torch import nn

HIDDEN = 64


class RecurrentNet(nn.Module):
    def __init__(self, inputs, outputs, fused):
        super().__init__()
        self.input_norm = nn.LayerNorm(inputs)
        widths = [inputs, HIDDEN, HIDDEN]
        self.linears = nn.ModuleList(nn.Linear(w, HIDDEN) for w in widths)
        self.norms = nn.ModuleList(nn.LayerNorm(HIDDEN) for _ in widths)
        self.fused = fused
        self.gru = nn.GRU(HIDDEN, HIDDEN) if fused else nn.GRUCell(HIDDEN, HIDDEN)
        self.gru_norm = nn.LayerNorm(HIDDEN)
        self.head = nn.Linear(HIDDEN, outputs)

    def forward(self, x, h0, masks):
        """x (T, B, in), h0 (B, 64), masks (T, B, 1) -> (T, B, out)."""
        y = self.input_norm(x)
        for linear, norm in zip(self.linears, self.norms):
            y = norm(torch.relu(linear(y)))
        if self.fused:
            states = self.segments(y, h0, masks)
        else:
            h, out = h0, []
            for t in range(y.shape[0]):
                h = self.gru(y[t], h * masks[t])
                out.append(h)
            states = torch.stack(out)
        return self.head(self.gru_norm(states))

    def segments(self, y, h0, masks):
        # Steps where any sequence resets split the chunk; nn.GRU runs each segment at once.
        starts = [0] + [t for t in range(1, y.shape[0]) if (masks[t] == 0).any()] + [y.shape[0]]
        h, out = h0.unsqueeze(0), []
        for a, b in zip(starts[:-1], starts[1:]):
            seg, h = self.gru(y[a:b], h * masks[a].unsqueeze(0))
            out.append(seg)
        return torch.cat(out)


def huber(x, delta):
    a = x.abs()
    inner = a.clamp(max=delta)
    return 0.5 * inner * inner + delta * (a - inner)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs-width", type=int, required=True)
    p.add_argument("--shared-width", type=int, required=True)
    p.add_argument("--actions", type=int, required=True)
    p.add_argument("--samples", type=int, required=True, help="agent samples per pass")
    p.add_argument("--steps", type=int, default=10, help="sequence length (data chunk)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--gru", choices=["cell", "fused"], default="cell")
    p.add_argument("--passes", type=int, default=10, help="passes per window (one update)")
    p.add_argument("--windows", type=int, default=3)
    p.add_argument("--episode-length", type=int, default=25, help="mean steps between resets")
    a = p.parse_args()

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    T, B = a.steps, a.samples // a.steps
    fused = a.gru == "fused"
    actor = RecurrentNet(a.obs_width, a.actions, fused)
    critic = RecurrentNet(a.shared_width, 1, fused)
    adam = [
        torch.optim.Adam(net.parameters(), lr=7e-4, betas=(0.9, 0.98), eps=1e-3)
        for net in (actor, critic)
    ]

    obs = torch.randn(T, B, a.obs_width)
    shared = torch.randn(T, B, a.shared_width)
    masks = (torch.rand(T, B, 1) > 1.0 / a.episode_length).float()
    active = (torch.rand(T, B, 1) > 0.05).float()
    actions = torch.randint(a.actions, (T, B, 1))
    old_log_probs = torch.log(torch.full((T, B, 1), 1.0 / a.actions))
    advantages = torch.randn(T, B, 1)
    old_values = torch.randn(T, B, 1)
    targets = old_values + 0.5 * torch.randn(T, B, 1)
    h0 = torch.zeros(B, HIDDEN)
    count = active.sum()

    def masked_mean(x):
        return (x * active).sum() / count

    def one_pass():
        log_probs = torch.log_softmax(actor(obs, h0, masks), dim=-1)
        new = log_probs.gather(-1, actions)
        entropy = -(log_probs.exp() * log_probs).sum(-1, keepdim=True)
        ratio = torch.exp(new - old_log_probs)
        surrogate = torch.min(ratio * advantages, ratio.clamp(0.8, 1.2) * advantages)
        policy_loss = -masked_mean(surrogate)
        values = critic(shared, h0, masks)
        clipped = old_values + (values - old_values).clamp(-0.2, 0.2)
        value_loss = masked_mean(
            torch.max(huber(targets - values, 10.0), huber(targets - clipped, 10.0))
        )
        loss = policy_loss - 0.01 * masked_mean(entropy) + value_loss
        for opt in adam:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        for net in (actor, critic):
            nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        for opt in adam:
            opt.step()

    for _ in range(2):
        one_pass()
    rates = []
    for _ in range(a.windows):
        t0 = time.perf_counter()
        for _ in range(a.passes):
            one_pass()
        rates.append(T * B * a.passes / (time.perf_counter() - t0))
    print(
        json.dumps(
            {
                "framework": f"pytorch {torch.__version__}",
                "gru": a.gru,
                "threads": a.threads,
                "samples_per_pass": T * B,
                "learner_samples_per_s": statistics.median(rates),
            }
        )
    )


if __name__ == "__main__":
    main()
