"""The GPU path's contract, for every method that says it runs on CUDA (issue 18).

Per-method tests (``tests/test_<method>*device*.py``, ``test_deepvideomvs*.py``) check what
moves where inside each plugin; this file checks, once for all of them, what the core
promises: the spec and the training recipe declare the same devices, ``method.device``
follows the run's ``device`` unless set, and ``device=cuda`` on a machine without a GPU
fails before any work, naming the key, in ``livepose run`` and ``livepose train``.
"""

from __future__ import annotations

import pytest
import torch

from livepose.core.config import compose
from livepose.core.errors import ConfigError
from livepose.core.plugins import get_method, iter_names

GPU_METHODS = ("deepvideomvs", "atlas", "neuralrecon")
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without a GPU")
TINY_DATA = ["data.train_scenes=[{name:synthetic,seed:11,n_frames:30,height:48,width:64}]", "data.val_scenes=[]",
             "optim.steps=1", "optim.progress=false"]


def test_exactly_the_learned_methods_run_on_cuda():
    assert sorted(n for n in iter_names("method") if "cuda" in get_method(n).devices) == sorted(GPU_METHODS)
    assert get_method("rgbd").devices == ("cpu",)


@pytest.mark.parametrize("method", GPU_METHODS)
def test_the_spec_and_the_recipe_declare_cpu_and_cuda_and_method_device_follows_the_run(method):
    spec = get_method(method)
    assert spec.devices == ("cpu", "cuda") and spec.recipe().devices == ("cpu", "cuda")
    assert compose("run", [f"method={method}"]).method.device == "cpu"
    assert compose("run", [f"method={method}", "device=cuda:1"]).method.device == "cuda:1"  # ${device}
    assert compose("run", [f"method={method}", "device=cuda", "method.device=cpu"]).method.device == "cpu"
    assert compose("train", [f"method={method}", "device=cuda"]).method.device == "cuda"


@NO_CUDA
@pytest.mark.parametrize("method", GPU_METHODS)
def test_device_cuda_without_a_gpu_fails_before_any_work_in_run_and_train(method, tmp_path):
    from livepose.core.commands.train import train_method
    from livepose.core.runner import run_online

    with pytest.raises(ConfigError, match=r"^device=cuda: torch sees no CUDA GPU on this machine .*use device=cpu"):
        run_online(compose("run", [f"method={method}", "device=cuda", "max_frames=4"]), tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.json").exists()
    with pytest.raises(ConfigError, match=r"^device=cuda: torch sees no CUDA GPU"):
        train_method(get_method(method), compose("train", [f"method={method}", *TINY_DATA, "device=cuda",
                                                           f"out_dir={tmp_path / 'train'}"]))
    assert not (tmp_path / "train").exists()


@pytest.mark.parametrize("method", GPU_METHODS)
def test_an_unknown_device_is_refused_naming_method_device(method):
    from livepose.core.method_config import build_method

    with pytest.raises(ConfigError, match=r"^method\.device: expected cpu, cuda or cuda:N, got 'gpu'"):
        build_method(get_method(method), compose("run", [f"method={method}", "method.device=gpu"]).method)
