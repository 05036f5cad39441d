# Independent reference for libs/agent/tests/golden.rs, in PyTorch (dense form: flattened per-cell
# embeddings, autograd). Run: python3 libs/agent/tests/golden_reference.py  (needs torch)
import math, torch
torch.set_default_dtype(torch.float64)
CELLS, OBJ, E, H, A, S, N = 28, 10, 2, 4, 7, 2, 2
EXTRA = 4 + 3 + N * S
shapes = [("adv.b", [A]), ("adv.w", [H, A]), ("embed", [OBJ, E]), ("l1.b", [H]), ("l1.cells", [CELLS, E, H]),
          ("l1.extra", [EXTRA, H]), ("l2.b", [H]), ("l2.w", [H, H]), ("value.b", [1]), ("value.w", [H, 1])]
def params(phase):
    out, i = {}, 0
    for name, shape in shapes:
        n = math.prod(shape)
        out[name] = torch.tensor([0.5 * math.sin(1.3 * (i + k) + phase) for k in range(n)]).reshape(shape)
        i += n
    return out
def encode(obs, chain):
    cells = torch.tensor(obs[:CELLS])
    extra = torch.zeros(EXTRA)
    extra[obs[CELLS]] = 1; extra[4 + obs[CELLS + 1]] = 1
    for slot in range(N):
        extra[7 + slot * S + chain[min(slot, len(chain) - 1)]] = 1
    return cells, extra
def q(p, obs, chain):
    cells, extra = encode(obs, chain)
    x = torch.cat([p["embed"][cells].flatten(), extra])
    w1 = torch.cat([p["l1.cells"].reshape(CELLS * E, H), p["l1.extra"]])
    h = torch.relu(torch.relu(x @ w1 + p["l1.b"]) @ p["l2.w"] + p["l2.b"])
    adv = h @ p["adv.w"] + p["adv.b"]
    return h @ p["value.w"] + p["value.b"] + adv - adv.mean()
def grid(agent, red, blue):
    g = [2] * 7 + [2, 2, 2, 1, 1, 1, 2] + [2, 6, 6, 1, 1, 1, 2] + [2] * 7
    g[red] = 4; g[blue] = 5; g[agent] = 3
    return g
items = [  # s, s', action, (r_red, r_blue), chain, PER weight
    (grid(17, 11, 12) + [2, 0], grid(16, 11, 12) + [2, 0], 2, (0.0, 0.0), [0], 1.0),
    (grid(17, 11, 12) + [2, 1], grid(17, 16, 12) + [2, 0], 4, (1.0, 0.0), [0, 1], 0.5),
    (grid(18, 11, 12) + [3, 0], grid(18, 11, 12) + [0, 0], 0, (0.0, 0.0), [0, 1], 0.8),
]
online, target = params(0.0), params(0.7)
for t in online.values(): t.requires_grad_(True)
gamma, loss = 0.9, 0.0
for s, s2, a, r, chain, w in items:
    success = r[chain[0]] > 0.0
    if len(chain) == 1:
        reward, term = r[chain[0]], success
    elif success:
        reward, term = q(target, s, chain[1:])[a].item(), True   # paper: psi_bar(s, a, rest)
    else:
        reward, term = 0.0, False
    with torch.no_grad():
        a2 = q(online, s2, chain).argmax().item()
        y = reward + (0.0 if term else gamma * q(target, s2, chain)[a2].item())
    delta = q(online, s, chain)[a] - y
    print("reward", reward, "y", y, "delta", delta.item())
    loss = loss + w * torch.nn.functional.smooth_l1_loss(delta, torch.tensor(0.0)) / len(items)
loss.backward()
print("loss", loss.item())
for name in ["adv.b", "embed", "l1.b", "value.w"]:
    print(name, [round(v, 9) for v in online[name].grad.flatten().tolist()])
print("l1.cells[cell 17]", [round(v, 9) for v in online["l1.cells"].grad[17].flatten().tolist()])
