# Bounded latency: at most one update per time step (largest distance first, the rest carried over),
# and rotation changes count too. See docs/scheduler.md for the trade-off.
defaults:
  - default
  - _self_
max_updates_per_step: 1
rotation_weight_m_per_rad: 0.1
