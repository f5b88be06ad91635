# On update, integrate the bundle again at its new poses without removing the stale contribution (naive baseline).
name: reintegrate
