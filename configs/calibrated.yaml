# The fast simulator calibrated to SUMO by `zmerge calibrate` (2026-12-13):
# from configs/default.yaml
# fit loss 3.980 (uncalibrated 4.995); gaps in docs/sim2sim.md.
# SUMO's vTypes still take driver.*; only the fast simulator scales these parameters.
surrogate:
  params: [lc_assertive, lc_cooperative, lc_cooperative_margin, lc_speed_gain, lc_keep_right]
  scales: [1.034, 0.9971, 1.32, 0.4197, 0.6692]
