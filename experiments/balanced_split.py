"""Every built-in task with Alg. 3's threshold split by balanced accuracy (each class weighing the same)
in place of plain accuracy, nothing else changed: a probe, not adopted (docs/results.md, "Tried, not
adopted: Alg. 3's split by balanced accuracy"; `experiments/alg3_split.py` shows both splits on a run).

    python relay.py experiments/balanced_split.py:walker --seed N --out runs/NAME
    python experiments/seeds.py experiments/balanced_split.py:cartpole --seeds 0-9 --workers 1

Loading this file replaces `relay.best_split` for the whole run (relay.py loads a task file into its
own module), so the roots' thresholds, the hand-over regression's and every child's use it. A root
trains bit for bit as with the built-in task; only its V-bar, zone and what follows may differ.
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import relay  # noqa: E402


def balanced_best_split(v: np.ndarray, good: np.ndarray) -> float:
    """relay.best_split with balanced accuracy: the highest V-bar of best TPR + TNR, exactly (in integers)."""
    order = np.argsort(v, kind="stable")
    v, y = np.asarray(v, float)[order], np.asarray(good, bool)[order]
    M, n_bad, n_good = len(v), max(int((~y).sum()), 1), max(int(y.sum()), 1)
    # split j: [0, j) bad, [j, M) good; balanced accuracy x n_bad n_good
    correct = np.concatenate([[0], np.cumsum(~y)]) * n_good + (y.sum() - np.concatenate([[0], np.cumsum(y)])) * n_bad
    valid = np.ones(M + 1, bool)
    valid[1:M] = v[1:] > v[:-1]  # equal neighbours cannot be separated
    j = int(np.flatnonzero(valid & (correct == correct[valid].max()))[-1])
    return float(np.nextafter(v[0], -np.inf) if j == 0 else v[-1] if j == M else (v[j - 1] + v[j]) / 2)


relay.best_split = balanced_best_split


def cartpole() -> relay.Task:
    return relay.TASKS["cartpole"]()


def walker() -> relay.Task:
    return relay.TASKS["walker"]()


def walker_push() -> relay.Task:
    return relay.TASKS["walker-push"]()


def hopper() -> relay.Task:
    return relay.TASKS["hopper"]()


def humanoid() -> relay.Task:
    return relay.TASKS["humanoid"]()


def pendulum() -> relay.Task:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import pendulum_task  # the README's Pendulum-v1 Task
    return pendulum_task.task
