"""Benchmark: a seed sweep one seed after another against the same seeds in parallel.

    python benchmark/sweep_speed.py [TASK] [--seeds 0-9] [--workers 2] [--out DIR] [-- relay.py args]

Runs `python experiments/seeds.py TASK --seeds S --workers 1` (every seed is the single run
`python relay.py TASK --seed N`, one after another), then the same sweep with --workers W in
a second folder, and times both in this one measurement. Prints the wall times, their ratio,
and per seed whether the two runs agree on nodes, samples, success and mean return (they
must: a seed's run does not depend on what runs beside it). Writes
benchmark/results/sweep_speed.{csv,json}. Both sweeps start fresh: DIR is emptied first.
Nothing else should run on the machine meanwhile.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SAME = ["nodes", "samples", "success", "mean_return"]


def sweep(task: str, seeds: str, workers: int, out: Path, extra: list[str]) -> float:
    """Wall seconds of one fresh sweep into out."""
    cmd = [sys.executable, str(ROOT / "experiments" / "seeds.py"), task, "--seeds", seeds,
           "--workers", str(workers), "--out", str(out)] + (["--"] + extra if extra else [])
    print("$", " ".join(cmd), flush=True)
    t = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    return time.perf_counter() - t


def rows(out: Path) -> dict[int, dict]:
    with open(out / "seeds.csv") as f:
        return {int(r["seed"]): r for r in csv.DictReader(f)}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(prog="sweep_speed.py", description=__doc__.split("\n\n")[0])
    p.add_argument("task", nargs="?", default="cartpole")
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "sweep_speed")
    args = p.parse_args(argv)
    if args.workers < 2:
        p.error(f"--workers must be >= 2 to compare with one seed at a time, got {args.workers}")
    shutil.rmtree(args.out, ignore_errors=True)
    walls = {1: sweep(args.task, args.seeds, 1, args.out / "serial", extra)}
    walls[args.workers] = sweep(args.task, args.seeds, args.workers, args.out / "parallel", extra)
    serial, parallel = rows(args.out / "serial"), rows(args.out / "parallel")
    table = []
    for s in sorted(serial):
        same = all(serial[s][c] == parallel.get(s, {}).get(c) for c in SAME)
        table.append({"seed": s, **{c: serial[s][c] for c in SAME}, "wall_s_serial": serial[s]["wall_s"],
                      "wall_s_parallel": parallel[s]["wall_s"] if s in parallel else "", "identical": same})
    print(f"\n{'seed':>6} {'nodes':>5} {'samples':>9} {'success':>8} {'wall 1':>8} {'wall W':>8}  identical")
    for r in table:
        print(f"{r['seed']:>6} {r['nodes']:>5} {int(r['samples']):>9,} {float(r['success']):>8.2f} "
              f"{float(r['wall_s_serial']):>8.0f} {float(r['wall_s_parallel'] or 'nan'):>8.0f}  {r['identical']}")
    ratio = walls[1] / walls[args.workers]
    print(f"\n{args.task} seeds {args.seeds}: one at a time {walls[1]:.0f} s, {args.workers} workers "
          f"{walls[args.workers]:.0f} s, speed-up {ratio:.2f}x; identical per-seed numbers: "
          f"{sum(r['identical'] for r in table)}/{len(table)}")
    res = ROOT / "benchmark" / "results"
    res.mkdir(exist_ok=True)
    with open(res / "sweep_speed.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    (res / "sweep_speed.json").write_text(json.dumps(
        {"task": args.task, "seeds": args.seeds, "workers": args.workers, "relay_args": extra,
         "wall_s_serial": walls[1], "wall_s_parallel": walls[args.workers], "speedup": ratio,
         "cpus": os.cpu_count(), "identical": all(r["identical"] for r in table), "per_seed": table}, indent=1))
    return 0 if all(r["identical"] for r in table) else 1


if __name__ == "__main__":
    sys.exit(main())
