# On update, rebuild with deintegrate's pose state: the updated bundles at their new poses, every other
# bundle at the poses it was integrated with. What an exact de-integrator would give with the same filter:
# its gap to `deintegrate` is the de-integrator's error alone (from_scratch also moves sub-threshold bundles).
# Slow on purpose, like from_scratch.
name: perfect_deintegrate
