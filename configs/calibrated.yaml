# The fast simulator calibrated to SUMO by `zmerge calibrate` (2026-12-21):
# from configs/default.yaml
# fit loss 0.292 (uncalibrated 0.486); gaps in docs/sim2sim.md.
# SUMO's vTypes still take driver.*; only the fast simulator scales these parameters.
surrogate:
  params: [lc_assertive, lc_cooperative, lc_speed_gain]
  scales: [0.959, 1, 1.479]
