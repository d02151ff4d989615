"""Tasks: what each task declares (``Task``), discovery by name, and the Gymnasium env ids.

Importing this package registers the env ids with string entry points, so neither a task
module nor mujoco is imported until an env is made:

    dipa/PickPlace1-v0, dipa/PickPlace2-v0, dipa/PickPlace3-v0   (N boxes; kwarg ``threshold``)
    dipa/Reach-v0
    dipa/SoilFlatten-v0, dipa/SoilFill-v0                        (kwarg ``height_map``)
"""

import gymnasium

from dipa_cli.tasks.base import Mode, Task, TaskConfigError
from dipa_cli.tasks.registry import available_tasks, load_task, task_from_config

__all__ = ["Mode", "Task", "TaskConfigError", "available_tasks", "load_task", "task_from_config"]

# The registered step limits are the tasks' default ``max_steps``. Every variant passes
# gymnasium's ``check_env`` in the test suite and the rollout loops reset before they step, so
# the envs are made without the passive checker and order-enforcing wrappers, which a
# control step would otherwise pass through on every call.
_CHECKED = {"order_enforce": False, "disable_env_checker": True}
for _n_objects in (1, 2, 3):
    gymnasium.register(id=f"dipa/PickPlace{_n_objects}-v0",
                       entry_point="dipa_cli.tasks.pick_place:PickPlaceEnv",
                       kwargs={"n_objects": _n_objects}, max_episode_steps=200 * _n_objects, **_CHECKED)
gymnasium.register(id="dipa/Reach-v0", entry_point="dipa_cli.tasks.reach:ReachEnv", max_episode_steps=40,
                   **_CHECKED)
gymnasium.register(id="dipa/SoilFlatten-v0", entry_point="dipa_cli.tasks.soil_flatten:SoilFlattenEnv",
                   max_episode_steps=400, **_CHECKED)
gymnasium.register(id="dipa/SoilFill-v0", entry_point="dipa_cli.tasks.soil_fill:SoilFillEnv",
                   max_episode_steps=400, **_CHECKED)
