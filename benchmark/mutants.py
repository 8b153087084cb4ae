"""Mutation check: does the test suite catch a wrong algorithm?

Each mutant below is one named wrong version of a line of relay.py or of
experiments/baselines.py (the paper's claim it breaks, the line as it is, the line as the
mutant has it). For every mutant the script copies the project into a temporary folder,
applies the mutant there (the working tree is never touched), and runs pytest: first the
tests of the claim (`-k` of the mutant), then, with --full, the whole suite for a mutant
those left alive. It prints a table, mutant -> the first test that failed, or SURVIVED,
and writes benchmark/results/mutants.{csv,json}.

    python benchmark/mutants.py                 # every mutant, its claim's tests
    python benchmark/mutants.py --full          # and the whole suite for survivors
    python benchmark/mutants.py --only alg3_rbar_all,eq4_undiscounted
    python benchmark/mutants.py --list

A mutant whose line is not found (the code moved on) is reported as STALE, not as killed.
"""
from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
COPY = ["relay.py", "envs.py", "ppo.py", "test_relay.py", "README.md", "pyproject.toml", "experiments"]

# name, claim (paper), the line as it is, the mutant's line, the claim's tests (pytest -k)
MUTANTS = [
    ("alg3_rbar_all", "Alg. 3 line 6: R-bar is the mean return of the rollouts that did not fail",
     "R_bar = R[~ro.failed].mean() if not ro.failed.all() else R.mean()", "R_bar = R.mean()",
     "compute_threshold or alg3"),
    ("eq4_undiscounted", "Eq. 4: the bonus is discounted, alpha gamma^t_f g(s_tf)",
     "disc[i] += gamma ** t * bonus[i]", "disc[i] += bonus[i]", "bonus or discounted"),
    ("regression_no_bootstrap", "the extra value regression bootstraps a time-limit cut with V",
     "0.0 if f or h else gamma * float(value(node, o[-1:])[0])", "0.0", "regression_targets"),
    ("alg3_sigma", "Alg. 3 line 3: starts from N(mu_k, 1.5 Sigma_k)",
     "math.sqrt(1.5) * node.sigma, task.schedule.threshold_samples", "node.sigma, task.schedule.threshold_samples",
     "compute_threshold or alg3"),
    ("alg1_rho_is_mu_rho", "Alg. 1 line 12: rho_{k+1}'s mean is Eq. 3's answer",
     "train_node(task, graph, mu, task.sigma_node, k,", "train_node(task, graph, task.mu_rho, task.sigma_node, k,",
     "eq3_answer or alg1"),
    ("confusion_before_is_after", "Fig. 3c/d: 'before' is V before the extra regression",
     'node.agent.v = kept["v"]', "node.agent.v = v_net", "confusion"),
    ("cl_reversed", "CL trains rho_0, ..., rho_K in that order",
     "    for k, node in enumerate(auto):\n        stage = []", "    for k, node in enumerate(auto[::-1]):\n"
     "        stage = []", "cl_"),
    ("alg1_parent_root", "Alg. 1 line 17: node k+1's edge goes to node k",
     "train_node(task, graph, mu, task.sigma_node, k,", "train_node(task, graph, mu, task.sigma_node, 0,", "alg1"),
    ("threshold_tie_low", "ties in accuracy go to the highest (most conservative) threshold",
     "correct[valid].max()))[-1])", "correct[valid].max()))[0])", "threshold"),
    ("eq3_v_constraint_sign", "Eq. 3: V_k(s) >= V-bar_k", "(V(s) - v_bar) / scale)", "(v_bar - V(s)) / scale)",
     "eq3"),
    ("eq3_c_sign", "Eq. 3: C(s) >= 0", "[with_grad(lambda s: constraint(s, torch))]",
     "[with_grad(lambda s: -constraint(s, torch))]", "eq3"),
    ("handover_direction", "execution hands over to the parent where V_parent > V-bar_parent",
     "good = in_zone(task, graph[p], obs[idx])[0]", "good = ~in_zone(task, graph[p], obs[idx])[0]",
     "handover or hand_over"),
    ("start_lowest_v", "execution starts at the node of highest V",
     "ks[np.argmax(\n            np.stack([value(graph[k], obs) for k in ks]), axis=0)]",
     "ks[np.argmin(\n            np.stack([value(graph[k], obs) for k in ks]), axis=0)]", "highest_value"),
    ("kl_log_sign", "Alg. 2: D_KL of two Gaussians", "- 1.0 - np.log(r)))", "- 1.0 + np.log(r)))", "kl"),
    ("merge_eps_direction", "Alg. 2 line 16: merge when D_KL < epsilon", "near[1] < eps else None",
     "near[1] > eps else None", "merge"),
    ("merge_edge_from_rho", "Alg. 2: a merge edge starts from the rho of the node merged into",
     "mu if j is None else graph[j].mu, task.sigma_node if j is None else graph[j].sigma",
     "mu, task.sigma_node", "merge"),
    ("nr_min", "NR executes the policy of the highest V", "active = np.argmax(np.where(allowed[:, None], np.stack(",
     "active = np.argmin(np.where(allowed[:, None], np.stack(", "nr_"),
    ("one_samples_handed", "ONE trains with the samples of the whole relay graph",
     "train_one(task, sum(n.samples for n in auto_trained)", "train_one(task, sum(n.samples for n in auto[:1])",
     "every_sample"),
    ("one_neurons", "ONE has as many neurons as all relay policies", "round(h * len(graph) * fraction)",
     "round(h * fraction)", "hidden_neurons"),
    ("eq4_no_alpha", "Eq. 4: the bonus is alpha * V_parent", "np.where(handed, task.alpha * v, 0.0)",
     "np.where(handed, v, 0.0)", "bonus"),
    ("t0_not_failure", "T_0's extra condition ends the root's rollout as a failure",
     "failed | (ended & ends_fail), handed | (ended & (not ends_fail))", "failed, handed | ended",
     "t0 or T_0 or root_hook"),
    ("w_no_distance", "Appendix D: w balances V against ||mu_k - mu_rho||^2",
     "/ max(float(np.sum(difference(mu_k, mu_rho) ** 2)), 1e-8)", "/ 1.0", "appendix_d"),
    ("kl_no_wrap", "Alg. 2's KL compares angles wrapped",
     "d = task.difference(np.asarray(mu0, float), np.asarray(mu1, float))",
     "d = np.asarray(mu0, float) - np.asarray(mu1, float)", "kl or wrap"),
    ("failure_pays_bonus", "Eq. 4: a rollout ended by failure gets no relay bonus",
     "ended &= stepped & ~failed  # a failure pays no relay bonus", "ended &= stepped", "bonus"),
    ("eq3_worst_start", "Eq. 3's argmin is global: the best feasible of the multistart answers",
     "if best is None or key < best[0]:", "if best is None or key > best[0]:", "eq3"),
    ("trust_ignored", "our trust region: a state > TRUST_Z std from node k's data is outside its zone",
     "& (np.abs(obs_z(node, obs)).max(-1) <= TRUST_Z)", "", "trust"),
    ("handover_refit_off", "our hand-over regression refits V_parent at every check of the child",
     'refit_parent(task, graph, k, ro, parent_data, seed + info["update"])', "pass", "handover_regression"),
    ("keep_last_policy", "a node not done keeps its best-checked policy",
     'kept = last if node.done else best', "kept = last",
     "best_checked"),
    ("root_keeps_best", "the root keeps PPO's last update (PolicySearch); keep-best is for children",
     "snap=(snapshot(node), snapshot(p)) if p else None", "snap=(snapshot(node), snapshot(p or node))",
     "root_that_spends"),
    ("hand_out_truncates", "Alg. 1 hands out its best-checked graph with each V as it was at that check",
     "n, run.graph[:] = len(run.graph), best",
     "n, run.graph[:] = len(run.graph), run.graph[:len(best)]", "hands_out"),
    ("hand_out_last", "Alg. 1 hands out its best-checked graph, not always the last",
     "if best[-1].check > run.graph[-1].check:", "if False:", "hands_out"),
]


MUTATED = ["relay.py", "experiments/baselines.py"]  # the method, and the paper's baselines beside it


def apply(root: Path, old: str, new: str) -> bool:
    """Replace the first `old` in the first of MUTATED that has it; False if none has."""
    for name in MUTATED:
        path = root / name
        text = path.read_text()
        if old in text:
            path.write_text(text.replace(old, new, 1))
            return True
    return False


def first_failure(output: str) -> str | None:
    m = re.search(r"^FAILED (\S+)", output, re.M) or re.search(r"^ERROR (\S+)", output, re.M)
    return m.group(1).split("::")[-1] if m else None


def run_tests(root: Path, k: str | None, timeout: int) -> tuple[str | None, str]:
    """(the first failing test or None, the pytest exit status as a word)."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-rfE", "-p", "no:cacheprovider", "test_relay.py"]
    if k:
        cmd += ["-k", k, "-n", "0"]  # a claim's few tests: in one process, the first failure first
    try:
        p = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "(timeout)", "timeout"
    if p.returncode == 5:
        return None, "no tests selected"
    return first_failure(p.stdout + p.stderr) if p.returncode else None, "passed" if p.returncode == 0 else "failed"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="\n".join(__doc__.splitlines()[9:13]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", help="comma-separated mutant names")
    p.add_argument("--full", action="store_true", help="run the whole suite for a mutant its claim's tests miss")
    p.add_argument("--list", action="store_true", help="list the mutants and exit")
    p.add_argument("--timeout", type=int, default=900, help="seconds per pytest run (default 900)")
    p.add_argument("--out", type=Path, default=REPO / "benchmark" / "results" / "mutants")
    args = p.parse_args(argv)
    mutants = MUTANTS
    if args.only:
        names = set(args.only.split(","))
        unknown = names - {m[0] for m in MUTANTS}
        if unknown:
            print(f"mutants.py: error: unknown mutant(s) {sorted(unknown)}", file=sys.stderr)
            return 2
        mutants = [m for m in MUTANTS if m[0] in names]
    if args.list:
        for name, claim, *_ in mutants:
            print(f"{name:28s} {claim}")
        return 0
    rows = []
    for name, claim, old, new, k in mutants:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            for f in COPY:
                (shutil.copytree if (REPO / f).is_dir() else shutil.copy)(REPO / f, root / f)
            if not apply(root, old, new):
                killer, how = None, "STALE"
            else:
                killer, how = run_tests(root, k, args.timeout)
                how = "claim" if killer else how
                if killer is None and args.full:
                    killer, how = run_tests(root, None, args.timeout)
                    how = "suite" if killer else how
        verdict = killer or ("STALE" if how == "STALE" else "SURVIVED")
        rows.append({"mutant": name, "claim": claim, "killed_by": verdict, "by": how,
                     "seconds": round(time.perf_counter() - t0, 1)})
        print(f"{name:28s} {verdict:70s} ({how}, {rows[-1]['seconds']:.0f} s)", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    survived = [r["mutant"] for r in rows if r["killed_by"] in ("SURVIVED", "STALE")]
    print(f"\n{len(rows) - len(survived)} of {len(rows)} mutants killed"
          + (f"; survived or stale: {', '.join(survived)}" if survived else ""))
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
