"""The `atlas` method plugin: Atlas (Murez et al. 2020) with exact linear de-integration.

2D features are back-projected into a sparse voxel grid as a running SUM and COUNT
(Avg+); a stale bundle's features are subtracted exactly (Avg-), and the 3D network
re-predicts the TSDF only around what changed. See docs/atlas.md.
"""

from livepose import MethodSpec, hookimpl
from livepose.plugins.atlas.config import AtlasMethodConfig


def _build(cfg):
    from livepose.plugins.atlas.method import build

    return build(cfg)


def _recipe():
    from livepose.plugins.atlas.train import AtlasRecipe  # torch and the training code only when training

    return AtlasRecipe()


@hookimpl
def register_methods():
    return [
        MethodSpec(
            name="atlas",
            description="Atlas: back-projected 2D features averaged in a voxel grid, 3D CNN to TSDF; exact de-integration",
            build=_build,
            deintegration="exact",
            needs_depth=False,
            z_up=True,
            config=AtlasMethodConfig,  # method/atlas in Hydra's ConfigStore: no yaml
            recipe=_recipe,  # livepose train method=atlas, run by livepose.core.training.run_recipe
            devices=("cpu", "cuda"),  # the 2D/3D networks on method.device; feature sums, TSDF and evaluation on the CPU
        )
    ]
