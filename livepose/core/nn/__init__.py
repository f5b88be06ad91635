"""Learned building blocks shared by the learned methods (backbones, pyramids, conv helpers).

- :mod:`livepose.core.nn.mnasnet`: MNASNet with torchvision key names, named stage outputs.
- :mod:`livepose.core.nn.fpn`: feature pyramid (legacy torchvision keys), DVMVS shrinker.
- :mod:`livepose.core.nn.layers`: conv/BN/ReLU helpers, strict loading that names every
  mismatched key.

Submodules are imported on demand so that importing this package stays cheap.
"""
