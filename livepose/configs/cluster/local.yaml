# @package _global_
# Sweep jobs side by side on this machine (pip install livepose[cluster]): joblib, one job per core,
# each on one thread so that parallel jobs do not oversubscribe the cores.
#   livepose run -m experiment=table1 dataset=hololens cluster=local
#   ... cluster=local hydra.launcher.n_jobs=2 threads=2      (2 jobs of 2 threads)
defaults:
  - override /hydra/launcher: joblib
threads: 1
hydra:
  launcher:
    n_jobs: -1          # jobs at once (-1 = one per core)
