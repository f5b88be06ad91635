"""The `deepvideomvs` method plugin: FusionNet depth per keyframe, fused into the core TSDF.

DeepVideoMVS (Duzceker et al., CVPR 2021) predicts a depth map per keyframe from the
keyframe, measurement frames chosen from a keyframe buffer, and a ConvLSTM state carried
along the video; livepose fuses the depths into a TSDF, so de-integration is exact.
See docs/deepvideomvs.md. Heavy imports (torch) happen in ``build``/``train`` only.
"""

from livepose import MethodSpec, hookimpl


def _build(cfg):
    from livepose.plugins.deepvideomvs.method import build

    return build(cfg)


def _train(cfg):
    from livepose.plugins.deepvideomvs.train import train

    return train(cfg)


@hookimpl
def register_methods():
    return [
        MethodSpec(
            name="deepvideomvs",
            description="DeepVideoMVS FusionNet depth per keyframe fused into a TSDF; exact de-integration",
            build=_build,
            deintegration="exact",
            needs_depth=False,
            train=_train,
        )
    ]
