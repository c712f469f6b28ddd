"""Compare SUMO's inserted speed with candidate rules (gap from getLeader = bumper gap - minGap)."""
import json, math, sys
import numpy as np
a, b, T, s0, V0, DT = 2.6, 4.5, 1.0, 2.5, 32.0, 0.1
C = 2 * math.sqrt(a * b)
THR = float(sys.argv[2]) if len(sys.argv) > 2 else 0.1  # ACCEL2SPEED(1) in 1.2x+; 1.0 in older SUMO
def rule_a(g, vl):  # largest v <= V0 with g >= v*T + v*(v-vl)/C   (g excludes minGap)
    if g is None: return V0
    if g >= max(0, V0 * T + V0 * (V0 - vl) / C): return V0
    # solve v^2/C + v (T - vl/C) - g = 0
    B = T - vl / C
    v = (-B + math.sqrt(B * B + 4 * g / C)) / (2 / C)
    return max(0.0, min(V0, v))
def idm_step(v, g, vl):  # MSCFModel_IDM::_v with respectMinGap, 1 iteration, desSpeed 32
    gg = max(1e-6, g + s0); s = max(0., v * T + v * (v - vl) / C) + s0
    acc = a * (1 - (v / V0) ** 4 - (s / gg) ** 2)
    return max(0.0, v + acc * DT)
def rule_b(g, vl):  # one IDM step from v0
    return V0 if g is None else idm_step(V0, g, vl)
def rule_c(g, vl, v=V0):  # MSCFModel_IDM::insertionFollowSpeed (iterated)
    if g is None: return V0
    for _ in range(1000):
        if g >= max(0., v * T + v * (v - vl) / C): return v
        v2 = idm_step(v, g, vl); v3 = idm_step(v2, g, vl)
        if v2 - v3 < THR: return v2
        v = v2
    return v
tag = sys.argv[1] if len(sys.argv) > 1 else 'ins'
print(f"{'t':>6} {'id':>7} {'gap':>7} {'v_lead':>7} {'v_sumo':>7} {'ruleA':>7} {'ruleB':>7} {'ruleC':>7}")
allrows = []
for s in (1, 2, 3):
    L = json.load(open(f'results/{tag}_s{s}.json'))['ins_log']
    for i, r in enumerate(L):
        g, vl = r['gap'], r['v_lead']
        row = (r['v_ins'], rule_a(g, vl), rule_b(g, vl), rule_c(g, vl)); allrows.append(row)
        if s == 1 and r['lane'] == 'm0' and sum(1 for x in L[:i + 1] if x['lane'] == 'm0') <= 20:
            print(f"{r['t']:6.1f} {r['id']:>7} {g if g is not None else float('nan'):7.2f} {vl if vl is not None else float('nan'):7.2f} {r['v_ins']:7.2f} {row[1]:7.2f} {row[2]:7.2f} {row[3]:7.2f}")
X = np.array(allrows)
for j, nm in ((1, 'A (largest v with secure gap)'), (2, 'B (one IDM step from v0)'), (3, 'C (SUMO insertionFollowSpeed, iterated IDM)')):
    e = X[:, j] - X[:, 0]
    print(f"rule {nm}: n={len(e)} MAE={np.abs(e).mean():.3f} max|err|={np.abs(e).max():.3f} share |err|<0.01: {(np.abs(e)<0.01).mean():.2f}")
nz = X[:, 0] > 0.01
print('insertions with v>0.01:', nz.sum(), 'of', len(X))
for j, nm in ((1, 'A'), (2, 'B'), (3, 'C')):
    e = X[nz, j] - X[nz, 0]; print(f'  v>0 subset rule {nm}: MAE={np.abs(e).mean():.3f} max={np.abs(e).max():.3f}')
