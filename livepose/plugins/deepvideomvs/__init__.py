"""The `deepvideomvs` method plugin: FusionNet (or PairNet) depth per keyframe, fused into the core TSDF.

DeepVideoMVS (Duzceker et al., CVPR 2021) predicts a depth map per keyframe from the
keyframe, measurement frames chosen from a keyframe buffer, and (the fusion network) a
ConvLSTM state carried along the video; ``method.network=pair`` selects its pair network,
which has no state. livepose fuses the depths into a TSDF, so de-integration is exact.
See docs/deepvideomvs.md. Options: :class:`~.config.DeepVideoMVSConfig` (no yaml).
Heavy imports (torch) happen in ``build`` and the training recipe only.
"""

from livepose import MethodSpec, hookimpl
from livepose.plugins.deepvideomvs.config import DeepVideoMVSConfig


def _build(cfg: DeepVideoMVSConfig):
    from livepose.plugins.deepvideomvs.method import build

    return build(cfg)


def _recipe():
    from livepose.plugins.deepvideomvs.train import FusionNetRecipe

    return FusionNetRecipe()


@hookimpl
def register_methods():
    return [
        MethodSpec(
            name="deepvideomvs",
            description="DeepVideoMVS FusionNet or PairNet depth per keyframe fused into a TSDF; exact de-integration",
            build=_build,
            deintegration="exact",
            needs_depth=False,
            config=DeepVideoMVSConfig,  # method/deepvideomvs in Hydra's ConfigStore: no yaml
            recipe=_recipe,  # livepose train method=deepvideomvs
            devices=("cpu", "cuda"),  # FusionNet on method.device; the TSDF, the depth store and the buffer's poses on the CPU
        )
    ]
