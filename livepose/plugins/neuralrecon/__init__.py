"""The `neuralrecon` method plugin: NeuralRecon with a learned de-integration GRU (G-).

F+ fuses each bundle (fragment) into a persistent sparse hidden state with the GRU G+;
F- is a second GRU, G-, trained with a time-dependent ground truth (method.train.target) to
remove a stale bundle's contribution (the livepose paper, Sec. 4.4). See docs/neuralrecon.md.
"""

from livepose import MethodSpec, hookimpl
from livepose.plugins.neuralrecon.config import NeuralReconMethodConfig


def _build(cfg):
    from livepose.plugins.neuralrecon.method import build

    return build(cfg)


def _recipe():
    from livepose.plugins.neuralrecon.train import NeuralReconRecipe

    return NeuralReconRecipe()


@hookimpl
def register_methods():
    return [
        MethodSpec(
            name="neuralrecon",
            description="NeuralRecon (sparse GRU fusion of image features) with learned GRU de-integration; RGB only",
            build=_build,
            deintegration="learned",
            needs_depth=False,
            # not z_up: its fragment volume sits on the floor (z_placement) in training, a prior a
            # scene without a known floor cannot give; aligning the hololens sample lowered F
            # (docs/neuralrecon.md)
            config=NeuralReconMethodConfig,  # method/neuralrecon in Hydra's ConfigStore: no yaml
            recipe=_recipe,  # livepose train method=neuralrecon (livepose.core.training.run_recipe)
            # the networks and the scene's hidden state follow method.device; TSDF map to mesh, the
            # live GT and the evaluation stay on the CPU (docs/neuralrecon.md, "On a GPU")
            devices=("cpu", "cuda"),
        )
    ]
