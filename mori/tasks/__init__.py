"""The simulated tasks, by name."""

from __future__ import annotations

from mori.errors import ConfigError
from mori.tasks.base import ScriptedExpert, SimView, Task
from mori.tasks.drawer import DrawerTask
from mori.tasks.sockets import SocketsTask
from mori.tasks.towel_box import TowelBoxTask
from mori.tasks.towel_fold import TowelFoldTask

TASKS: dict[str, type[Task]] = {
    "drawer": DrawerTask,
    "sockets": SocketsTask,
    "towel_box": TowelBoxTask,
    "towel_fold": TowelFoldTask,
}


def make_task(name: str) -> Task:
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; known: {', '.join(sorted(TASKS))}")
    return TASKS[name]()


__all__ = ["TASKS", "ScriptedExpert", "SimView", "Task", "make_task"]
