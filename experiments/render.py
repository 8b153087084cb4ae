"""Pictures and videos of a run folder: the rollouts coloured by the node in control, the
graph Gamma (nodes, edges, V-bar), and a GIF of one episode.

    python experiments/render.py TASK DIR [--gif] [--seed N] [--episodes N]

TASK is what `python relay.py TASK` accepts (a built-in name, or FILE.py[:NAME]); DIR is
a run folder that relay.py wrote. Writes DIR/rollouts.png and DIR/graph.png (plot extra:
matplotlib) and, with --gif, DIR/graph.gif (render extra: pygame, pillow).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import relay  # noqa: E402
import run_folder  # noqa: E402  (the arguments and loading shared with the other run-folder scripts)
from relay import Node, RelayError, Rollouts, Task  # noqa: E402


def depth(graph: list[Node], k: int) -> int:
    """Hand-overs from node k to its root (0 for a root)."""
    n = 0
    while graph[k].parent is not None:
        k, n = graph[k].parent, n + 1
    return n


def _pyplot():
    """matplotlib.pyplot on the file-only Agg backend, or None without the plot extra."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def obs_names(task: Task) -> list[str] | None:
    """The env's axis labels of its observation entries (`obs_names`), if it has them."""
    env = task.make_env()
    names = getattr(env.unwrapped, "obs_names", None)
    env.close()
    return names


def plot_rollouts(ro: Rollouts, path: Path, n: int = 5, obs_names: list[str] | None = None) -> bool:
    """PNG of the first n evaluation rollouts: each observation entry over time, coloured
    by the node in control, so the hand-overs are visible. False if matplotlib is missing."""
    plt = _pyplot()
    if plt is None:
        return False
    obs_dim = ro.obs[0].shape[1]
    fig, axes = plt.subplots(obs_dim, 1, figsize=(8, 1.6 * obs_dim), sharex=True)
    colours = plt.get_cmap("tab10")
    for i in range(min(n, len(ro.obs))):
        o, act = ro.obs[i], ro.active[i]
        for d, ax in enumerate(np.atleast_1d(axes)):
            for k in np.unique(act):  # one segment colour per node; NaN breaks the line elsewhere
                y = np.where(act == k, o[:, d], np.nan)
                ax.plot(np.arange(len(o)), y, color=colours(int(k) % 10), lw=1)
            ax.set_ylabel(obs_names[d] if obs_names else f"obs[{d}]")
    np.atleast_1d(axes)[-1].set_xlabel("step")
    handles = {}
    for i in range(min(n, len(ro.obs))):
        for k in np.unique(ro.active[i]):
            handles[int(k)] = plt.Line2D([], [], color=colours(int(k) % 10), label=f"node {k} in control")
    fig.legend(handles=[handles[k] for k in sorted(handles)], loc="upper right", fontsize=8)
    fig.suptitle(f"{min(n, len(ro.obs))} rollouts of the relay graph from rho")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def plot_graph(task: Task, graph: list[Node], path: Path) -> bool:
    """PNG of the graph Gamma: one column per chain, roots at the top (the dummy root N-bar
    above them), each node labelled with its index, mu_rho and samples; each edge (node ->
    parent) labelled with its V-bar; merge edges dashed. False if matplotlib is missing."""
    plt = _pyplot()
    if plt is None:
        return False
    level = [depth(graph, k) for k in range(len(graph))]
    pos = {k: (3.0 * n.chain, -level[k]) for k, n in enumerate(graph) if n.edge_of is None}
    chains = sorted({n.chain for n in graph})
    fig, ax = plt.subplots(figsize=(3.2 * len(chains) + 1.5, 1.6 * (max(level) + 2)))
    top = (1.5 * (len(chains) - 1), 1.0)
    box = {"N-bar": ax.text(*top, "N-bar", ha="center", va="center",
                            bbox={"boxstyle": "round", "fc": "w", "ec": "grey"})}
    for k, (x, y) in pos.items():
        n = graph[k]
        colour = np.array(NODE_COLOURS[n.chain % len(NODE_COLOURS)]) / 255
        mu = ",\n".join(", ".join(f"{v:.2f}" for v in n.mu[i:i + 6]) for i in range(0, len(n.mu), 6))  # 6 a line
        box[k] = ax.text(x, y, f"node {k} (chain {n.chain})\nmu_rho [{mu}]\n{n.samples:,d} samples", fontsize=7,
                         ha="center", va="center", bbox={"boxstyle": "round", "fc": "w", "ec": colour, "lw": 2})
    for k, n in enumerate(graph):
        a, b = n.edge_of if n.edge_of is not None else k, "N-bar" if n.parent is None else n.parent
        src, dst = pos[a], top if n.parent is None else pos[n.parent]
        colour = np.array(NODE_COLOURS[n.chain % len(NODE_COLOURS)]) / 255
        ax.annotate("", xy=dst, xytext=src, arrowprops={"arrowstyle": "-|>", "color": colour, "lw": 1.5,
                                                        "ls": "--" if n.edge_of is not None else "-",
                                                        "patchA": box[a].get_bbox_patch(),
                                                        "patchB": box[b].get_bbox_patch()})
        mid = ((src[0] + dst[0]) / 2, (src[1] + dst[1]) / 2)
        ax.text(*mid, f"edge {k}: V-bar {n.v_bar:.4g}" + (f"\n{n.samples:,d} samples" if n.edge_of is not None else ""),
                fontsize=7, color=colour, ha="center", va="center", bbox={"fc": "w", "ec": "none", "alpha": 0.8})
    ax.set_xlim(-1.6, 3.0 * (len(chains) - 1) + 1.6)
    ax.set_ylim(-max(level) - 0.6, 1.5)
    ax.axis("off")
    ax.set_title(f"{task.name}: relay graph, {len(chains)} chain(s); dashed: merge edge")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


NODE_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
                (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # matplotlib's tab10


def render_graph(task: Task, graph: list[Node], path: Path, seed: int, fps: int = 30) -> int:
    """A GIF of the graph executing one episode from the original rho, each frame framed in
    the colour of the node in control and labelled with it, so the hand-overs are visible.
    Needs the render extra (pygame, pillow). Returns the number of frames."""
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise RelayError('--gif needs pillow and pygame: pip install -e ".[render]"') from None
    env = task.make_env(render_mode="rgb_array")
    every = max(1, round(env.metadata.get("render_fps", fps) / fps))  # about real time
    env.close()
    start = task.sample_states(task.mu_rho, task.sigma_rho, 1, np.random.default_rng(seed))
    frames = []
    filming = dataclasses.replace(task, make_env=lambda **kw: Filmed(task.make_env(render_mode="rgb_array", **kw),
                                                                       every, frames))
    try:
        ro = relay.execute(filming, graph, start, seed)
    except gym.error.DependencyNotInstalled as e:
        raise RelayError(f"--gif: {e}") from None
    images = []
    for t, frame in frames:
        k = int(ro.active[0][t])
        img = Image.fromarray(frame)
        draw = ImageDraw.Draw(img)
        colour = NODE_COLOURS[k % len(NODE_COLOURS)]
        draw.rectangle([0, 0, img.width - 1, img.height - 1], outline=colour, width=6)
        draw.rectangle([6, 6, 186, 26], fill=colour)
        draw.text((12, 10), f"node {k} in control  t={t}", fill=(255, 255, 255))
        images.append(img)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return len(images)


class Filmed(gym.Wrapper):
    """Keeps (step, rgb frame) in `frames`: the state execution starts from and every `every`th step."""

    def __init__(self, env: gym.Env, every: int, frames: list):
        super().__init__(env)
        self.every, self.frames, self.t = every, frames, 0

    def step(self, action):
        if not self.frames:  # the start, as the task's reset_to installed it
            self.frames.append((0, self.env.render()))
        out = self.env.step(action)
        self.t += 1
        if self.t % self.every == 0 or out[2] or out[3]:
            self.frames.append((self.t, self.env.render()))
        return out


def main(argv=None) -> int:
    p = run_folder.parser("render.py", "Pictures and a video of a run folder written by relay.py.",
                          episodes=5, episodes_help="rollouts in rollouts.png")
    p.add_argument("--gif", action="store_true", help="also DIR/graph.gif: one episode from rho, framed in the "
                   "colour of the node in control (needs pygame and pillow)")
    args = p.parse_args(argv)
    try:
        task, graph = run_folder.open_run(args)
        ev = relay.evaluate(task, graph, args.seed + 7, args.episodes)  # the first starts of relay.py --evaluate
        for name, ok in (("rollouts.png", plot_rollouts(ev, args.dir / "rollouts.png", obs_names=obs_names(task))),
                         ("graph.png", plot_graph(task, graph, args.dir / "graph.png"))):
            print(f"{args.dir / name}" if ok else f"{name}: needs matplotlib (pip install -e \".[plot]\")")
        if args.gif:
            n = render_graph(task, graph, args.dir / "graph.gif", args.seed + 7)
            print(f"{args.dir / 'graph.gif'} (one episode, {n} frames)")
        return 0
    except RelayError as e:
        print(f"render.py: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
