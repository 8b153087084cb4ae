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

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
sys.path.insert(0, str(Path(__file__).resolve().parent))
import relay  # noqa: E402
from alg3_split import PLAIN, balanced_split  # noqa: E402

balanced_split.plain = PLAIN  # relay's own, for alg3_split.py to find again in a run of this probe
relay.best_split = balanced_split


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
    import pendulum_task  # the README's Pendulum-v1 Task
    return pendulum_task.task
