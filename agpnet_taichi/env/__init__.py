"""The env layer: scenarios (``scenarios``), an action's six legs (``six_legs``), the reward (``reward``), the
grading MDP and its Gymnasium environments (``grading``), pose and depth noise (``uncertainty``), the record of
one episode (``episode``) and the expert dataset's format (``dataset``)."""

from .grading import EnvConfig, GradingEnv, GradingVectorEnv

__all__ = ["EnvConfig", "GradingEnv", "GradingVectorEnv"]
