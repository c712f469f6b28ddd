"""The top layer: studies and commands that need the trainer (``zmerge_jax.training``) and the SUMO twin
(``sumo_validate``) together (docs/architecture.md). Nothing below this package imports it."""
