#!/usr/bin/env python3
"""PyTorch twin of `sos bench learner`'s Crafting update on configs/crafting.toml's skills
network: the object set encoder alone (two layers per object, the 3 × 3 cells around the
agent, max and mean pooling), the first layer over the pooled units and the rows' dense inputs,
a hidden layer, a dueling head; double DQN on s' with the target network, the hand-over rows'
targets from the target network on the rest of their chain, a PER-weighted Huber loss, gradient
clipping and Adam, on one CPU thread, timed the same way as the candle update.

The sizes are the candle bench's batch, passed in: the items, the rows each item is relabelled
into, the objects of each item's s and s', the hand-over rows. The objects are packed as the
candle learner packs them (no padding): each (row, object) pair is one row of the encoder's
per-object layers, pooled per row with scatter-reduce.

Installs torch into bench/.venv on first use (not a test dependency). Prints one JSON line:
{"torch_crafting_sos_updates_per_s": ..., "torch_version": ...}.
Usage: bench/torch_objects.py --extra 122 --width 45 --local 90 --units 64 --hidden 256 \
       --actions 7 --rows-per-item 10,9,... --objects-s 12,13,... --objects-n 12,12,... \
       --handovers 3 --seconds 3
"""
import argparse, json

from bench_venv import ensure, rate


def ints(s):
    return [int(x) for x in s.split(",") if x]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--extra", type=int, required=True)
    p.add_argument("--width", type=int, required=True)
    p.add_argument("--local", type=int, required=True)
    p.add_argument("--units", type=int, required=True)
    p.add_argument("--hidden", type=int, required=True)
    p.add_argument("--actions", type=int, default=7)
    p.add_argument("--rows-per-item", type=ints, required=True)
    p.add_argument("--objects-s", type=ints, required=True)
    p.add_argument("--objects-n", type=ints, required=True)
    p.add_argument("--handovers", type=int, default=0)
    p.add_argument("--seconds", type=float, default=3.0)
    a = p.parse_args()
    ensure("torch", "torch", "bench/torch_objects.py")
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    torch.set_num_threads(1)
    torch.manual_seed(0)
    items = len(a.rows_per_item)
    assert len(a.objects_s) == items and len(a.objects_n) == items

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            u, h = a.units, a.hidden
            self.wx = nn.Linear(a.width, u, bias=False)
            self.wd = nn.Linear(a.extra, u)
            self.wl = nn.Linear(a.local, u, bias=False)
            self.w2 = nn.Linear(u, u)
            self.wp = nn.Linear(2 * u, h, bias=False)
            self.l1 = nn.Linear(a.extra, h)
            self.l2 = nn.Linear(h, h)
            self.value = nn.Linear(h, 1)
            self.adv = nn.Linear(h, a.actions)

        def forward(self, b):
            # b: the packed batch of one set of rows (see `batch`).
            obj = self.wx(b["x"])  # [objects, u], once per observation's object
            d = self.wd(b["extra"]) + self.wl(b["local"])[b["group"]]  # [rows, u]
            h1 = F.relu(obj[b["pair_obj"]] + d[b["pair_row"]])  # [pairs, u]
            h2 = F.relu(self.w2(h1))
            rows, u = d.shape
            idx = b["pair_row"][:, None].expand(-1, u)
            mx = torch.zeros(rows, u).scatter_reduce(0, idx, h2, "amax", include_self=False)
            mean = torch.zeros(rows, u).index_add(0, b["pair_row"], h2) / b["count"][:, None]
            x = F.relu(self.wp(torch.cat([mx, mean], 1)) + self.l1(b["extra"]))
            x = F.relu(self.l2(x))
            adv = self.adv(x)
            return self.value(x) + adv - adv.mean(1, keepdim=True)

    def batch(objects, rows_per_item):
        """Random inputs of the given sizes: each item's objects, its rows (all reading its
        objects), the rows' dense inputs and the items' cells around the agent, one-hot."""
        x = torch.rand(sum(objects), a.width).round()
        start = [0]
        for n in objects:
            start.append(start[-1] + n)
        group, pair_obj, pair_row = [], [], []
        for i, r in enumerate(rows_per_item):
            for _ in range(r):
                row = len(group)
                group.append(i)
                for o in range(start[i], start[i + 1]):
                    pair_obj.append(o)
                    pair_row.append(row)
        rows = len(group)
        local = torch.zeros(len(objects), a.local)
        local[torch.arange(len(objects))[:, None], torch.randint(0, a.local, (len(objects), 9))] = 1
        group = torch.tensor(group)
        count = torch.tensor([float(objects[g]) for g in group.tolist()])
        return {
            "x": x,
            "extra": torch.rand(rows, a.extra).round(),
            "local": local,
            "group": group,
            "pair_obj": torch.tensor(pair_obj),
            "pair_row": torch.tensor(pair_row),
            "count": count,
        }

    online, target = Net(), Net()
    target.load_state_dict(online.state_dict())
    opt = torch.optim.Adam(online.parameters(), lr=1e-4)
    rows = sum(a.rows_per_item)
    s = batch(a.objects_s, a.rows_per_item)
    # ψ̄'s rows: s' under every row's chain, then the hand-over rows' rest of their chain on
    # s' (the next-state form), each reading its item's objects.
    n = batch(a.objects_n, a.rows_per_item)
    handed = [a.objects_n[i % items] for i in range(a.handovers)]
    t = batch(a.objects_n + handed, a.rows_per_item + [1] * a.handovers)
    actions = torch.randint(0, a.actions, (rows,))
    rewards = (torch.rand(rows) < 0.05).float()
    done = (torch.rand(rows) < 0.05).float()
    weights = torch.rand(rows)
    handover = torch.zeros(rows, dtype=torch.bool)
    handover[: a.handovers] = True

    def update():
        q = online(s).gather(1, actions[:, None])[:, 0]
        with torch.no_grad():
            best = online(n).argmax(1, keepdim=True)
            qt = target(t)
            y = rewards + 0.9 * (1 - done) * qt[:rows].gather(1, best)[:, 0]
            rest = 0.9 * qt[rows:].max(1).values
            y[: a.handovers] = rest
        loss = (weights * F.smooth_l1_loss(q, y, reduction="none")).mean()
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(online.parameters(), 10.0)
        opt.step()

    print(
        json.dumps(
            {
                "torch_crafting_sos_updates_per_s": rate(update, a.seconds, 10),
                "torch_version": torch.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
