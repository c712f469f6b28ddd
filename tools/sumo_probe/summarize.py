import json, numpy as np, sys
tags = sys.argv[1:] or ['base', 'otr', 'coop0']
keys = [('inserted','m0'),('inserted','m1'),('inserted','rp'),('pending','m0'),('pending','m1'),('pending','rp'),
        ('outflow_vph',),('outflow_vph_60_300',),
        ('ins_speed','m0','mean'),('ins_speed','m0','min'),('ins_speed','m0','p50'),('ins_speed','m0','p90'),
        ('ins_speed','m1','mean'),('ins_speed','m1','p50'),('ins_speed','m1','p90'),
        ('ins_speed','rp','mean'),('ins_speed','rp','p10'),('ins_speed','rp','p50'),
        ('merges',),('merge_x','p10'),('merge_x','p50'),('merge_x','p90'),('merge_v','p10'),('merge_v','p50'),('merge_v','p90'),
        ('stopped_accel',),('stopped_ramp',),('on_ramp_or_accel_end',),('speed_at_200','mean'),('speed_at_200','p10'),('speed_at_200','p50'),('speed_at_200','p90'),
        ('stop_time_accel','p50'),('stop_time_accel','p90'),('stop_time_accel','max'),('teleports',),('collisions',),('mean_lane_counts',0),('mean_lane_counts',1),('mean_lane_counts',2),
        ('lc_main_1to2','main'),('lc_main_2to1','main'),('lc_main_1to2','ramp'),('lc_main_2to1','ramp'),('lc_per_main_vehicle',),
        ('acc_mean_abs',),('acc_gt_147',),('acc_gt_212',),('acc_gt_147_pos',),('acc_lt_m147',)]
def get(d, k):
    for p in k: d = d[p]
    return d
for tag in tags:
    R = [json.load(open(f'results/{tag}_s{s}.json')) for s in (1, 2, 3)]
    print(f'=== {tag}')
    for k in keys:
        vals = [get(r, k) for r in R]
        print(f"{'.'.join(map(str,k)):28s}", '  '.join(f'{v:8.2f}' for v in vals), f' | mean {np.mean(vals):8.2f}')
    print('mean speed per 30s:'); [print('  s%d'%r['seed'], r['mean_speed_windows']) for r in R]
    print('  mean', np.round(np.mean([r['mean_speed_windows'] for r in R], 0), 2).tolist())
    print('veh on net per 30s (mean count):', np.round(np.mean([r['veh_windows'] for r in R], 0), 1).tolist())
    print('ramp lane-0 speed by x bin:', {b: round(np.mean([r['ramp_speed_profile'].get(b, np.nan) for r in R]), 1) for b in R[0]['ramp_speed_profile']})
