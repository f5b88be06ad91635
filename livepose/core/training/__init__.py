"""The shared training harness of livepose's learned methods (``livepose train``).

- :class:`~livepose.core.training.recipe.TrainRecipe` / :func:`~livepose.core.training.recipe.run_recipe`:
  what a learned method provides (network, batches, loss, validation) and the core's
  runner around it (run folder, seed, threads, device, BatchNorm recalibration, export).
- :func:`livepose.core.training.harness.fit`: the loop (seeded, resumable, progress,
  validation hook, final weights file). See ``docs/training.md``.
- :mod:`livepose.core.training.data`: training scenes from any registered dataset
  (synthetic scenes, real RGB-D folders), cached and resized frames, held-out splits.
- :mod:`livepose.core.training.metrics`: DeepVideoMVS's per-frame depth errors.
"""

from livepose.core.training.harness import (
    FitConfig,
    FitResult,
    batchnorm_recalibration,
    fit,
    load_final_weights,
    recalibrate_batchnorm,
    seed_everything,
    training_out_dir,
)
from livepose.core.training.recipe import TrainContext, TrainRecipe, export_weights, run_recipe


__all__ = ["FitConfig", "FitResult", "batchnorm_recalibration", "fit", "load_final_weights", "recalibrate_batchnorm", "seed_everything",
           "training_out_dir", "TrainRecipe", "TrainContext", "run_recipe", "export_weights"]
