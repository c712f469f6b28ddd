"""sumo_validate: the zmerge scenario in the real SUMO (the ground truth), through libsumo.

- ``settings``: SUMO-side settings that the zmerge ``Config`` does not carry (cache, control modes).
- ``network``: the road, routes and ``.sumocfg`` built from a ``Config`` (netconvert), cached by hash.
- ``env``: ``SumoMergeEnv``, each SUMO step read into zmerge_jax's fixed-slot arrays and driven by the
  same observation, profiler, decoding and reward functions; ``pettingzoo_env``: a PettingZoo face.
- ``evaluate`` / ``cli``: ``zmerge sumo-eval``, seeds in parallel processes.
- ``parity``: the sim-to-sim probes (scripted platoon, HV traffic).
- ``sweeps`` (SUMO over demand levels), ``traces`` (their files read back), ``tables`` (SUMO beside the
  fast simulator), ``calibrate`` (``zmerge calibrate``): the sim-to-sim study's SUMO side.

The twin imports zmerge_jax's core only, never its trainer (docs/architecture.md).
"""
