"""The agent: the ONLY place that joins the driving model and the simulator.

    from tokenbench.agent import build_model_policy
    policy = build_model_policy("storm", 120, profile="default")   # a tokenbench.sim Policy
    # it loads trained weights and trains nothing (missing ones: CheckpointError naming the command;
    # `tokenbench drive` trains what is missing first)
    policy.reset(route, episode_seed); waypoints = policy.act(observation)      # float32 [10, 2], ego frame

The simulator knows nothing of models and the model nothing of the simulator; the policy reads only the
sensor fields of an Observation (rgb, bev, speed, instruction, step), never privileged state.
"""

from .policy import ModelPolicy, build_model_policy

__all__ = ["ModelPolicy", "build_model_policy"]
