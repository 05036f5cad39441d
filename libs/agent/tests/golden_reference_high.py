# Independent reference for the high-level case of libs/agent/tests/golden.rs, in HIPS autograd
# (numpy with reverse-mode autodiff; dense form: flattened per-cell embeddings, no chain slots,
# one output per chain). SMDP targets: y = R + gamma^k (1 - terminated) Q_bar(s', argmax Q(s')).
# Run: pip install autograd numpy && python3 libs/agent/tests/golden_reference_high.py
import math
import autograd.numpy as np
from autograd import grad
CELLS, OBJ, E, H, A = 28, 10, 2, 4, 3
EXTRA = 4 + 3
shapes = [("adv.b", [A]), ("adv.w", [H, A]), ("embed", [OBJ, E]), ("l1.b", [H]), ("l1.cells", [CELLS, E, H]),
          ("l1.extra", [EXTRA, H]), ("l2.b", [H]), ("l2.w", [H, H]), ("value.b", [1]), ("value.w", [H, 1])]
def params(phase):
    out, i = {}, 0
    for name, shape in shapes:
        n = math.prod(shape)
        out[name] = np.array([0.5 * math.sin(1.3 * (i + k) + phase) for k in range(n)]).reshape(shape)
        i += n
    return out
def encode(obs):
    extra = [0.0] * EXTRA
    extra[obs[CELLS]] = 1.0; extra[4 + obs[CELLS + 1]] = 1.0
    return obs[:CELLS], np.array(extra)
def q(p, obs):
    cells, extra = encode(obs)
    x = np.concatenate([p["embed"][np.array(cells)].flatten(), extra])
    w1 = np.concatenate([p["l1.cells"].reshape(CELLS * E, H), p["l1.extra"]])
    h = np.maximum(np.maximum(x @ w1 + p["l1.b"], 0) @ p["l2.w"] + p["l2.b"], 0)
    adv = h @ p["adv.w"] + p["adv.b"]
    return h @ p["value.w"] + p["value.b"] + adv - np.mean(adv)
def grid(agent, red, blue):
    g = [2] * 7 + [2, 2, 2, 1, 1, 1, 2] + [2, 6, 6, 1, 1, 1, 2] + [2] * 7
    g[red] = 4; g[blue] = 5; g[agent] = 3
    return g
items = [  # s, s', chain index, R, k, terminated, PER weight
    (grid(17, 11, 12) + [2, 0], grid(16, 11, 12) + [2, 0], 2, 0.0, 3, False, 1.0),
    (grid(17, 11, 12) + [2, 1], grid(17, 16, 12) + [2, 0], 0, 0.59049, 5, True, 0.5),
    (grid(18, 11, 12) + [3, 0], grid(18, 11, 12) + [0, 0], 1, 0.25, 1, False, 0.8),
]
online, target = params(0.0), params(0.7)
gamma = 0.9
def huber(x):
    return np.where(np.abs(x) <= 1.0, 0.5 * x * x, np.abs(x) - 0.5)
targets = []
for s, s2, a, R, k, term, w in items:
    a2 = int(np.argmax(q(online, s2)))
    y = R + (0.0 if term else gamma ** k * q(target, s2)[a2])
    targets.append(y)
def loss(p):
    total = 0.0
    for (s, s2, a, R, k, term, w), y in zip(items, targets):
        total = total + w * huber(q(p, s)[a] - y) / len(items)
    return total
for (s, s2, a, R, k, term, w), y in zip(items, targets):
    print("y", float(y), "delta", float(q(online, s)[a] - y))
print("loss", float(loss(online)))
g = grad(loss)(online)
for name in ["adv.b", "embed", "l1.b", "value.w"]:
    print(name, [round(float(v), 9) for v in g[name].flatten()])
print("l1.cells[cell 17]", [round(float(v), 9) for v in g["l1.cells"][17].flatten()])
