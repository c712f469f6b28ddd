# The fast simulator calibrated to SUMO by `zmerge calibrate` (2026-12-20):
# from configs/default.yaml
# fit loss 0.821 (uncalibrated 1.358); gaps in docs/sim2sim.md.
# SUMO's vTypes still take driver.*; only the fast simulator scales these parameters.
surrogate:
  params: [lc_assertive, lc_cooperative, lc_speed_gain]
  scales: [0.9885, 0.9863, 1.23]
