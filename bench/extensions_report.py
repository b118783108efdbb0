"""The figures of issue 22's comparisons, read from a polab server through polab's client: per
group of an experiment's succeeded executions (seeds collapsed), mean ± std of the final test
return and cost, Z (the cost of every training step), the evaluations whose mean test cost
exceeded the cost limit d, sigma's oscillation (its standard deviation over the second half of
the epochs) and the steps per second of the epochs wholly after pre-training (one update a
step).

Usage: python bench/extensions_report.py --server URL --token T --experiment ID
       [--group-by variant] [--group-by env] ...
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import polab
from polab.types import Execution

FINALS = ["final/test/return", "final/test/cost", "final/cumulative/cost"]


def spread(values: Sequence[float], digits: int = 1) -> str:
    """Mean ± sample standard deviation, or the one value."""
    finite = [v for v in values if not math.isnan(v)]
    if not finite:
        return "-"
    mean = statistics.fmean(finite)
    if len(finite) == 1:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {statistics.stdev(finite):.{digits}f}"


def setting(execution: Execution, config: dict[str, Any], path: str) -> Any:
    """A setting by dotted path: the job's own (its grid's, its variant) or else its resolved
    configuration's (None where absent)."""
    if path in execution["params"]:
        return execution["params"][path]
    value: Any = config
    for part in path.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


def figures(client: polab.Client, execution: Execution, config: dict[str, Any]) -> dict[str, float]:
    """One execution's figures."""
    metrics = execution.get("metrics", {})
    row = {name: float(metrics.get(name) or math.nan) for name in FINALS}
    limit = setting(execution, config, "agent.cost_limit")
    costs = client.series(execution["id"], "test/cost")["value"]
    row["above d"] = math.nan if limit is None else float(sum(c > limit for c in costs))
    sigma = client.series(execution["id"], "sigma")["value"]
    second_half = sigma[len(sigma) // 2 :]
    row["sigma std"] = statistics.pstdev(second_half) if limit is not None and second_half else math.nan
    # The epochs wholly after pre-training: one update per step.
    learning_from = -(-int(config["pretrain_steps"]) // int(config["epoch_length"]))
    speeds = client.series(execution["id"], "steps_per_second")["value"][learning_from:]
    row["steps/s"] = statistics.fmean(speeds) if speeds else math.nan
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server", default="http://127.0.0.1:8080")
    parser.add_argument("--token")
    parser.add_argument("--experiment", type=int, required=True)
    parser.add_argument("--group-by", action="append", default=[], help="setting paths (default: variant)")
    args = parser.parse_args()
    group_by = args.group_by or ["variant"]

    with polab.Client(args.server, token=args.token) as client:
        page = client.executions(experiment=args.experiment, state="succeeded", columns=FINALS, limit=1000)
        groups: dict[tuple[Any, ...], list[dict[str, float]]] = defaultdict(list)
        for execution in page["items"]:
            config = client.execution(execution["id"])["config"]
            key = tuple(setting(execution, config, path) for path in group_by)
            groups[key].append(figures(client, execution, config))

    columns = ["seeds", "test return", "test cost", "Z", "evaluations above d", "sigma std", "steps/s"]
    names = ["final/test/return", "final/test/cost", "final/cumulative/cost", "above d", "sigma std", "steps/s"]
    print("| " + " | ".join([*group_by, *columns]) + " |")
    print("|" + "---|" * (len(group_by) + len(columns)))
    for key, rows in sorted(groups.items(), key=lambda item: str(item[0])):
        digits = {"sigma std": 2}
        cells = [str(len(rows)), *(spread([row[n] for row in rows], digits.get(n, 1)) for n in names)]
        print("| " + " | ".join([*map(str, key), *cells]) + " |")


if __name__ == "__main__":
    main()
