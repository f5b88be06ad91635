"""``livepose train method=<name> [hydra overrides]``: train a learned method.

Composes the ``train`` config (``livepose/configs/train.yaml`` + ``method/<name>.yaml``),
looks the method up in the registry and calls its ``MethodSpec.train(cfg)``; the
method uses the shared harness (:mod:`livepose.core.training`).
"""

from __future__ import annotations

import json
import sys
from typing import Any, Optional

from livepose.core.errors import ConfigError, LiveposeError


def trainable_methods() -> list[str]:
    from livepose.core.plugins import registry

    return sorted(name for name, reg in registry("method").items() if reg.spec.train is not None)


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
    if spec.train is None:
        raise ConfigError(f"method {name!r} cannot be trained (its plugin gives no train function); trainable methods: {trainable}")
    return spec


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
            from livepose.core.method_keys import check_method_keys

            check_method_keys(cfg.method)  # a misspelt +method.<key> names itself
            outcome["result"] = spec.train(cfg)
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
