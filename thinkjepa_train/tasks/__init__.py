"""The tasks: one module each (contact, trajectory, rollout), registered by name.

`get_task(name)` is how the rest of stage two learns anything task specific. A task outside this
package registers itself with `register(MyTask())` in its own module (docs/tasks.md); a package can
also name that module under the `thinkjepa.tasks` entry-point group, and the CLI imports it.
"""

from __future__ import annotations

from thinkjepa_cache.infra.errors import UserError

from .base import Accumulator, Task, Window
from .contact import Contact
from .rollout import Rollout
from .trajectory import Trajectory, trajectory_array

_TASKS: dict[str, Task] = {}
# what any evaluation reports (gain: guided rows; vs_persistence, permuted_vs_own: action-conditioned rollout rows,
# evaluation.action_diagnostics)
GENERIC_METRICS = ("latent_fd", "latent_sl1", "latent_cd", "loss", "gain", "vs_persistence", "permuted_vs_own")
GENERIC_HORIZON_METRICS = ("latent_fd", "latent_sl1", "latent_cd")
GENERIC_LOWER = ("latent_fd", "latent_sl1", "latent_cd", "loss", "vs_persistence")


def register(task: Task) -> Task:
    """Add a task (an instance of a Task subclass); a name already taken by another task is refused."""
    if not isinstance(task, Task) or not task.name:
        raise TypeError(f"register() takes a Task instance with a name, got {task!r}")
    have = _TASKS.get(task.name)
    if have is not None and type(have) is not type(task):
        raise ValueError(f"task {task.name!r} is already registered ({type(have).__qualname__})")
    _TASKS[task.name] = task
    return task


def get_task(name: str) -> Task:
    _load_plugins()
    try:
        return _TASKS[name]
    except KeyError:
        raise UserError(f"unknown task {name!r} (known: {', '.join(task_names())}); a task of your own must be "
                        "registered first (docs/tasks.md)") from None


def check_task(cfg) -> None:
    """Refuse a config whose --task no registered task has (empty: the store's task)."""
    if cfg.task and cfg.task not in task_names():
        raise UserError(f"--task must be one of {', '.join(task_names())}, got {cfg.task!r}")


def task_names() -> list[str]:
    _load_plugins()
    return list(_TASKS)


def reported_metrics() -> set[str]:
    """Every metric some task's evaluation reports (grid files may ask for these)."""
    _load_plugins()
    return set(GENERIC_METRICS).union(*(t.metric_names for t in _TASKS.values()))


def lower_is_better(metric: str) -> bool:
    """Whether a reported metric (or `<metric>@<horizon>`) is an error, lower better, by what the tasks declare."""
    _load_plugins()
    name = metric.partition("@")[0]
    return name in GENERIC_LOWER or any(name in t.lower_is_better for t in _TASKS.values())


def horizon_metrics() -> set[str]:
    """Every metric `rollout` reports per horizon."""
    _load_plugins()
    return set(GENERIC_HORIZON_METRICS).union(*(t.horizon_metric_names for t in _TASKS.values()))


_plugins_loaded = False


def _load_plugins() -> None:
    """Import the modules named under the `thinkjepa.tasks` entry-point group (once); each registers its task."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    from importlib.metadata import entry_points

    for ep in entry_points(group="thinkjepa.tasks"):
        try:
            ep.load()
        except Exception as e:
            raise UserError(f"task plug-in {ep.name} ({ep.value}) failed to import: {type(e).__name__}: {e}") from None


for _t in (Contact(), Trajectory(), Rollout()):
    register(_t)

__all__ = ["Accumulator", "Task", "Window", "check_task", "get_task", "register", "task_names", "reported_metrics",
           "horizon_metrics", "lower_is_better", "trajectory_array"]
