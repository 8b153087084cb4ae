"""What the scripts that read one run folder share (chains.py, failures.py, render.py): the
arguments TASK DIR [--seed N] [--episodes N], and the task and graph they name."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import relay  # noqa: E402
from relay import Node, RelayError, Task  # noqa: E402


def parser(prog: str, description: str, dir_help: str = "the run folder", episodes: int = 100,
           episodes_help: str = "rollouts from rho") -> relay._Parser:
    """relay.py's one-line-error parser with TASK, DIR, --seed and --episodes."""
    p = relay._Parser(prog=prog, description=description)
    p.add_argument("task", help="the run's task: a built-in name, or FILE.py[:NAME]")
    p.add_argument("dir", type=Path, help=dir_help)
    p.add_argument("--seed", type=relay._count("--seed"), default=0, help="the run's seed (default 0)")
    p.add_argument("--episodes", type=relay._count("--episodes"), default=episodes, help=episodes_help)
    return p


def open_run(args) -> tuple[Task, list[Node]]:
    """The task and the graph saved in args.dir; RelayError if the folder is missing or holds no graph."""
    task = relay.get_task(args.task)
    if not args.dir.is_dir():
        raise RelayError(f"run folder {args.dir} does not exist")
    return task, relay.load_graph(task, args.dir)
