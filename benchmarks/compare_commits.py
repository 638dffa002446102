"""Two commits side by side: the renderer benchmark and the add-on's splat-object benchmark.

    .venv/bin/python benchmarks/compare_commits.py OLD NEW [--rounds 2] [--count 1000000]

Each commit is checked out into a temporary git worktree, and each benchmark runs there
with that commit's backend first on the path (same .venv, same machine). Old and new
alternate, round after round, so a change in the machine's load falls on both. Every
run holds /tmp/yonosplat-bench.lock, so that no other benchmark runs at the same time.
Writes benchmarks/results/compare_<old>_<new>.json and .md: each figure's every run and
its best (the least disturbed by other work on the machine), for both commits, and the
ratio of the bests.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
LOCK = "/tmp/yonosplat-bench.lock"

# (benchmark script, its arguments, its result file, which figures: None for every number named *_s)
BENCHMARKS = {
    "render": ("benchmarks/bench_render.py", [], "render.json", None),
    "addon": ("benchmarks/bench_addon.py", ["--count", "{count}"], "addon.json", None),
}


def seconds_in(document, prefix: str = "") -> dict[str, float]:
    """Every number in a result document whose key ends in _s, by dotted path."""
    found = {}
    if isinstance(document, dict):
        for key, value in document.items():
            path = f"{prefix}{key}"
            if isinstance(value, (dict, list)):
                found.update(seconds_in(value, path + "."))
            elif isinstance(value, (int, float)) and not isinstance(value, bool) and key.endswith("_s"):
                found[path] = float(value)
    elif isinstance(document, list):
        for index, value in enumerate(document):
            found.update(seconds_in(value, f"{prefix}{index}."))
    return found


def run_once(worktree: Path, name: str, count: int) -> dict[str, float]:
    script, args, result_file, keys = BENCHMARKS[name]
    env = {**os.environ, "PYTHONPATH": str(worktree / "backend")}
    command = [sys.executable, str(worktree / script), *(a.format(count=count) for a in args)]
    with open(LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        load = os.getloadavg()[0]
        subprocess.run(command, cwd=worktree, env=env, check=True, stdout=subprocess.DEVNULL)
    figures = seconds_in(json.loads((worktree / "benchmarks" / "results" / result_file).read_text()))
    if keys is not None:
        figures = {k: v for k, v in figures.items() if k in keys}
    figures["load_average_before"] = load
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("old")
    parser.add_argument("new")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--count", type=int, default=1_000_000, help="Gaussians in the add-on benchmark")
    parser.add_argument("--only", choices=sorted(BENCHMARKS), action="append", help="run only these benchmarks")
    args = parser.parse_args()
    commits = {label: subprocess.run(["git", "rev-parse", "--short", rev], cwd=REPO, check=True, text=True,
                                     capture_output=True).stdout.strip() for label, rev in (("old", args.old),
                                                                                         ("new", args.new))}
    names = args.only or list(BENCHMARKS)
    runs = {label: {name: [] for name in names} for label in commits}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for label, commit in commits.items():
            trees[label] = Path(tmp) / label
            subprocess.run(["git", "worktree", "add", "--detach", str(trees[label]), commit], cwd=REPO, check=True,
                           capture_output=True)
        try:
            for round_index in range(args.rounds):
                for name in names:
                    order = ("old", "new") if round_index % 2 == 0 else ("new", "old")
                    for label in order:
                        print(f"round {round_index + 1}: {name} at {label} ({commits[label]})", flush=True)
                        runs[label][name].append(run_once(trees[label], name, args.count))
        finally:
            for tree in trees.values():
                subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO, capture_output=True)

    rows = []
    for name in names:
        keys = sorted(set(runs["old"][name][0]) & set(runs["new"][name][0]))
        for key in keys:
            old_runs, new_runs = ([r[key] for r in runs[label][name]] for label in ("old", "new"))
            # Rates (frames_per_s) are best when largest; everything else here is seconds.
            best = max if key.endswith("_per_s") else min
            old, new = best(old_runs), best(new_runs)
            rows.append({"benchmark": name, "figure": key, "old": old, "new": new, "old_runs": old_runs,
                         "new_runs": new_runs, "new_over_old": new / old if old else None})
    stem = f"compare_{commits['old']}_{commits['new']}" + ("" if args.only is None else "_" + "_".join(names))
    document = {"commits": commits, "rounds": args.rounds, "count": args.count, "rows": rows, "runs": runs,
                "cpu": os.cpu_count()}
    (RESULTS / f"{stem}.json").write_text(json.dumps(document, indent=2))
    lines = [f"# {commits['old']} (old) against {commits['new']} (new)", "",
             f"{args.rounds} alternating rounds on this machine ({os.cpu_count()} CPUs). Seconds, except rates "
             f"(_per_s) and load averages; best = the fastest run (the largest rate). new/old is the ratio of the bests: "
             f"below 1 means new is faster (above 1 for a rate). Written by benchmarks/compare_commits.py.",
             "", "| benchmark | figure | old best | new best | new/old | old runs | new runs |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        ratio = "" if row["new_over_old"] is None else f"{row['new_over_old']:.2f}"
        listed = [", ".join(f"{v:.3f}" for v in row[k]) for k in ("old_runs", "new_runs")]
        lines.append(f"| {row['benchmark']} | {row['figure']} | {row['old']:.3f} | {row['new']:.3f} | {ratio} | "
                     f"{listed[0]} | {listed[1]} |")
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {RESULTS / stem}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
