# The fast simulator calibrated to SUMO by `zmerge calibrate` (2026-12-16):
# from configs/default.yaml
# fit loss 0.836 (uncalibrated 0.862); gaps in docs/sim2sim.md.
# SUMO's vTypes still take driver.*; only the fast simulator scales these parameters.
surrogate:
  params: [lc_assertive, lc_cooperative, lc_speed_gain]
  scales: [1.051, 0.9797, 1.192]
