"""Alg. 3's classifier on a run folder's saved labels: the threshold V-bar_k by plain accuracy and by
balanced accuracy (each class weighing the same), and the zone each leaves, for every node:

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


PLAIN = getattr(relay.best_split, "plain", relay.best_split)  # relay's own split, also where the probe replaced it


def balanced_split(v: np.ndarray, good: np.ndarray) -> float:
    """Alg. 3's split by balanced accuracy: relay's plain-accuracy split with each good start counted n_bad times
    and each bad one n_good times, so that both classes weigh the same (the same ties, exactly, in integers)."""
    good = np.asarray(good, bool)
    n = np.where(good, max(int((~good).sum()), 1), max(int(good.sum()), 1))
    return PLAIN(np.repeat(v, n), np.repeat(good, n))


def report(graph: list) -> list[dict]:
    rows = []
    for k, node in enumerate(graph):
        if node.alg3 is None:
            continue
        v, good = relay.value(node, node.alg3["start_obs"]), np.asarray(node.alg3["good"], bool)
        row = {"node": k, "starts": len(v), "good": float(good.mean()), "v_bar_saved": node.v_bar}
        for name in ("plain", "balanced"):
            v_bar = (balanced_split if name == "balanced" else PLAIN)(v, good)
            zone = v > v_bar
            row[name] = {"v_bar": v_bar, "zone": int(zone.sum()), "good_in_zone": float(good[zone].mean()) if
                         zone.any() else None, "good_caught": float(zone[good].mean()) if good.any() else None}
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = relay._Parser(prog="alg3_split.py", description="Alg. 3's threshold by plain and by balanced accuracy.")
    p.add_argument("task", help="the run's task: a built-in name, or FILE.py[:NAME]")
    p.add_argument("dir", type=Path, help="the run folder")
    args = p.parse_args(argv)
    try:
        _, graph = run_folder.open_run(args)
    except RelayError as e:
        print(f"alg3_split.py: error: {e}", file=sys.stderr)
        return 2
    pct = lambda x: "-" if x is None else f"{100 * x:.0f}%"  # noqa: E731
    print("node | good starts | plain: V-bar, zone, good in zone, good caught | balanced: the same | saved V-bar")
    for r in report(graph):
        p, b = r["plain"], r["balanced"]
        print(f"{r['node']:4d} | {pct(r['good']):>4} of {r['starts']} | {p['v_bar']:10.1f} {p['zone']:4d} "
              f"{pct(p['good_in_zone']):>5} {pct(p['good_caught']):>5} | {b['v_bar']:10.1f} {b['zone']:4d} "
              f"{pct(b['good_in_zone']):>5} {pct(b['good_caught']):>5} | {r['v_bar_saved']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
