"""Fixed-seed runs of the recipe, compared metric by metric: a refactor keeps results.

    python benchmarks/same_curves.py run --tree /tmp/before --out /tmp/curves_before   # a worktree of the old commit
    python benchmarks/same_curves.py run --tree . --out /tmp/curves_after
    python benchmarks/same_curves.py compare /tmp/curves_before /tmp/curves_after --json results/same_curves.json

Each arm runs the recipe of ``--tree`` for a few batches with ``OMP_NUM_THREADS=1`` (so that every run is
reproducible) and keeps every logged scalar; ``compare`` lists, per arm both trees ran and metric, the
largest difference between the two trees' curves, and fails if a metric differs (timings excepted) or one
tree lacks it.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

#: arm -> recipe overrides: the main job's method (Eq. 5), the grids' arms (RND's normaliser), resettable,
#: and an episodic arm
ARMS = {
    "main_eq5": ["env=multiroom", "novelty=bigan", "num_envs=16"],
    "rnd": ["env=multiroom", "novelty=rnd", "intrinsic_norm=rnd"],
    "adventurer_reset": ["env=multiroom", "novelty=bigan", "intrinsic_norm=rnd", "resettable=true", "layout_seed=none"],
    "ppo_montezuma": ["env=montezuma", "novelty=none", "num_envs=4"],
    "episodic": ["env=multiroom", "novelty=bigan", "intrinsic_norm=rnd", "episodic=product", "layout_seed=none"],
}
#: metrics that measure the machine, not the run
TIMINGS = ("time/",)


def run(tree: Path, out: Path, frames: int, arms: list[str]) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(tree)}
    taken = [out / a for a in arms if (out / a).exists()]
    if taken:  # the recipe would append to the old run's logs: the curves would not be this tree's
        raise SystemExit(f"{', '.join(map(str, taken))} exist already: remove them or pick another --out")
    for arm, args in ((a, ARMS[a]) for a in arms):
        dest = out / arm
        cmd = [
            sys.executable,
            str(tree / "recipes" / "ppo_adventurer.py"),
            *args,
            f"total_frames={frames}",
            "eval_every=0",
            "progress=false",
            "seed=0",
            f"output_dir={dest}",
        ]
        subprocess.run(cmd, check=True, cwd=tree, env=env)


def curves(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    root = run_dir / "csv" / "scalars"
    out = {}
    for f in sorted(root.rglob("*.csv")):
        with f.open() as fh:
            out[str(f.relative_to(root).with_suffix(""))] = [(int(float(s)), float(v)) for s, v in csv.reader(fh)]
    return out


def compare(before: Path, after: Path) -> dict:
    report = {}
    for arm in (a for a in ARMS if (before / a).is_dir() and (after / a).is_dir()):
        a, b = curves(before / arm), curves(after / arm)
        rows = {}
        for metric in sorted(set(a) | set(b)):
            if metric.startswith(TIMINGS):
                continue
            if metric not in a or metric not in b:
                rows[metric] = {"only_in": "before" if metric in a else "after"}
                continue
            steps_equal = [s for s, _ in a[metric]] == [s for s, _ in b[metric]]
            diff = max((abs(x - y) for (_, x), (_, y) in zip(a[metric], b[metric])), default=0.0)
            rows[metric] = {"points": len(a[metric]), "same_steps": steps_equal, "max_abs_diff": diff}
        report[arm] = rows
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--tree", type=Path, default=Path("."))
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--frames", type=int, default=8192)
    r.add_argument("--arms", nargs="+", choices=list(ARMS), default=list(ARMS))
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    c.add_argument("--json", type=Path)
    c.add_argument(
        "--new",
        nargs="*",
        default=[],
        metavar="METRIC",
        help="metrics the after tree adds (a new log, e.g. train/frames_from_memory): listed, not failed",
    )
    args = p.parse_args(argv)
    if args.cmd == "run":
        run(args.tree.resolve(), args.out.resolve(), args.frames, args.arms)
        return 0
    report = compare(args.before, args.after)

    def differs(metric: str, row: dict) -> bool:
        if "only_in" in row:
            return not (row["only_in"] == "after" and metric in args.new)
        return not row["same_steps"] or row["max_abs_diff"] > 0

    bad = {arm: {m: r for m, r in rows.items() if differs(m, r)} for arm, rows in report.items()}
    for arm, rows in report.items():
        print(
            f"{arm}: {len(rows)} metrics, {len(bad[arm])} differ"
            + "".join(f"\n  {m}: {r}" for m, r in bad[arm].items())
        )
    if args.json:
        args.json.write_text(json.dumps({"metrics": report, "differ": bad, "new": args.new}, indent=1) + "\n")
    return 1 if any(bad.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
