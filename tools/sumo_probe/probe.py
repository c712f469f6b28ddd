"""Probe SUMO 1.28 IDM+LC2013 on the zmerge 320 m merge. Usage:
  probe.py --seed N [--overtake-right] [--lccoop X] [--log-insert K] [--tag T]
Writes results/<tag>_s<seed>.json."""
import argparse, json, os
import numpy as np
import libsumo as ts, sumolib

ap = argparse.ArgumentParser()
ap.add_argument('--seed', type=int, default=1)
ap.add_argument('--overtake-right', action='store_true')
ap.add_argument('--lccoop', type=float, default=None)
ap.add_argument('--log-insert', type=int, default=0)
ap.add_argument('--tag', default='base')
ap.add_argument('--depart-speed', default='max')
ap.add_argument('--T', type=float, default=300.0)
A = ap.parse_args()
DT = 0.1
os.makedirs('results', exist_ok=True)
lc = '' if A.lccoop is None else f' lcCooperative="{A.lccoop}"'
rou = f'rou_{A.tag}.rou.xml'
open(rou, 'w').write(f'''<routes>
 <vType id="hv" carFollowModel="IDM" accel="2.6" decel="4.5" emergencyDecel="9" tau="1" minGap="2.5"
        length="5" delta="4" speedDev="0" laneChangeModel="LC2013"{lc}/>
 <route id="r_main" edges="main merge out"/>
 <route id="r_ramp" edges="ramp merge out"/>
 <flow id="m0" type="hv" route="r_main" begin="0" end="{A.T}" period="exp(1.0)" departLane="0" departSpeed="{A.depart_speed}" departPos="base"/>
 <flow id="m1" type="hv" route="r_main" begin="0" end="{A.T}" period="exp(1.0)" departLane="1" departSpeed="{A.depart_speed}" departPos="base"/>
 <flow id="rp" type="hv" route="r_ramp" begin="0" end="{A.T}" period="exp(0.25)" departLane="0" departSpeed="{A.depart_speed}" departPos="base"/>
</routes>''')
cmd = [sumolib.checkBinary('sumo'), '-n', 'merge.net.xml', '-r', rou, '--step-length', str(DT),
       '--collision.action', 'remove', '--collision.mingap-factor', '0', '--seed', str(A.seed),
       '--no-step-log', 'true', '--no-warnings', 'true', '--end', str(A.T)]
if A.overtake_right:
    cmd += ['--lanechange.overtake-right', 'true']
ts.start(cmd)

OFF = {'main': 0., 'ramp': 100., 'merge': 200., 'out': 300.}
def dlane(lid):  # design lane: 0 ramp/accel, 1 right main, 2 left main
    e, i = lid.rsplit('_', 1); i = int(i)
    if e == 'ramp': return 0
    if e == 'main' or e == 'out': return i + 1
    return i  # merge
prev = {}      # id -> (dlane, v)
first_speed = {'m0': [], 'm1': [], 'rp': []}
inserted = {'m0': 0, 'm1': 0, 'rp': 0}
loaded = {'m0': 0, 'm1': 0, 'rp': 0}
arrived = {'m0': 0, 'm1': 0, 'rp': 0}; arrived_t = []
merges = []   # (x, v, t)
lc_up = {'main': 0, 'ramp': 0}; lc_down = {'main': 0, 'ramp': 0}
speed_at_200 = {}
stopped_accel = set(); stopped_ramp = set(); wait_accel = {}
teleports = 0; collisions = 0; coll_ids = []
lane_counts = np.zeros(3)
accs = []
win = {}  # window -> [sum v, n]
ramp_prof = {}  # x bin -> [sum v, n] for lane-0 ramp vehicles
ins_log = []
nsteps = int(round(A.T / DT))
for k in range(nsteps):
    ts.simulationStep()
    t = ts.simulation.getTime()
    for vid in ts.simulation.getLoadedIDList(): loaded[vid.split('.')[0]] += 1
    for vid in ts.simulation.getArrivedIDList():
        arrived[vid.split('.')[0]] += 1; arrived_t.append(t)
    teleports += len(ts.simulation.getStartingTeleportIDList())
    c = ts.simulation.getCollidingVehiclesIDList(); collisions += len(c); coll_ids += list(c)
    dep = set(ts.simulation.getDepartedIDList())
    cur = {}
    w = int((t - 1e-9) // 30)
    ws = win.setdefault(w, [0., 0])
    for vid in ts.vehicle.getIDList():
        lid = ts.vehicle.getLaneID(vid); v = ts.vehicle.getSpeed(vid); pos = ts.vehicle.getLanePosition(vid)
        e = lid.rsplit('_', 1)[0]; x = OFF[e] + pos; dl = dlane(lid); f = vid.split('.')[0]
        cur[vid] = (dl, v)
        lane_counts[dl] += 1; ws[0] += v; ws[1] += 1
        if vid in dep:
            inserted[f] += 1; first_speed[f].append(v)
            if f in ('m0', 'm1'):
                L = ts.vehicle.getLeader(vid, 1000.)
                ins_log.append(dict(t=t, id=vid, lane=f, v_ins=v, pos=pos,
                                    leader=L[0] if L else None, gap=L[1] if L else None,
                                    v_lead=ts.vehicle.getSpeed(L[0]) if L else None))
        if vid in prev:
            pdl, pv = prev[vid]
            accs.append((v - pv) / DT)
            if pdl == 0 and dl == 1: merges.append((x, v, t))
            elif pdl == 1 and dl == 2: lc_up[('ramp' if f == 'rp' else 'main')] += 1
            elif pdl == 2 and dl == 1: lc_down[('ramp' if f == 'rp' else 'main')] += 1
        if dl == 0:
            if e == 'merge':
                if vid not in speed_at_200: speed_at_200[vid] = v
                if v < 0.1: stopped_accel.add(vid); wait_accel[vid] = wait_accel.get(vid, 0) + DT
            elif v < 0.1: stopped_ramp.add(vid)
            b = int(x // 20) * 20; rp = ramp_prof.setdefault(b, [0., 0]); rp[0] += v; rp[1] += 1
    prev = cur
pend = list(ts.simulation.getPendingVehicles())
pending = {'m0': 0, 'm1': 0, 'rp': 0}
for vid in pend: pending[vid.split('.')[0]] += 1
on_ramp_end = sum(1 for vid, (dl, v) in prev.items() if dl == 0)
ts.close()

def q(a, p): return float(np.percentile(a, p)) if len(a) else None
acc = np.abs(np.array(accs))
mx = np.array([m[0] for m in merges]); mv = np.array([m[1] for m in merges])
s200 = np.array(list(speed_at_200.values()))
R = dict(tag=A.tag, seed=A.seed,
 inserted=inserted, loaded=loaded, pending=pending, loaded_minus_departed={k: loaded[k] - inserted[k] for k in loaded},
 arrived=arrived, outflow_vph=len(arrived_t) / A.T * 3600,
 outflow_vph_60_300=sum(1 for x in arrived_t if x > 60) / (A.T - 60) * 3600,
 ins_speed={f: dict(mean=float(np.mean(s)), min=float(np.min(s)), p10=q(s, 10), p50=q(s, 50), p90=q(s, 90)) if s else None for f, s in first_speed.items()},
 mean_speed_windows=[round(win[w][0] / max(win[w][1], 1), 2) for w in sorted(win)],
 veh_windows=[round(win[w][1] / 300, 1) for w in sorted(win)],
 merges=len(merges), merge_x=dict(p10=q(mx, 10), p50=q(mx, 50), p90=q(mx, 90), min=float(mx.min()) if len(mx) else None, max=float(mx.max()) if len(mx) else None),
 merge_v=dict(p10=q(mv, 10), p50=q(mv, 50), p90=q(mv, 90)),
 stopped_accel=len(stopped_accel), stopped_ramp=len(stopped_ramp), on_ramp_or_accel_end=on_ramp_end,
 speed_at_200=dict(n=len(s200), mean=float(s200.mean()) if len(s200) else None, p10=q(s200, 10), p50=q(s200, 50), p90=q(s200, 90)),
 stop_time_accel=dict(p50=q(list(wait_accel.values()), 50), p90=q(list(wait_accel.values()), 90), max=max(wait_accel.values()) if wait_accel else None),
 teleports=teleports, collisions=collisions,
 mean_lane_counts=(lane_counts / nsteps).round(2).tolist(),
 lc_main_1to2=lc_up, lc_main_2to1=lc_down,
 lc_per_main_vehicle=(lc_up['main'] + lc_down['main']) / max(inserted['m0'] + inserted['m1'], 1),
 lc_per_vehicle_all=(sum(lc_up.values()) + sum(lc_down.values())) / max(sum(inserted.values()), 1),
 acc_mean_abs=float(acc.mean()), acc_gt_147=float((acc > 1.47).mean()), acc_gt_212=float((acc > 2.12).mean()),
 acc_gt_147_pos=float((np.array(accs) > 1.47).mean()), acc_lt_m147=float((np.array(accs) < -1.47).mean()),
 ramp_speed_profile={b: round(ramp_prof[b][0] / ramp_prof[b][1], 2) for b in sorted(ramp_prof)},
 ins_log=ins_log)
json.dump(R, open(f'results/{A.tag}_s{A.seed}.json', 'w'), indent=1)
print(json.dumps({k: v for k, v in R.items() if k != 'ins_log'}))
