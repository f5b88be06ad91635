"""``livepose train method=<name> [hydra overrides]``: train a learned method.

Composes the ``train`` config (``livepose/configs/train.yaml`` + ``method/<name>.yaml``),
looks the method up in the registry and runs its ``MethodSpec.recipe`` through
:func:`livepose.core.training.run_recipe` (or calls its own ``MethodSpec.train(cfg)``).
"""

from __future__ import annotations

import json
import sys
from typing import Any, Optional

from livepose.core.errors import ConfigError, LiveposeError


def trainable_methods() -> list[str]:
    from livepose.core.plugins import registry

    return sorted(name for name, reg in registry("method").items() if reg.spec.trainable)


def _method_from_argv(argv: list[str]) -> Optional[str]:
    for arg in argv:
        if arg.startswith("method=") or arg.startswith("+method="):
            return arg.split("=", 1)[1].strip()
    return None


def check_trainable(name: Optional[str]) -> Any:
    """The spec of method ``name``, or a ConfigError saying which methods can be trained."""
    from livepose.core.plugins import get_method

    trainable = ", ".join(trainable_methods()) or "(none installed)"
    if not name:
        raise ConfigError(f"livepose train: name the method to train with method=<name>; trainable methods: {trainable}")
    spec = get_method(name)  # UnknownNameError lists the installed methods
    if not spec.trainable:
        raise ConfigError(f"method {name!r} cannot be trained (its plugin gives no training recipe); trainable methods: {trainable}")
    return spec


def train_method(spec: Any, cfg: Any) -> Any:
    """Train ``spec``'s method under the composed ``train`` config ``cfg``; returns its figures.

    The method node is checked first (a typed config: types and ranges; else the yaml's
    keys), so a misspelt ``method.train.<key>`` names itself before any data is loaded.
    """
    if spec.config is not None:
        from livepose.core.method_config import method_config

        checked = method_config(spec, cfg.method)
    else:
        from livepose.core.method_keys import check_method_keys

        check_method_keys(cfg.method)
        checked = cfg.method
    if spec.recipe is not None:
        from livepose.core.training.recipe import TrainRecipe, run_recipe

        recipe = spec.recipe()
        if not isinstance(recipe, TrainRecipe):
            from livepose.core.errors import PluginError

            raise PluginError(f"method {spec.name}: recipe() returned {type(recipe).__name__}, "
                              "which does not subclass livepose.core.training.TrainRecipe")
        return run_recipe(recipe, cfg, checked, spec.name)
    return spec.train(cfg)


def main(argv: list[str]) -> int:
    argv = list(argv)
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    if not any(a.startswith(("--cfg", "-c", "--info", "-sc", "--shell-completion")) for a in argv):
        check_trainable(_method_from_argv(argv))
    from livepose.core.config import hydra_app

    outcome: dict[str, Any] = {}

    def task(cfg) -> None:
        try:
            spec = check_trainable(str(cfg.method.name))
            outcome["result"] = train_method(spec, cfg)
        except LiveposeError as exc:  # hydra would swallow it; re-raised below
            outcome["error"] = exc

    hydra_app("train", task, argv, prog="livepose train")
    if "error" in outcome:
        raise outcome["error"]
    result = outcome.get("result")
    if result is not None:
        try:
            print(json.dumps(result, indent=2, default=str))
        except TypeError:  # pragma: no cover - a method returned something odd
            print(result)
    sys.stdout.flush()
    return 0
