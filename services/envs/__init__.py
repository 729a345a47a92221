"""Gymnasium and PettingZoo environments of the debris task (the ``env`` extra: ``make`` installs it).

From the checkout without make: ``pip install -e ".[env]"`` (the PyPI project named ``apprentice`` is
another one).

* :class:`services.envs.debris.DebrisEnv` - one robot in the debris MDP (``gymnasium.Env``,
  registered as ``apprentice/Debris-v0``);
* :class:`services.envs.team.TeamEnv` - the expert and the learner on the joint state space
  (``pettingzoo.ParallelEnv``), with the abstract collision model in S_I;
* :class:`services.envs.sim_env.SimDebrisEnv` - the learner robot of the real stack (sim_host,
  the controllers, the observer as processes over Zenoh), one MDP action per step
  (``gymnasium.Env``, registered as ``apprentice/SimDebris-v0``);
* :mod:`services.envs.check` - ``apprentice env check``: the libraries' API checkers and a speed test.

Nothing else in the project imports gymnasium or pettingzoo; this package imports them only when
one of its modules is used, so ``import services.envs`` works without the ``env`` extra.
"""

from __future__ import annotations

TYPE_CHECKING = False  # not typing: autoregister.py imports this package at every interpreter start
if TYPE_CHECKING:
    from typing import Any

    from .debris import DebrisEnv
    from .sim_env import SimDebrisEnv
    from .team import TeamEnv

__all__ = ["DebrisEnv", "SimDebrisEnv", "TeamEnv"]


def __getattr__(name: str) -> Any:
    if name == "DebrisEnv":
        from .debris import DebrisEnv

        return DebrisEnv
    if name == "SimDebrisEnv":
        from .sim_env import SimDebrisEnv

        return SimDebrisEnv
    if name == "TeamEnv":
        from .team import TeamEnv

        return TeamEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
