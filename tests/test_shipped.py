"""The shipped policy, ``agpnet`` (policies/agpnet.pt, docs/learning_results.md): it loads by name, matches only on the
observation, keeps to the site, and grades Init sites on the Taichi backend."""

import dataclasses

import numpy as np
import pytest

from agpnet_taichi.env import EnvConfig
from agpnet_taichi.policies import NAMES, SHIPPED, make_policy
from agpnet_taichi.policies.checkpoint import load_checkpoint
from agpnet_taichi.experiments.rollout import run_episodes

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_checkpoint_is_a_policy_net_for_the_default_config():
    assert "agpnet" in NAMES and SHIPPED["agpnet"].is_file()
    # The whole default config, strictly, but for the end penalty l_u, which the checkpoint predates (it reads as 0).
    config = EnvConfig()
    with pytest.raises(ValueError, match="reward.unfinished: file 0.0, expected 5.0"):
        load_checkpoint(SHIPPED["agpnet"], config)
    net, meta = load_checkpoint(SHIPPED["agpnet"], dataclasses.replace(
        config, reward=dataclasses.replace(config.reward, unfinished=0.0)))
    assert net.obs_shape == EnvConfig().observation.shape and net.norm == "group"
    assert SHIPPED["agpnet"].stat().st_size < 4 * 2**20  # small enough for the repository


def test_agpnet_by_name_acts_deterministically_inside_the_site():
    policy = make_policy("agpnet", dataclasses.replace(EnvConfig(), max_actions=3))  # another episode limit is fine
    assert policy.name == "agpnet"
    obs = np.zeros((4, 2, 24, 24), np.float32)
    obs[:, 0] = np.random.default_rng(0).uniform(-0.3, 0.6, (4, 24, 24))
    obs[:, 1, :, :4] = 1.0  # the left border outside
    a = policy.act(obs)
    assert a.shape == (4, 2) and np.array_equal(a, policy.act(obs))
    assert (a % 24 >= 4).all()


def test_agpnet_refuses_another_observation():
    cfg = EnvConfig()
    other = dataclasses.replace(cfg, observation=dataclasses.replace(cfg.observation, downsample_log2=2))
    with pytest.raises(ValueError, match="observation.downsample_log2: file 3, expected 2"):
        make_policy("agpnet", other)


def test_agpnet_grades_init_sites_on_taichi():
    # the demo's first two Init sites: done (95 % of the soil graded) in both, no action outside the site
    episodes = run_episodes("agpnet", "init", 2, seed=0, backend="taichi", storage="fields", arch="cpu")
    assert [e.done for e in episodes] == [True, True] and not any(e.failed for e in episodes)
    # the done bonus (10) less under five minutes of work (1 per minute): 9.66 and 7.69 for these weights
    assert all(e.graded_share >= 0.95 and e.total_reward > 5 for e in episodes)


def test_rl_init_is_ppo_from_scratch_and_grades_init():
    """``rl_init``: PPO from scratch on Init (docs/learning_results.md), a PolicyNet for the default config, strictly (it
    was trained with the end penalty); by its argmax and drawing from its heads alike it finishes Init sites on the
    light backend (3 of 3 here; 50 of 50 held-out episodes each in docs/learning_results.md), where random finishes none."""
    net, meta = load_checkpoint(SHIPPED["rl_init"], EnvConfig())
    assert meta["user"]["algo"] == "rl" and net.norm == "group"
    assert SHIPPED["rl_init"].stat().st_size < 4 * 2**20
    for sample in (False, True):
        episodes = run_episodes("rl_init", "init", 3, seed=5000, backend="light", sample=sample)
        assert sum(ep.done for ep in episodes) == 3
    assert sum(ep.done for ep in run_episodes("random", "init", 3, seed=5000, backend="light")) == 0


def test_rl_mix_is_rl_init_fine_tuned_on_the_three_scenarios():
    """``rl_mix``: rl_init fine-tuned by PPO on Edge, Init and Continuous at once (docs/learning_results.md), strictly for
    the default config; by its argmax it finishes the light backend's sites of every paper scenario (3 of 3 each
    here; 150 of 150 held-out Taichi episodes each in docs/learning_results.md)."""
    net, meta = load_checkpoint(SHIPPED["rl_mix"], EnvConfig())
    train = meta["user"]["train"]
    assert meta["user"]["algo"] == "rl" and net.norm == "group"
    assert train["scenario"] == ["edge", "init", "continuous"] and train["init"].endswith("rl_init.pt")
    assert SHIPPED["rl_mix"].stat().st_size < 4 * 2**20
    for scenario in ("init", "continuous", "edge"):
        assert sum(ep.done for ep in run_episodes("rl_mix", scenario, 3, seed=5000, backend="light")) == 3
