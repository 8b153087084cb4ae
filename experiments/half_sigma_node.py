"""The robot tasks with sigma_node (the spread of rho_k for k >= 1) halved, nothing else changed: a
probe, not adopted (docs/results.md, "Tried, not adopted: a narrower sigma_node for the robots").

    python relay.py experiments/half_sigma_node.py:walker --seed N --out runs/NAME
    python experiments/seeds.py experiments/half_sigma_node.py:walker --seeds 0-4 --workers 2

The root starts from rho_0, so it trains bit for bit as with the built-in task.
"""
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import relay  # noqa: E402


def half(name: str) -> relay.Task:
    task = relay.TASKS[name]()
    return dataclasses.replace(task, sigma_node=task.sigma_node / 2)


def walker() -> relay.Task:
    return half("walker")


def walker_push() -> relay.Task:
    return half("walker-push")


def hopper() -> relay.Task:
    return half("hopper")
