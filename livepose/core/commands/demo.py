"""``livepose demo [overrides]``: three strategies on the built-in synthetic scene, one table.

Runs ``livepose run -m strategy=no_updates,reintegrate,deintegrate`` with the rgbd method
on the synthetic default (simulated SLAM stream) into ``outputs/demo/<time>/<strategy>``
and prints the comparison table. Extra hydra overrides are passed on to every run.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

DEMO_STRATEGIES = ("no_updates", "reintegrate", "deintegrate")


def main(argv: list[str]) -> int:
    from livepose.core.commands import run as run_command
    from livepose.core.evaluation import format_table

    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    sweep_dir = Path("outputs/demo") / time.strftime("%Y-%m-%d_%H-%M-%S")
    overrides = [
        "-m",
        "dataset=synthetic",
        "method=rgbd",
        "strategy=" + ",".join(DEMO_STRATEGIES),
        f"hydra.sweep.dir={sweep_dir}",
        "hydra.sweep.subdir=${strategy.name}",
        *argv,
    ]
    run_command.main(overrides)
    rows = []
    for name in DEMO_STRATEGIES:
        path = sweep_dir / name / "metrics.json"
        if path.is_file():
            rows.append(json.loads(path.read_text()))
    print(f"\nlivepose demo: rgbd on the synthetic scene, simulated SLAM stream ({sweep_dir})\n")
    print(format_table(rows))
    print("\nMetrics are means over the checkpoints: the time steps at which the scheduler issued a bundle")
    print("(new, update, or an update no_updates ignores), the same steps for every strategy.")
    return 0 if len(rows) == len(DEMO_STRATEGIES) else 1
