"""Seed sweeps: run `python relay.py TASK` once per seed and tabulate the results.

    python experiments/seeds.py TASK --seeds 0-9 [--out DIR] [--workers N] [--table PREFIX] [-- relay.py args]
    python experiments/seeds.py TASK --seeds 0-99 --ray [ADDRESS] [--out DIR] [-- relay.py args]
    python experiments/seeds.py TASK --table-only [--seeds 0-9] [--out DIR] [--table PREFIX]

Each seed is one job that runs exactly the command a user would type,

    python relay.py TASK --seed N --out DIR/seedN [relay.py args]

with its output in DIR/seedN.log, so every seed's numbers are those of that single run:
nothing here changes the algorithm, it only starts runs and reads their summary.json.
Seeds whose DIR/seedN/summary.json exists are skipped; seeds with a graph.json but no
summary.json (interrupted) continue with relay.py's --resume. After the jobs, DIR/seeds.csv,
DIR/seeds.md and DIR/seeds.png hold one row (bar) per seed.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import importlib.util
import json
import os
import re
import shlex
import signal
import statistics
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # `import relay` from any working directory

# relay.py arguments the sweep sets itself, or that make a run write no DIR/seedN/summary.json
OWN_ARGS = ("--seed", "--out", "--resume", "--evaluate")
COLUMNS = ["seed", "nodes", "samples", "success", "mean_return", "wall_s", "wall_from"]


USAGE = """
  python experiments/seeds.py TASK --seeds 0-9 [--out DIR] [--workers N] [--table PREFIX] [-- relay.py args]
  python experiments/seeds.py TASK --seeds 0-99 --ray [ADDRESS] [--out DIR] [-- relay.py args]
  python experiments/seeds.py TASK --table-only [--seeds 0-9] [--out DIR] [--table PREFIX]"""
DESCRIPTION = """\
Run `python relay.py TASK --seed N --out DIR/seedN [relay.py args]` for every seed N and
tabulate the results. Each seed runs exactly that command, its output appended to
DIR/seedN.log, so its numbers are those of the single run: the algorithm is not changed."""
EPILOG = """\
resume:
  A seed with DIR/seedN/summary.json is finished and skipped. A seed with a graph.json but
  no summary.json was interrupted: it continues with relay.py --resume from its last
  finished node. After Ctrl-C (the running seeds are stopped), run the same command again.
  A seed that fails is reported with its log's last line; the others go on (exit code 1).

ray:
  --ray starts a local Ray instance with --workers CPUs; --ray ADDRESS joins a cluster
  started with Ray's own tools (`ray start --head` on one machine, `ray start
  --address=HEAD:6379` on the others); run this command on a machine of the cluster. Every
  seed is a Ray task (1 CPU) running the same command there, so DIR must be on a
  filesystem all nodes share, and the repository and its Python at the same paths on
  every node. Ray is optional: pip install -e ".[cluster]".

tables:
  DIR/seeds.csv (one row per seed), DIR/seeds.md (the same as a markdown table, and a
  summary line: seeds that reach the task's success_target, mean and worst success,
  median samples and wall seconds), DIR/seeds.png (success per seed, the target as a
  line). --table PREFIX also writes PREFIX.csv, PREFIX.md and PREFIX.png.

example:
  python experiments/seeds.py cartpole --seeds 0-9 --workers 2 -- --max-nodes 3"""


class SweepError(Exception):
    """Bad input or setup: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line on stderr and exit code 2, not argparse's usage block
        self.exit(2, f"seeds.py: error: {message}\n")


def parse_seeds(text: str) -> list[int]:
    """'0-9', '3,5,7', '0-4,1001' -> sorted distinct seeds; SweepError otherwise."""
    seeds = set()
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not m:
            raise SweepError(f"--seeds: expected seeds like 0-9, 3,5,7 or 0-4,1001, got {text!r}")
        lo, hi = int(m[1]), int(m[2] if m[2] is not None else m[1])
        if hi < lo:
            raise SweepError(f"--seeds: the range {lo}-{hi} is empty (write it as {hi}-{lo})")
        seeds.update(range(lo, hi + 1))
    return sorted(seeds)


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """The sweep's own arguments, and the relay.py arguments after `--`."""
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    p = _Parser(prog="seeds.py", usage=USAGE, description=DESCRIPTION, epilog=EPILOG,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("task", help="what `python relay.py TASK` accepts: a built-in task name, or FILE.py[:NAME]")
    p.add_argument("--seeds", help="seeds to run: 0-9, 3,5,7, 1001-1005, or mixes such as 0-4,1001 "
                   "(with --table-only: default every DIR/seedN found)")
    p.add_argument("--out", type=Path, help="sweep folder DIR (default runs/TASKNAME-seeds)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="seeds at once on this machine (default: the number of CPUs, here %(default)s); "
                   "with --ray: the CPUs of the local Ray instance (ignored with an ADDRESS)")
    p.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="run the seeds as Ray tasks: a local instance, or the cluster at ADDRESS (HOST:PORT)")
    p.add_argument("--table", metavar="PREFIX", type=Path, help="also write PREFIX.csv, PREFIX.md, PREFIX.png")
    p.add_argument("--table-only", action="store_true", help="train nothing: rebuild the tables from DIR")
    args = p.parse_args(argv)
    if args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    if args.seeds is None and not args.table_only:
        p.error("--seeds is required (e.g. --seeds 0-9)")
    for a in extra:
        name = a.split("=")[0]
        if len(name) > 2 and any(own.startswith(name) for own in OWN_ARGS):
            p.error(f"{a} after -- : the sweep sets --seed, --out and --resume itself, and an --evaluate run "
                    "writes no DIR/seedN/summary.json")
    return args, extra


def absolute_task(spec: str, tasks) -> str:
    """A task file's path made absolute: the jobs run in the repository root, not here."""
    file, sep, name = spec.partition(":")
    if spec in tasks or not file.endswith(".py"):
        return spec
    return str(Path(file).resolve()) + sep + name


def seed_state(out: Path, seed: int) -> str:
    """'finished', 'interrupted' (a graph, no result: continue with --resume) or 'fresh'."""
    folder = out / f"seed{seed}"
    if read_summary(out, seed) is not None:  # relay.py writes it last: a readable one means the run ended
        return "finished"
    return "interrupted" if (folder / "graph.json").exists() else "fresh"


def command(task: str, seed: int, out: Path, extra: list[str], resume: bool) -> list[str]:
    """The single-run command line of one seed."""
    return ([sys.executable, str(REPO / "relay.py"), task, "--seed", str(seed), "--out", str(out / f"seed{seed}")]
            + (["--resume"] if resume else []) + list(extra))


def run_command(cmd: list[str], log: str, cwd: str, on_start=None) -> int:
    """Run cmd with its output appended to log; its exit code. Also the body of a Ray task,
    where a cancel arrives as KeyboardInterrupt: the child is stopped before leaving."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"$ {shlex.join(cmd)}\n")  # the log is appended to: each attempt says what it ran
        f.flush()
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=cwd, env=env)
        if on_start is not None:
            on_start(proc)
        try:
            while (rc := _wait(proc, 1.0)) is None:
                pass  # short waits: Ray's cancel raises KeyboardInterrupt only between Python steps
        except BaseException:
            stop([proc])
            f.write("\n[relay.py stopped by seeds.py]\n")
            raise
        if rc < 0:  # a kill leaves no line of relay.py's own: say what ended it (the failure report shows it)
            f.write(f"\n[relay.py ended by signal {signal.Signals(-rc).name}]\n")
        return rc


def _wait(proc, seconds: float) -> int | None:
    try:
        return proc.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        return None


def stop(procs) -> None:
    """Terminate the processes and wait for them (kill any that ignore it)."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_local(jobs: list[tuple], workers: int):
    """Yield (job, exit code) as the jobs finish, `workers` subprocesses at once. Closing the
    generator early (Ctrl-C) stops the running children and starts no more."""
    lock, running, stopped = threading.Lock(), set(), threading.Event()

    def started(proc):  # under the lock, so a stop either sees this child or this child sees the stop
        with lock:
            running.add(proc)
            if stopped.is_set():
                proc.terminate()

    def job(j):
        if stopped.is_set():
            return None
        try:
            return run_command(j[1], j[2], str(REPO), started)
        finally:
            with lock:
                running.difference_update(p for p in list(running) if p.poll() is not None)

    pool = ThreadPoolExecutor(max_workers=workers)
    futures = {pool.submit(job, j): j for j in jobs}
    try:
        for f in as_completed(futures):
            yield futures[f], f.result()
    finally:
        with lock:
            stopped.set()
            children = list(running)
        stop(children)
        pool.shutdown(wait=True, cancel_futures=True)


def run_ray(jobs: list[tuple], address: str, workers: int):
    """Yield (job, exit code) as the jobs finish, each job a Ray task running the same
    command. Closing the generator early cancels the tasks, which stop their children."""
    try:
        import ray
    except ImportError:
        raise SweepError('--ray needs ray: pip install -e ".[cluster]"') from None
    import logging
    try:
        if address:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
        else:  # num_cpus: as many seeds at once as --workers, not one per core Ray detects
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    except Exception as e:
        raise SweepError(f"--ray {address}: ray.init failed: {type(e).__name__}: {str(e).strip().splitlines()[-1]}")
    pending = []
    try:
        task = ray.remote(num_cpus=1)(run_command)
        refs = {task.remote(j[1], j[2], str(REPO)): j for j in jobs}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)  # short waits: Ctrl-C is seen at once
            if not done:
                continue
            try:
                rc = ray.get(done[0])
            except Exception as e:  # e.g. a worker node without the repository at this path
                rc = f"Ray task error: {str(e).strip().splitlines()[-1]}"
            yield refs[done[0]], rc
    finally:
        for r in pending:
            ray.cancel(r)
        if pending:
            ray.wait(pending, num_returns=len(pending), timeout=60)
        ray.shutdown()


def last_line(log: Path) -> str:
    lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()] if log.exists() else []
    return lines[-1].strip() if lines else "(empty log)"


def read_summary(out: Path, seed: int) -> dict | None:
    f = out / f"seed{seed}" / "summary.json"
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError):
        return None


def wall(s: dict) -> tuple[float, str]:
    """A run's seconds, and where they come from: a resumed run records no wall time, only its nodes' training."""
    if s.get("wall_seconds") is not None:
        return float(s["wall_seconds"]), "wall_seconds"
    return float(s["node_seconds"]), "node_seconds"


def progress(seed: int, s: dict, done: int, total: int) -> str:
    nodes = f"{s['nodes']} node" + ("" if s["nodes"] == 1 else "s")
    return (f"seed {seed} finished: {nodes}, {s['samples']:,d} samples, success {100 * s['success_rate']:.0f}%, "
            f"{wall(s)[0]:.0f} s ({done} of {total} done)")


def sweep(task: str, seeds: list[int], out: Path, extra: list[str], workers: int, ray_address: str | None) -> list:
    """Run the unfinished seeds; the seeds that failed, as (seed, why)."""
    states = {s: seed_state(out, s) for s in seeds}
    skipped = [s for s in seeds if states[s] == "finished"]
    jobs = [(s, command(task, s, out, extra, states[s] == "interrupted"), str(out / f"seed{s}.log"))
            for s in seeds if states[s] != "finished"]
    resumed = [s for s in seeds if states[s] == "interrupted"]
    where = (f"{workers} at once" if ray_address is None else
             f"as Ray tasks on {'a local instance' if not ray_address else ray_address}")
    print(f"{len(seeds)} seed(s) in {out}: {len(skipped)} finished earlier (skipped), {len(resumed)} to resume, "
          f"{len(jobs) - len(resumed)} to run; {where}", flush=True)
    if skipped:
        print(f"skipped (summary.json exists): {_seed_list(skipped)}", flush=True)
    if not jobs:
        return []
    out.mkdir(parents=True, exist_ok=True)
    runner = run_local(jobs, min(workers, len(jobs))) if ray_address is None else run_ray(jobs, ray_address, workers)
    failed, done = [], len(skipped)
    with contextlib.closing(runner) as results:
        for (seed, _, log), rc in results:
            done += 1
            s = read_summary(out, seed) if rc == 0 else None
            if s is not None:
                print(progress(seed, s, done, len(seeds)), flush=True)
                continue
            why = (f"exit {rc}" if isinstance(rc, int) else rc) + (", no summary.json" if rc == 0 else "")
            failed.append((seed, why))
            print(f"seed {seed} FAILED ({why}): {last_line(Path(log))} [log: {log}] ({done} of {len(seeds)} done)",
                  flush=True)
    return failed


def _seed_list(seeds: list[int]) -> str:
    return ", ".join(map(str, seeds))


def found_seeds(out: Path) -> list[int]:
    """The seeds with a run folder in out (for --table-only without --seeds)."""
    return sorted(int(m[1]) for d in out.glob("seed*") if d.is_dir() and (m := re.fullmatch(r"seed(\d+)", d.name)))


def rows_of(out: Path, seeds: list[int]) -> list[dict]:
    rows = []
    for seed in seeds:
        s = read_summary(out, seed)
        if s is not None:
            w, source = wall(s)
            rows.append({"seed": seed, "nodes": s["nodes"], "samples": s["samples"], "success": s["success_rate"], "mean_return": s["mean_return"],
                         "wall_s": w, "wall_from": source})
    return rows


def markdown(rows: list[dict], seeds: list[int], task_name: str, target: float) -> str:
    """The per-seed table and one summary line."""
    lines = ["| seed | nodes | samples | success | mean return | wall s | wall from |",
             "|---:|---:|---:|---:|---:|---:|:---|"]
    for r in rows:
        lines.append(f"| {r['seed']} | {r['nodes']} | {r['samples']:,d} | "
                     f"{100 * r['success']:.0f}% | {r['mean_return']:.1f} | {r['wall_s']:.0f} | {r['wall_from']} |")
    succ = [r["success"] for r in rows]
    reach = sum(v >= target for v in succ)
    missing = sorted(set(seeds) - {r["seed"] for r in rows})
    line = (f"task {task_name}: {len(rows)} seed(s) run, {reach} of {len(rows)} reach the success target "
            f"{100 * target:.0f}%; success mean {100 * statistics.mean(succ):.1f}%, worst {100 * min(succ):.0f}%; "
            f"median {statistics.median(r['samples'] for r in rows):,.0f} samples, median wall "
            f"{statistics.median(r['wall_s'] for r in rows):.0f} s")
    if any(r["wall_from"] == "node_seconds" for r in rows):
        line += " (resumed seeds: their nodes' training seconds only)"
    if missing:
        line += f"; no result for seed(s) {_seed_list(missing)}"
    return "\n".join(lines) + "\n\n" + line + "\n"


def plot(rows: list[dict], task_name: str, target: float, path: Path) -> bool:
    """Bar chart of success per seed with the success target; False without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(max(4.0, 0.35 * len(rows) + 2), 3))
    x = range(len(rows))
    ax.bar(x, [100 * r["success"] for r in rows], color=["tab:blue" if r["success"] >= target else "tab:orange"
                                                          for r in rows])
    ax.axhline(100 * target, color="k", ls="--", lw=1, label=f"success target {100 * target:.0f}%")
    ax.set_xticks(list(x), [str(r["seed"]) for r in rows], fontsize=8 if len(rows) <= 30 else 5)
    ax.set(xlabel="seed", ylabel="success from rho (%)", ylim=(0, 105), title=f"{task_name}: success per seed")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def write_tables(out: Path, seeds: list[int], task_name: str, target: float, prefixes: list[Path]) -> str | None:
    """PREFIX.csv, PREFIX.md, PREFIX.png for every prefix; the markdown (None: no seed finished)."""
    rows = rows_of(out, seeds)
    if not rows:
        return None
    md = markdown(rows, seeds, task_name, target)
    for prefix in prefixes:
        prefix.parent.mkdir(parents=True, exist_ok=True)
        with open(prefix.with_name(prefix.name + ".csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)
        prefix.with_name(prefix.name + ".md").write_text(md)
        if not plot(rows, task_name, target, prefix.with_name(prefix.name + ".png")):
            print(f'{prefix}.png skipped: matplotlib is missing (pip install -e ".[plot]")')
    return md


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    signal.signal(signal.SIGTERM, _interrupt)  # a kill (timeout, a batch system) stops the children as Ctrl-C does
    args, extra = parse_args(argv)
    again = "python " + shlex.join([sys.argv[0], *argv])
    try:
        seeds = parse_seeds(args.seeds) if args.seeds is not None else None
        if args.ray is not None and importlib.util.find_spec("ray") is None:
            raise SweepError('--ray needs ray: pip install -e ".[cluster]"')
        import relay  # after the argument checks: it imports torch, which takes seconds
        spec = absolute_task(args.task, relay.TASKS)
        try:
            task = relay.get_task(spec)
        except relay.RelayError as e:
            raise SweepError(str(e)) from None
        out = (args.out or Path("runs") / f"{task.name}-seeds").resolve()
        prefixes = [out / "seeds"] + ([args.table.resolve()] if args.table else [])
        failed = []
        if args.table_only:
            if not out.is_dir():
                raise SweepError(f"sweep folder {out} does not exist")
            seeds = seeds if seeds is not None else found_seeds(out)
        else:
            failed = sweep(spec, seeds, out, extra, args.workers, args.ray)
        md = write_tables(out, seeds, task.name, task.schedule.success_target, prefixes)
        if md is None and (args.table_only or not failed):
            raise SweepError(f"no finished seed in {out} (no seedN/summary.json) to tabulate")
        if md is not None:
            print("\n" + md, end="")
            print("tables: " + ", ".join(f"{p}.{{csv,md,png}}" for p in prefixes))
        if failed:
            print(f"{len(failed)} seed(s) failed: {_seed_list([s for s, _ in failed])} (logs in {out}); "
                  f"run the same command to retry them (finished seeds are skipped)", file=sys.stderr)
            return 1
        return 0
    except SweepError as e:
        print(f"seeds.py: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"seeds.py: interrupted; the finished seeds are kept; to continue, run the same command: {again}",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
