"""The gymnasium environments: the in-process simulation and a task on an arm node."""
