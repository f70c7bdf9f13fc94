"""A policy that always sends zeros, scored by lerobot-eval's own ``eval_policy``."""

import gymnasium as gym
import torch
from lerobot.configs.types import PolicyFeature
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.scripts.lerobot_eval import eval_policy

from pdvla_generate.lerobot import PDVLAConfig, SO101PDVLAEnv
from pdvla_generate.lerobot.processor_pdvla import make_pdvla_pre_post_processors
from pdvla_generate.sim.episodes import ACTION


class ZeroPolicy(PreTrainedPolicy):
    """Sends the all-zeros action: the arm never moves, so no episode can succeed."""

    config_class = PDVLAConfig
    name = "zero"

    def __init__(self, action_dim: int = 4) -> None:
        super().__init__(PDVLAConfig(output_features={ACTION: PolicyFeature(type=None, shape=(action_dim,))}))
        self.action_dim = action_dim
        self.anchor = torch.nn.Parameter(torch.zeros(1))

    def get_optim_params(self):
        return self.parameters()

    def reset(self):
        pass

    def forward(self, batch):
        raise NotImplementedError

    def predict_action_chunk(self, batch, **kwargs):
        raise NotImplementedError

    def select_action(self, batch, **kwargs):
        return torch.zeros(len(batch["observation.state"]), self.action_dim)


def zero_policy_success(vec: gym.vector.VectorEnv, action_dim: int = 4) -> float:
    policy = ZeroPolicy(action_dim)
    env_pipelines = make_env_pre_post_processors(SO101PDVLAEnv(), policy.config)
    pipelines = (*env_pipelines, *make_pdvla_pre_post_processors(policy.config))
    try:
        info = eval_policy(vec, policy, *pipelines, n_episodes=2, start_seed=0)
    finally:
        vec.close()
    return info["aggregated"]["pc_success"]
