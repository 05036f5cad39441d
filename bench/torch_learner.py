#!/usr/bin/env python3
"""PyTorch reference for `sos bench learner`: the same double-DQN update (per-cell embeddings
flattened, dense inputs, 3-layer MLP with a dueling head, PER-weighted Huber loss, Adam,
gradient-norm clipping, a target network) on one CPU thread, timed the same way.

Installs torch into bench/.venv on first use (not a test dependency). Prints one JSON line:
{"torch_updates_per_s": {"32": ..., "128": ...}, "torch_version": ...}.
Usage: bench/torch_learner.py --cells 100 --objects 10 --embed 8 --extra 74 --hidden 256 \
       --batches 32,128 --seconds 3
"""
import argparse, json

from bench_venv import ensure, rate


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--cells", type=int, default=100)
    p.add_argument("--objects", type=int, default=10)
    p.add_argument("--embed", type=int, default=8)
    p.add_argument("--extra", type=int, default=74)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--actions", type=int, default=7)
    p.add_argument("--batches", default="32,128")
    p.add_argument("--seconds", type=float, default=3.0)
    a = p.parse_args()
    ensure("torch", "torch", "bench/torch_learner.py")
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    torch.set_num_threads(1)
    torch.manual_seed(0)

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.embed = nn.Embedding(a.objects, a.embed)
            self.l1 = nn.Linear(a.cells * a.embed + a.extra, a.hidden)
            self.l2 = nn.Linear(a.hidden, a.hidden)
            self.value = nn.Linear(a.hidden, 1)
            self.adv = nn.Linear(a.hidden, a.actions)

        def forward(self, cells, extra):
            x = torch.cat([self.embed(cells).flatten(1), extra], 1)
            h = F.relu(self.l2(F.relu(self.l1(x))))
            adv = self.adv(h)
            return self.value(h) + adv - adv.mean(1, keepdim=True)

    online, target = Net(), Net()
    target.load_state_dict(online.state_dict())
    opt = torch.optim.Adam(online.parameters(), lr=1e-4)
    out = {}
    for b in [int(x) for x in a.batches.split(",")]:
        cells = torch.randint(0, a.objects, (b, a.cells))
        cells2 = torch.randint(0, a.objects, (b, a.cells))
        extra = torch.rand(b, a.extra).round()
        actions = torch.randint(0, a.actions, (b,))
        rewards = (torch.rand(b) < 0.1).float()
        done = (torch.rand(b) < 0.1).float()
        weights = torch.rand(b)

        def update():
            q = online(cells, extra).gather(1, actions[:, None])[:, 0]
            with torch.no_grad():
                best = online(cells2, extra).argmax(1, keepdim=True)
                y = rewards + 0.9 * (1 - done) * target(cells2, extra).gather(1, best)[:, 0]
            loss = (weights * F.smooth_l1_loss(q, y, reduction="none")).mean()
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(online.parameters(), 10.0)
            opt.step()

        out[str(b)] = rate(update, a.seconds, 20)
    print(json.dumps({"torch_updates_per_s": out, "torch_version": torch.__version__}))


if __name__ == "__main__":
    main()
