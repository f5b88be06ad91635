"""The `rgbd` method plugin: sensor depth fused into the core TSDF, exact de-integration.

Registered through the ``livepose`` entry-point group (``pyproject.toml``), exactly as a
third-party method would be; see docs/writing_a_method.md, which uses it as the example.
"""

from livepose import MethodSpec, hookimpl
from livepose.plugins.rgbd.config import RGBDConfig


def _build(cfg):
    from livepose.plugins.rgbd.method import build

    return build(cfg)


@hookimpl
def register_methods():
    return [
        MethodSpec(
            name="rgbd",
            description="RGB-D sensor depth fused into a TSDF (BundleFusion-style); exact de-integration",
            build=_build,
            deintegration="exact",
            needs_depth=True,
            config=RGBDConfig,  # method/rgbd in Hydra's ConfigStore: no yaml
        )
    ]
