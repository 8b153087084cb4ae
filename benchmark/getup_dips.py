"""The walker's success rules side by side (README, walker from supine).

Evaluates a finished run's handed-out graph on the 100 evaluation starts that `--evaluate` and
the summary use (seed + 7) and prints: the reported success (task.success: up once the torso
stays inside the root's bounds for 0.2 s), the strict first-touch success (the first moment
inside the bounds is "up"), the node checks'
success (`envs.PlanarRobot.recovered_rule`: ends up and walking, falls before that allowed), the strict
success with dips out of the root's bounds of at most 0.2 s after the torso first got in
allowed, how many of the episodes that only the settle rule counts left the bounds before the
root (node 0) was in control, and the first episodes' stretches down (d) and up (U) in seconds.

    PYTHONPATH=. python benchmark/getup_dips.py runs/walker-t-s5 5      # RUN SEED
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402
import relay  # noqa: E402

run, seed = Path(sys.argv[1]), int(sys.argv[2])
task = relay.TASKS["walker"]()
graph, _ = relay.handed_out(task, run)
ev = relay.evaluate(task, graph, seed + 7)
cls, dt = envs.Walker2D, envs.Walker2D.dt
ups = [cls.up(o) for o in ev.obs]
strict = np.array([cls.success_rule()(o, bool(f)) for o, f in zip(ev.obs, ev.failed)])
recovered = np.array([task.schedule.check_success(o, bool(f)) for o, f in zip(ev.obs, ev.failed)])


def stretches(up):  # [(up?, seconds)] of an episode's observations
    edges = np.flatnonzero(np.diff(up.astype(int))) + 1
    return [(bool(seg_up[0]), len(seg_up) * dt) for seg_up in np.split(up, edges)]


def longest_dip(up):  # the longest stretch down after the torso first got up (s)
    after = stretches(up[int(np.argmax(up)):]) if up.any() else []
    return max([t for u, t in after if not u], default=0.0)


dips_ok = strict | (recovered & np.array([longest_dip(u) <= 0.2 for u in ups]))
print(f"{run}: {len(graph)} nodes; reported (settle 0.2 s) {100 * ev.success.mean():.0f}%, "
      f"strict {100 * strict.mean():.0f}%, recovered {100 * recovered.mean():.0f}%, "
      f"strict with dips <= 0.2 s allowed {100 * dips_ok.mean():.0f}%")
only = np.flatnonzero(ev.success & ~strict)
before_root = sum(int(np.flatnonzero(~ups[i][int(np.argmax(ups[i])):])[0]) + int(np.argmax(ups[i]))
                  < int(np.argmax(np.asarray(ev.active[i]) == 0)) for i in only)
print(f"  {len(only)} episodes count only by the settle rule; in {before_root} of them the torso left the bounds "
      f"before the root was in control")
for i in range(min(8, len(ups))):
    desc = " ".join(f"{'U' if u else 'd'}{t:.2f}" for u, t in stretches(ups[i]))
    print(f"  {'ok ' if strict[i] else 'BAD'} {desc[:110]}")
