"""The ``livepose`` console script: one subcommand per job, hydra overrides after it.

Each subcommand lives in :mod:`livepose.core.commands` as a module with
``main(argv: list[str]) -> int``; they are imported lazily so ``livepose plugins``
does not pay for torch.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Optional, Sequence

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("livepose.core.commands.run", "online reconstruction + evaluation (hydra overrides, -m sweeps)"),
    "demo": ("livepose.core.commands.demo", "three strategies on the built-in synthetic scene, one table"),
    "plugins": ("livepose.core.commands.plugins", "list plugins and the methods, datasets, streams, strategies they add"),
    "report": ("livepose.core.commands.report", "Table-1 style table and F-score plot from run directories"),
    "eval-mesh": ("livepose.core.commands.eval_mesh", "metrics of one predicted mesh against one ground-truth mesh"),
    "posestream": ("livepose.core.commands.posestream", "simulate a SLAM pose stream, or summarise a stream file"),
    "split": ("livepose.core.commands.split", "the scenes of a split file as one sweep value (-m dataset.scene=...)"),
    "bench": ("livepose.core.commands.bench", "benchmarks: tsdf, render, eval"),
    "train": ("livepose.core.commands.train", "train a learned method (method=deepvideomvs | atlas | neuralrecon)"),
}


def usage() -> str:
    lines = ["usage: livepose <command> [hydra overrides | options]", "", "commands:"]
    for name, (_, text) in COMMANDS.items():
        lines.append(f"  {name:<11} {text}")
    lines.append("")
    lines.append("e.g.  livepose run -m strategy=no_updates,reintegrate,deintegrate")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    if args[0] in ("--version", "-V"):
        from livepose import __version__

        print(f"livepose {__version__}")
        return 0
    if args[0] in ("-sc", "--shell-completion"):
        return _shell_completion(args)
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"livepose: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    from livepose.core.errors import LiveposeError

    try:
        rc = module.main(rest)
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_stdout()
        return 0
    except LiveposeError as exc:
        print(f"livepose {name}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a file or folder the command could not read or write
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"livepose {name}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"livepose {name}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


#: subcommands whose arguments are Hydra overrides (Hydra's shell completion answers for them)
HYDRA_COMMANDS = ("run", "train")


def _shell_completion(args: list[str]) -> int:
    """``livepose -sc query=bash``: what Hydra's completion script asks (the script calls the program,
    ``livepose``, with the line typed so far in COMP_LINE); answered by the subcommand's Hydra app.

    ``livepose run -sc install=bash`` prints the script (``eval "$(livepose run -sc install=bash)"``).
    """
    import os

    if len(args) > 1 and not args[1].startswith("query="):  # install=bash / uninstall=bash: the script, for the program
        return _run_completion("run", args[:2])
    line = os.environ.get("COMP_LINE", "")
    words = line.split()
    typing_command = len(words) < 2 or (len(words) == 2 and not line.endswith(" "))
    if typing_command:  # the subcommand itself
        prefix = words[1] if len(words) == 2 else ""
        print(" ".join(c for c in COMMANDS if c.startswith(prefix)))
        return 0
    if words[1] not in HYDRA_COMMANDS:  # argparse subcommands: no completion of their options
        return 0
    # drop the subcommand, so that Hydra sees "livepose <overrides so far>" as for any Hydra app
    head = line.index(words[1], len(words[0]))
    os.environ["COMP_LINE"] = words[0] + line[head + len(words[1]):]
    return _run_completion(words[1], args[:2])


def _run_completion(command: str, args: list[str]) -> int:
    """Hydra's ``-sc`` answered by ``command``'s Hydra app (its exit is Hydra's)."""
    module = importlib.import_module(COMMANDS[command][0])
    try:
        module.main(args)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def _quiet_stdout() -> None:
    """The reader of stdout went away (``livepose plugins | head``): send the rest nowhere, quietly.

    Without this, Python's final flush at exit would print another BrokenPipeError.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout is not a real file (a test's capture)
        pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
