# The fast simulator calibrated to SUMO by `zmerge calibrate` (2026-12-21):
# from configs/default.yaml
# fit loss 1.103 (uncalibrated 1.788); gaps in docs/sim2sim.md.
# SUMO's vTypes still take driver.*; only the fast simulator scales these parameters.
surrogate:
  params: [lc_assertive, lc_cooperative, lc_speed_gain]
  scales: [0.967, 0.9753, 1.23]
