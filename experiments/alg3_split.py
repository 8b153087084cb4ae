"""Alg. 3's classifier on a run folder's saved labels: relay's threshold V-bar_k (the split of best balanced
accuracy, each class weighing the same) beside the split of best plain accuracy and a decision tree's
root split (CART's Gini impurity), and the zone each leaves, for every node:

    python experiments/alg3_split.py TASK DIR

Alg. 3 labels a start good when its rollout's return beats R-bar, the mean return of the rollouts
that did not fail, so about half of the surviving rollouts are "bad" and good starts are often a
minority. Where V_k separates them only partly, a split of best plain accuracy says "bad" to all but
the top few starts, and node k's zone (its Alg. 3 starts above V-bar_k, where Eq. 3 starts) is
almost empty. This reads only what graph.json saved (V_k as saved, the hand-over regression's refits
included; Alg. 3's starts and labels); it runs no rollouts.
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import relay  # noqa: E402
import run_folder  # noqa: E402  (the arguments and loading shared with the other run-folder scripts)
from relay import RelayError  # noqa: E402


def accuracy_split(v: np.ndarray, good: np.ndarray) -> float:
    """V-bar of best plain accuracy of "V > V-bar" for `good`, over every split; ties to the highest."""
    order = np.argsort(v, kind="stable")
    v, y = np.asarray(v, float)[order], np.asarray(good, bool)[order]
    M = len(v)
    # split j: samples [0, j) predicted bad, [j, M) predicted good
    correct = np.concatenate([[0], np.cumsum(~y)]) + y.sum() - np.concatenate([[0], np.cumsum(y)])  # (M + 1,)
    valid = np.r_[True, v[1:] > v[:-1], True]  # equal neighbours cannot be separated
    j = int(np.flatnonzero(valid & (correct == correct[valid].max()))[-1])
    return float(np.nextafter(v[0], -np.inf) if j == 0 else v[-1] if j == M else (v[j - 1] + v[j]) / 2)


def tree_split(v: np.ndarray, good: np.ndarray) -> float:
    """V-bar of a decision tree's root split (least weighted Gini impurity), over the splits with starts on both
    sides; ties to the highest; one class (or one value of V): a single leaf, all good or all bad."""
    order = np.argsort(v, kind="stable")
    v, y = np.asarray(v, float)[order], np.asarray(good, bool)[order]
    M, n = len(v), np.arange(len(v) + 1)
    g = np.concatenate([[0], np.cumsum(y)])  # good starts below split j
    impurity = g * (n - g) / np.maximum(n, 1) + (g[-1] - g) * (M - n - g[-1] + g) / np.maximum(M - n, 1)
    valid = np.r_[False, v[1:] > v[:-1], False]
    if not valid.any() or g[-1] in (0, M):
        return float(np.nextafter(v[0], -np.inf) if y.mean() > 0.5 else v[-1])
    j = int(np.flatnonzero(valid & (impurity <= impurity[valid].min() + 1e-9))[-1])
    return float((v[j - 1] + v[j]) / 2)


SPLITS = {"relay": relay.best_split, "plain": accuracy_split, "tree": tree_split}


def report(graph: list) -> list[dict]:
    rows = []
    for k, node in enumerate(graph):
        if node.alg3 is None:
            continue
        v, good = relay.value(node, node.alg3["start_obs"]), np.asarray(node.alg3["good"], bool)
        row = {"node": k, "starts": len(v), "good": float(good.mean()), "v_bar_saved": node.v_bar}
        for name, split in SPLITS.items():
            v_bar = split(v, good)
            zone = v > v_bar
            row[name] = {"v_bar": v_bar, "zone": int(zone.sum()), "good_in_zone": float(good[zone].mean()) if
                         zone.any() else None, "good_caught": float(zone[good].mean()) if good.any() else None}
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = relay._Parser(prog="alg3_split.py",
                      description="Alg. 3's threshold: relay's (balanced accuracy), plain accuracy's, a tree's.")
    p.add_argument("task", help="the run's task: a built-in name, or FILE.py[:NAME]")
    p.add_argument("dir", type=Path, help="the run folder")
    args = p.parse_args(argv)
    try:
        _, graph = run_folder.open_run(args)
    except RelayError as e:
        print(f"alg3_split.py: error: {e}", file=sys.stderr)
        return 2
    pct = lambda x: "-" if x is None else f"{100 * x:.0f}%"  # noqa: E731
    print("node | good starts | " + " | ".join(f"{name}: V-bar, zone, good in zone, good caught" for name in SPLITS)
          + " | saved V-bar")
    for r in report(graph):
        cols = [f"{r[n]['v_bar']:10.1f} {r[n]['zone']:4d} {pct(r[n]['good_in_zone']):>5} {pct(r[n]['good_caught']):>5}"
                for n in SPLITS]
        print(f"{r['node']:4d} | {pct(r['good']):>4} of {r['starts']} | " + " | ".join(cols)
              + f" | {r['v_bar_saved']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
