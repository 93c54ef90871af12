"""LASER: one SAC agent over all robots, acting in a learned latent action space.

The LASER baseline of "CLAS: Coordinating Multi-Robot Manipulation with Central Latent Action Spaces"
(Aljalbout, Karl, van der Smagt, L4DC 2023), Experiments, "Baselines", after LASER (Allshire et al. 2021,
arXiv:2103.15793): CLAS's latent action model with the multi-agent structure taken out, i.e. an encoder
q_phi(v | o, u), one decoder p_theta(u | o, v) over the whole action and a prior p_psi(v | o), trained with the
ELBO on replay data, and one policy pi(v | o) on the full observation acting in latent space. The warm-up,
the defaults (the latent policy regularized towards the prior, the decoder trained by the ELBO alone) and the
critic Q(o, u) are CLAS's; `--dynamics-weight` adds LASER's latent dynamics-consistency term (default 0, as the
CLAS paper describes LASER). Left out: LASER's offline expert data and transfer across tasks
(docs/algorithms.md, "The baselines").

    python laser_sac.py --env four-arm-lift --seed 1
    python laser_sac.py --env Pendulum-v1 --warmup-steps 2000 --total-timesteps 20000   # any Box env

The SAC skeleton is sac_single.py's, line for line: `diff clas_sac.py laser_sac.py` shows what CLAS adds.
"""

import os
import time
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro
from tqdm import tqdm

import envs  # registers the project's tasks (envs.TASK_IDS) as gymnasium ids
import run_utils
from run_utils import (  # the run plumbing every algorithm script shares
    ReplayBuffer,
    Run,
    buffer_rows,
    check_run_args,
    episode_seed,
    evaluate,
    make_env,
    make_train_envs,
    polyak_update,
    restore,
    resume_checkpoint,
    scheduled_updates,
    seed_everything,
    set_rng_state,
)

ALGORITHM = "laser_sac"
CHECKPOINT_FORMAT = 2  # 2: per-environment episode counters (--num-envs)


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.use_deterministic_algorithms(True)`: same seed and flags, same numbers (on CPU)"""
    cuda: bool = True
    """if toggled, cuda will be enabled by default"""
    torch_threads: int = 1
    """CPU threads for torch (1: small networks on a shared CPU rarely gain from more; docs/speed.md)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases (`pip install wandb`)"""
    wandb_project_name: str = "clas"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to record the first episode of every evaluation (`{run_dir}/videos`; "
    "needs moviepy and render_mode="rgb_array")"""
    runs_dir: str = "runs"
    """the folder holding the run directories `{env}__{exp_name}__{seed}__{time}`"""
    save_model: bool = False
    """whether to write checkpoints to `{run_dir}/checkpoints` (at episode boundaries, with every network, optimizer and RNG
    state)"""
    save_interval: int = 100_000
    """a checkpoint at the first episode end at or after every this many steps, and one at the end"""
    save_buffer: bool = False
    """whether checkpoints also hold the replay buffer (needed for an exact resume; 4 bytes x (2 obs + action + 2) per
    transition)"""
    resume: str | None = None
    """path of a checkpoint to continue from; "
    "the other flags must match the checkpoint's run, except the run-management ones"""

    # Algorithm specific arguments
    env: str = "dual-arm-peg-in-hole"
    """the task: one of envs.TASK_IDS, or any registered gymnasium id with a bounded Box action space (e.g. Pendulum-v1)"""
    max_episode_steps: int | None = None
    """override the task's time limit (None: the task's own, 500 steps for the project's tasks); for quick tests"""
    total_timesteps: int = 1_000_000
    """total environment steps of the experiment"""
    buffer_size: int = 1_000_000
    """the replay memory buffer size (Haarnoja et al. 2018, Table 1: 1e6)"""
    gamma: float = 0.99
    """the discount factor gamma (Haarnoja et al. 2018, Table 1)"""
    tau: float = 0.005
    """target smoothing coefficient (Haarnoja et al. 2018, Table 1)"""
    batch_size: int = 128
    """the batch size of samples from the replay memory (robosuite's SAC benchmark, as every result here; Haarnoja
    et al. 2018, Table 1: 256)"""
    warmup_steps: int = 100_000
    """uniformly random actions for this many steps, training only the latent action model (the CLAS paper: 100k)"""
    policy_lr: float = 1e-3
    """the learning rate of the policy network optimizer (robosuite's SAC benchmark; Haarnoja et al. 2018, Table 1:
    3e-4)"""
    q_lr: float = 5e-4
    """the learning rate of the Q network and temperature optimizers (robosuite's SAC benchmark; Haarnoja et al.
    2018, Table 1: 3e-4)"""
    train_frequency: int = 5
    """gradient updates after every this many environment steps (SB3's train_freq; robosuite's SAC benchmark: 5,
    with --gradient-steps 2; SAC's one update per step: 1)"""
    gradient_steps: int = 2
    """gradient updates after every --train-frequency environment steps (SB3's gradient_steps; robosuite's SAC
    benchmark: 2)"""
    policy_frequency: int = 1
    """the frequency of training policy, in gradient updates (delayed, then that many updates at once; robosuite's
    SAC benchmark: 1; CleanRL: 2)"""
    target_network_frequency: int = 5
    """the frequency of updates for the target networks, in gradient updates (robosuite's SAC benchmark: 5;
    Haarnoja et al. 2018, Table 1: 1)"""
    alpha: float = 0.2
    """the temperature of the latent policy's regularizer, see --latent-regularizer (used only without --autotune)"""
    autotune: bool = True
    """automatic tuning of the temperature (Haarnoja et al. 2018, Sec. 5): towards --target-kl (default), or towards the
    target entropy -dim(v) with --latent-regularizer entropy"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of policy, critics and prior (the paper: two hidden layers)"""
    eval_frequency: int = 5_000
    """evaluate the mean action every this many steps (0: never; the four-arm results: 10000)"""
    eval_episodes: int = 5
    """episodes per evaluation (every result here: 5; the paper: 10)"""
    num_envs: int = 1
    """parallel training environments (N > 1: one subprocess each); each iteration takes N steps, then their updates"""

    # LASER: the latent action model
    latent_dim: int | None = None
    """size of the latent action v; None: the joint action size, so the decoder can reproduce the warm-up's uniform actions"""
    model_hidden_dim: int = 256
    """units in each of the three hidden layers of encoder, decoder and dynamics model (the paper: three hidden layers)"""
    model_lr: float = 3e-4
    """the learning rate of the latent action model (encoder, decoder, prior, dynamics model)"""
    kl_weight: float = 1.0
    """weight of the KL term of the ELBO (1: the paper's ELBO)"""
    decoder_std: float | None = 0.1
    """fixed std of each decoder's pre-tanh Gaussian (None: learned). Learned, it collapses on the warm-up's uniform actions
    (KL -> 0, v ignored; docs/algorithms.md)"""
    latent_regularizer: Literal["entropy", "prior"] = "prior"
    """what the temperature weighs in the latent policy's loss: "prior", KL(pi(. | o) || p(. | o)) in closed form, the KL to
    the latent model's prior (SPiRL), or "entropy", log pi, SAC's own bonus (the paper's; it does not learn the toy task:
    README)"""
    target_kl: float = 0.5
    """with --latent-regularizer prior: the temperature's target for KL(pi || p), nats per latent dimension"""
    actor_trains_decoders: bool = False
    """whether the actor loss also trains the decoder, through the decoded action (as in CLAS's paper: "the policy updates also
    affect the decoder"; README); off, the ELBO alone trains it"""
    dynamics_weight: float = 0.0
    """weight of LASER's latent dynamics term, the MSE of o' predicted from (o, v) (0: off, no dynamics model; Allshire et al.
    2021 use it)"""


# ALGO LOGIC: initialize agent here:
class SoftQNetwork(nn.Module):
    def __init__(self, env, hidden_dim=256):
        super().__init__()
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = int(np.prod(env.action_space.shape))
        self.fc1 = nn.Linear(obs_dim + act_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc3 = nn.Linear(hidden_dim, 1)

    def forward(self, x, a):
        x = torch.cat([x, a], 1)
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        return self.fc3(x)


LOG_STD_MAX = 2
LOG_STD_MIN = -5


class Actor(nn.Module):
    """The latent policy pi(v | o): a tanh-Gaussian over (-1, 1)^dim(v), the latent's range."""

    def __init__(self, obs_dim, latent_dim, hidden_dim=256):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc_mean = nn.Linear(hidden_dim, latent_dim)
        self.fc_logstd = nn.Linear(hidden_dim, latent_dim)

    def forward(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        mean = self.fc_mean(x)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)  # soft clamp (SpinUp, D. Yarats)
        return mean, log_std

    def get_action(self, x, kl_to=None):
        """(sampled latent action, its log-probability, mean latent action); the sample is reparameterised.
        `kl_to` (LatentActionModel.prior_kl, --latent-regularizer prior): KL(pi || p) in place of the log-probability."""
        mean, log_std = self(x)
        std = log_std.exp()
        x_t = mean + std * torch.randn(mean.shape, device=mean.device)  # reparameterization
        y_t = torch.tanh(x_t)
        # change of variables through tanh (Haarnoja et al. 2018, Appendix C)
        # validate_args=False: the checks would read the arguments back from the device, a sync per call
        log_prob = torch.distributions.Normal(mean, std, validate_args=False).log_prob(x_t) - torch.log(1 - y_t.pow(2) + 1e-6)
        log_prob = log_prob.sum(1, keepdim=True)
        regularizer = log_prob if kl_to is None else kl_to(x, mean, log_std)  # one forward pass: the sample and the KL
        return y_t, regularizer, torch.tanh(mean)

    def get_mean_action(self, x):
        """The deterministic (mean) latent action of get_action, drawing no noise from torch's RNG."""
        mean, _ = self(x)
        return torch.tanh(mean)


# LASER: the latent action model (CLAS paper Method, "Central Latent Action Spaces", without the agents)
ATANH_EPS = 1e-4  # actions are clamped to |u| <= 1 - eps before atanh: a uniform action can be exactly +-1


def mlp(in_dim, out_dim, hidden_dim, hidden_layers):
    layers, dim = [], in_dim
    for _ in range(hidden_layers):
        layers += [nn.Linear(dim, hidden_dim), nn.ReLU()]
        dim = hidden_dim
    return nn.Sequential(*layers, nn.Linear(dim, out_dim))


class GaussianMLP(nn.Module):
    """An MLP giving the pre-tanh mean and log-std of a tanh-Gaussian (log-std soft-clamped like Actor's)."""

    def __init__(self, in_dim, out_dim, hidden_dim, hidden_layers):
        super().__init__()
        self.net = mlp(in_dim, 2 * out_dim, hidden_dim, hidden_layers)

    def forward(self, x):
        mean, log_std = self.net(x).chunk(2, dim=-1)
        return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)


def tanh_gaussian_log_prob(y, mean, log_std):
    """log density of y = tanh(x), x ~ N(mean, std), summed over the last dimension."""
    y = y.clamp(-1 + ATANH_EPS, 1 - ATANH_EPS)
    x = torch.atanh(y)
    # validate_args=False: the checks would read the arguments back from the device, a sync per call
    return (torch.distributions.Normal(mean, log_std.exp(), validate_args=False).log_prob(x) - torch.log(1 - y.pow(2))).sum(-1)


def gaussian_kl(mean_q, log_std_q, mean_p, log_std_p):
    """KL(N(mean_q, std_q) || N(mean_p, std_p)) in closed form, summed over the last dimension. It is
    also the KL between the two tanh-Gaussians: KL is invariant under the same bijection of both."""
    var_q, var_p = (2 * log_std_q).exp(), (2 * log_std_p).exp()
    return (log_std_p - log_std_q + (var_q + (mean_q - mean_p).pow(2)) / (2 * var_p) - 0.5).sum(-1)


class LatentActionModel(nn.Module):
    """Conditional VAE over the joint action u given the observation o (CLAS paper eq. elbo_posg).

    encoder q_phi(v | o, u): the observation and the whole action, three hidden layers;
    decoder p_theta(u | o, v): one over the whole action, three hidden layers;
    prior p_psi(v | o): two hidden layers; with `dynamics`, LASER's latent dynamics model
    o' = o + f(o, v), three hidden layers. It models the action rescaled from its box to [-1, 1].
    """

    def __init__(
        self, obs_dim, action_space, latent_dim, hidden_dim=256, prior_hidden_dim=256, dynamics=False, decoder_std=None
    ):
        super().__init__()
        self.decoder_log_std = None if decoder_std is None else float(np.log(decoder_std))
        act_dim = int(np.prod(action_space.shape))
        self.encoder = GaussianMLP(obs_dim + act_dim, latent_dim, hidden_dim, 3)
        self.decoder = GaussianMLP(obs_dim + latent_dim, act_dim, hidden_dim, 3)
        self.prior = GaussianMLP(obs_dim, latent_dim, prior_hidden_dim, 2)
        self.dynamics = mlp(obs_dim + latent_dim, obs_dim, hidden_dim, 3) if dynamics else None
        high, low = action_space.high, action_space.low
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def decode(self, obs, v):
        """Pre-tanh mean and log-std of the action, in [-1, 1] after tanh."""
        mean, log_std = self.decoder(torch.cat([obs, v], 1))
        if self.decoder_log_std is not None:  # --decoder-std: a fixed likelihood width, see Args
            log_std = torch.full_like(mean, self.decoder_log_std)
        return mean, log_std

    def decode_mean(self, obs, v):
        """The action executed for latent action v: the decoder's mean action, in the action box."""
        return torch.tanh(self.decode(obs, v)[0]) * self.action_scale + self.action_bias

    def elbo_terms(self, obs, actions):
        """Per sample: reconstruction log-likelihood E_q[log p(u | o, v)] (one reparameterised sample),
        KL(q(v | o, u) || p(v | o)) in closed form, the decoded mean action (in the action box), and v."""
        u = (actions - self.action_bias) / self.action_scale  # to [-1, 1]
        mean_q, log_std_q = self.encoder(torch.cat([obs, u], 1))
        v = torch.tanh(mean_q + log_std_q.exp() * torch.randn_like(mean_q))
        mean_u, log_std_u = self.decode(obs, v)
        reconstruction = tanh_gaussian_log_prob(u, mean_u, log_std_u)
        kl = gaussian_kl(mean_q, log_std_q, *self.prior(obs))
        return reconstruction, kl, torch.tanh(mean_u) * self.action_scale + self.action_bias, v

    def prior_kl(self, obs, mean, log_std):
        """KL(pi(. | o) || p(. | o)), (batch, 1), for a policy given by its pre-tanh `mean`, `log_std` (Actor's
        forward): the latent policy's regularizer, --latent-regularizer prior. In closed form, not log pi(v) -
        log p(v) at a sample: that needs atanh(v), clamped where tanh saturates, and the clamp leaves a saturated
        policy without the gradient back to the prior. Differentiable in the policy, not in the prior, which the
        ELBO alone trains."""
        with torch.no_grad():
            mean_p, log_std_p = self.prior(obs)
        return gaussian_kl(mean, log_std, mean_p, log_std_p).unsqueeze(1)

    def predict_next_obs(self, obs, v):
        """LASER's latent dynamics: the next observation predicted from o and the latent action v."""
        return obs + self.dynamics(torch.cat([obs, v], 1))


# Losses, as the loop below calls them (Haarnoja et al. 2018); tests/test_losses.py checks each on known numbers.
def soft_bellman_target(rewards, terminations, next_q1, next_q2, next_regularizer, alpha, gamma):
    """r + gamma * (1 - terminated) * (min(Q1', Q2') - alpha * KL(pi || p)(o')), (batch,): the soft Bellman backup
    (eq. 3), with the latent policy's regularizer (next_regularizer: its KL to the prior, or log pi(v' | o') with
    --latent-regularizer entropy) and the smaller of the twin target critics against overestimation; a truncated
    episode bootstraps."""
    min_qf_next_target = torch.min(next_q1, next_q2) - alpha * next_regularizer
    return rewards.flatten() + (1 - terminations.flatten()) * gamma * min_qf_next_target.view(-1)


def critic_losses(q1, q2, target):
    """Each twin critic's mean squared error to the soft Bellman target."""
    return F.mse_loss(q1, target), F.mse_loss(q2, target)


def policy_loss(regularizer, q1_pi, q2_pi, alpha):
    """E[alpha * KL(pi || p)(o) - min(Q1, Q2)(o, u)] (eq. 7; log pi(v | o) in place of the KL with --latent-regularizer
    entropy), at v ~ pi(. | o) reparameterised, u its decoded action."""
    return ((alpha * regularizer) - torch.min(q1_pi, q2_pi)).mean()


def temperature_loss(log_alpha, regularizer, target_bonus):
    """-alpha * E[regularizer + target_bonus] (eq. 18): descending it raises alpha while the policy's bonus
    -E[regularizer] is below its target: while its KL to the prior is above -target_bonus (with --latent-regularizer
    entropy: while its entropy is below its target entropy)."""
    return (-log_alpha.exp() * (regularizer.detach() + target_bonus)).mean()


def elbo_loss(reconstruction, kl, kl_weight):
    """The negative ELBO (paper eq. elbo_posg), batch mean: "
    "-(E_q[log p(u | o, v)] - kl_weight * KL(q(v | o, u) || p(v | o)))."""
    return -(reconstruction - kl_weight * kl).mean()


def latent_diagnostics(policy, model, rb, seed, n_obs=64, n_samples=16, n_rows=1024, eps=1e-3):
    """What the latent space does to exploration and control (TensorBoard `diagnostics/*`), from fixed
    buffer rows and a random stream of its own seeded by `seed`: training draws the same numbers with or
    without it, and a resumed run logs the same diagnostics. As clas_sac.py's, with one policy; actions
    are measured rescaled to [-1, 1].
    - entropy_policy0: the latent policy's entropy, -E[log pi(v | o)] (one sample per observation)
    - action_spread: std of the decoded action u over latent samples at one observation, mean over action
      entries and the newest n_obs observations: the width of exploration in action space
    - decoder_gain_policy, decoder_gain_posterior: ||du/dv_j|| (finite differences), mean over latent entries j
      and samples, at policy samples and at the encoder's posterior means of buffer transitions
    - saturated_fraction: share of the newest n_rows executed action entries with |u| > 0.95
    - reconstruction_mse_recent, reconstruction_mse_old: the decoder's error (posterior mean decoded) on the
      newest and the oldest n_rows transitions (the oldest: the warm-up's, until the buffer wraps)"""
    out, generator = {}, torch.Generator(device=rb.device).manual_seed(seed)
    unit = lambda actions: (actions - model.action_bias) / model.action_scale  # noqa: E731  to [-1, 1]
    with torch.no_grad():
        obs = rb.observations[buffer_rows(rb, n_obs, newest=True)].repeat_interleave(n_samples, 0)
        mean, log_std = policy(obs)
        v = torch.tanh(mean + log_std.exp() * torch.randn(mean.shape, generator=generator, device=mean.device))
        out["entropy_policy0"] = -tanh_gaussian_log_prob(v, mean, log_std).mean().item()
        u = unit(model.decode_mean(obs, v))
        out["action_spread"] = u.view(-1, n_samples, u.shape[1]).std(1).mean().item()

        def gain(obs, v):  # mean over j of ||u(v + eps e_j) - u(v)|| / eps
            dim = v.shape[1]
            shifted = v.unsqueeze(1) + eps * torch.eye(dim, device=v.device)  # (batch, dim, dim)
            u0 = unit(model.decode_mean(obs, v))
            u1 = unit(model.decode_mean(obs.repeat_interleave(dim, 0), shifted.reshape(-1, dim))).view(len(v), dim, -1)
            return ((u1 - u0.unsqueeze(1)).norm(dim=2) / eps).mean().item()

        out["decoder_gain_policy"] = gain(obs[:n_obs], v[:n_obs])
        rows = buffer_rows(rb, n_rows, newest=True)
        out["saturated_fraction"] = (unit(rb.actions[rows]).abs() > 0.95).float().mean().item()
        for name, newest in (("recent", True), ("old", False)):
            rows = buffer_rows(rb, n_rows, newest)
            obs_b, actions = rb.observations[rows], rb.actions[rows]
            posterior = torch.tanh(model.encoder(torch.cat([obs_b, unit(actions)], 1))[0])
            out[f"reconstruction_mse_{name}"] = F.mse_loss(unit(model.decode_mean(obs_b, posterior)), unit(actions)).item()
            if newest:
                out["decoder_gain_posterior"] = gain(obs_b[:n_obs], posterior[:n_obs])
    return out


def act(policy, model, obs, deterministic=False):
    """Latent action and its decoded action u, for a batch of observations."""
    v = policy.get_mean_action(obs) if deterministic else policy.get_action(obs)[0]
    return v, model.decode_mean(obs, v)


def mean_latent_policy(policy, model, device):
    """obs (numpy) -> (the decoded mean latent action, the latent action v), the policy `evaluate` and evaluate.py play."""

    def step(obs):
        with torch.no_grad():
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
            v, action = act(policy, model, obs_t, deterministic=True)
        return action[0].cpu().numpy(), v[0].cpu().numpy()

    return step


def deterministic_policy(checkpoint, env, device="cpu"):
    """The checkpoint's mean-action policy for evaluate.py: obs (numpy) -> (action, latent action v)."""
    args = checkpoint["args"]
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    latent_dim = args["latent_dim"] or act_dim
    policy, model = (
        Actor(obs_dim, latent_dim, args["hidden_dim"]).to(device),
        LatentActionModel(
            obs_dim,
            env.action_space,
            latent_dim,
            args["model_hidden_dim"],
            args["hidden_dim"],
            args["dynamics_weight"] > 0,
            args["decoder_std"],
        ).to(device),
    )
    policy.load_state_dict(checkpoint["policy"])
    model.load_state_dict(checkpoint["model"])
    return mean_latent_policy(policy, model, device)


def check_args(args):
    """Raise one ValueError for the first flag that cannot give a run, before anything is created."""
    if args.env not in gym.registry:
        raise ValueError(
            f"unknown --env {args.env!r}: use one of the project's tasks {', '.join(envs.TASK_IDS)}, "
            "or any registered gymnasium id (e.g. Pendulum-v1)"
        )
    check_run_args(args, positive=("model_hidden_dim", "latent_dim", "decoder_std", "target_kl"))
    if not 0 <= args.warmup_steps < args.total_timesteps:
        raise ValueError(
            f"--warmup-steps must be in [0, --total-timesteps={args.total_timesteps}), got {args.warmup_steps}: "
            "otherwise the policies would never be trained"
        )
    if args.buffer_size < args.batch_size:
        raise ValueError(f"--buffer-size must be at least --batch-size={args.batch_size}, got {args.buffer_size}")
    if args.kl_weight < 0 or args.dynamics_weight < 0 or args.model_lr <= 0:
        raise ValueError(
            f"need --kl-weight >= 0, --dynamics-weight >= 0 and --model-lr > 0, got {args.kl_weight}, {args.dynamics_weight}, "
            f"{args.model_lr}"
        )


def load_checkpoint(path, env_id=None, device="cpu"):
    """Load a laser_sac checkpoint with `weights_only=True`; ValueError if it is not one, or is for another task."""
    return run_utils.load_checkpoint(path, ALGORITHM, CHECKPOINT_FORMAT, env_id, device)


def main(args: Args) -> str:
    """Train; return the run directory. Every check that can fail runs before that directory exists."""
    check_args(args)
    # None without --resume; a checkpoint from before these flags ran with the entropy bonus and the decoder in the actor loss
    checkpoint = resume_checkpoint(
        args, load_checkpoint, added_flags=(("latent_regularizer", "entropy"), ("actor_trains_decoders", True))
    )
    device = seed_everything(args)
    env, vec_env = make_train_envs(args)  # env's spaces size the networks
    if not (np.isfinite(env.action_space.low).all() and np.isfinite(env.action_space.high).all()):
        vec_env.close()
        raise ValueError(
            f"--env {args.env!r}: LASER needs a bounded action box (uniform warm-up, tanh decoder), got {env.action_space}"
        )

    # LASER: one latent policy on the full observation, the latent action model; critics on the original actions
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    latent_dim = args.latent_dim or act_dim
    policy = Actor(obs_dim, latent_dim, args.hidden_dim).to(device)
    model = LatentActionModel(
        obs_dim,
        env.action_space,
        latent_dim,
        args.model_hidden_dim,
        args.hidden_dim,
        args.dynamics_weight > 0,
        args.decoder_std,
    ).to(device)
    qf1 = SoftQNetwork(env, args.hidden_dim).to(device)
    qf2 = SoftQNetwork(env, args.hidden_dim).to(device)
    qf1_target = SoftQNetwork(env, args.hidden_dim).to(device)
    qf2_target = SoftQNetwork(env, args.hidden_dim).to(device)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    # fused=True: one Adam kernel per step over all of an optimizer's parameters, not a loop of small ops per tensor
    q_optimizer = optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr, fused=True)
    # the actor loss trains the policy; the ELBO alone trains the decoder (--actor-trains-decoders, CLAS's paper
    # Method: the actor loss trains it too, through the decoded actions)
    decoders = list(model.decoder.parameters()) if args.actor_trains_decoders else []
    actor_optimizer = optim.Adam(list(policy.parameters()) + decoders, lr=args.policy_lr, fused=True)
    model_optimizer = optim.Adam(list(model.parameters()), lr=args.model_lr, fused=True)

    # Automatic temperature tuning (Haarnoja et al. 2018, Sec. 5): keep the latent policy's KL to the prior near
    # target_kl nats per latent entry (--latent-regularizer entropy: its entropy near -dim(v)). target_bonus: the
    # target of the policy's bonus in the soft value, -KL (or the entropy)
    log_alpha = a_optimizer = None
    if args.autotune:
        target_bonus = -float(latent_dim)  # SAC's target entropy
        if args.latent_regularizer == "prior":  # the target of KL(pi || p) is target_kl nats per latent entry
            target_bonus = args.target_kl * target_bonus
        log_alpha = torch.zeros(1, requires_grad=True, device=device)
        a_optimizer = optim.Adam([log_alpha], lr=args.q_lr, fused=True)
    kl_to = model.prior_kl if args.latent_regularizer == "prior" else None  # what the temperature weighs, see Args

    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)  # stores u, not v: latent actions would go stale

    # what a checkpoint holds besides the step, the RNGs and the buffer; --resume loads them in place
    parts = {
        "policy": policy,
        "model": model,
        "qf1": qf1,
        "qf2": qf2,
        "qf1_target": qf1_target,
        "qf2_target": qf2_target,
        "actor_optimizer": actor_optimizer,
        "q_optimizer": q_optimizer,
        "model_optimizer": model_optimizer,
        "a_optimizer": a_optimizer,
        "log_alpha": log_alpha,
    }
    # global_step: environment steps taken, in all environments together; episodes: each environment's own count
    global_step, episodes, run_name = restore(checkpoint, parts, rb, args)
    # a tensor: the update never waits on the device
    alpha = log_alpha.exp().detach() if args.autotune else torch.full((1,), args.alpha, device=device)

    # From here on the run directory exists; INCOMPLETE marks it until the run finishes.
    run = Run(args, ALGORITHM, CHECKPOINT_FORMAT, run_name, resumed_at=None if checkpoint is None else global_step)
    writer = run.writer
    eval_env = None
    if args.eval_frequency > 0:
        eval_env = make_env(args.env, args.seed, args.capture_video, os.path.join(run.dir, "videos"), args.max_episode_steps)
    eval_policy = mean_latent_policy(policy, model, device)

    # TRY NOT TO MODIFY: start the game
    # environment k's j-th episode is episode j * N + k of the run: seeded, so reproducible after a resume
    seeds = lambda: [episode_seed(args.seed, 0, j * args.num_envs + k) for k, j in enumerate(episodes)]  # noqa: E731
    obs, _ = vec_env.reset(seed=seeds())
    if checkpoint is not None:
        set_rng_state(checkpoint["rng"], vec_env)  # last: everything above drew from freshly seeded RNGs
    start_step, start_time, last_return = global_step, time.time(), float("nan")
    progress = tqdm(total=args.total_timesteps, initial=global_step, desc=run_name, dynamic_ncols=True)
    # global_step counts this iteration's steps too: one in each of the N environments
    for global_step in range(global_step + args.num_envs, args.total_timesteps + 1, args.num_envs):
        # ALGO LOGIC: put action logic here
        if global_step <= args.warmup_steps:  # warm-up: uniform actions, the latent model learns from them
            actions = vec_env.action_space.sample()
        else:  # sample v from the latent policy, decode it to u
            with torch.no_grad():
                _, actions = act(policy, model, torch.as_tensor(obs, dtype=torch.float32, device=device))
            actions = actions.cpu().numpy()

        # TRY NOT TO MODIFY: execute the game and log data.
        next_obs, rewards, terminations, truncations, infos = vec_env.step(actions)

        # No autoreset: on truncation `next_obs` is the true last observation, and we reset below
        # ourselves, so no transition pairs a final observation with a reset one. (gymnasium 1.x's
        # default NEXT_STEP autoreset, CleanRL's setting, returns the reset observation at the step
        # after a done, and that transition would have to be skipped.)
        # Only `termination` stops the bootstrap: a time limit is not a terminal state.
        rb.add(obs, next_obs, actions, rewards, terminations)

        # TRY NOT TO MODIFY: CRUCIAL step easy to overlook
        obs = next_obs

        dones = terminations | truncations
        if dones.any():
            for k in np.flatnonzero(dones):
                last_return = float(infos["episode"]["r"][k])
                writer.add_scalar("charts/episodic_return", last_return, global_step)
                writer.add_scalar("charts/episodic_length", int(infos["episode"]["l"][k]), global_step)
                episodes[k] += 1
            obs, _ = vec_env.reset(seed=seeds(), options={"reset_mask": dones})  # the others keep their obs

        # ALGO LOGIC: training: --gradient-steps updates after every --train-frequency-th step, those of this
        # iteration's N steps in order. The latent action model trains at every update, warm-up included,
        # once the buffer holds a batch.
        for step, update_step in scheduled_updates(
            global_step - args.num_envs + 1, global_step, args.train_frequency, args.gradient_steps
        ):
            if not rb.full and rb.size - (global_step - step) < args.batch_size:  # the size after step's row
                continue
            data = rb.sample(args.batch_size)
            # ELBO, paper eq. (elbo_posg): E_q[log p(u | o, v)] - KL(q(v | o, u) || p(v | o))
            reconstruction, kl, decoded, v = model.elbo_terms(data.observations, data.actions)
            model_loss = elbo_loss(reconstruction, kl, args.kl_weight)
            if model.dynamics is not None:  # LASER's latent dynamics consistency: (o, v) must predict o'
                dynamics_loss = F.mse_loss(model.predict_next_obs(data.observations, v), data.next_observations)
                model_loss = model_loss + args.dynamics_weight * dynamics_loss

            model_optimizer.zero_grad()
            model_loss.backward()
            model_optimizer.step()

            if update_step % 100 == 0:  # .item() waits for the device: only here
                writer.add_scalar("losses/elbo", (reconstruction - kl).mean().item(), step)
                writer.add_scalar("losses/reconstruction", -reconstruction.mean().item(), step)  # negative log-likelihood
                writer.add_scalar("losses/reconstruction_mse", F.mse_loss(decoded, data.actions).item(), step)
                writer.add_scalar("losses/kl", kl.mean().item(), step)
                for name, value in latent_diagnostics(policy, model, rb, episode_seed(args.seed, 3, step)).items():
                    writer.add_scalar(f"diagnostics/{name}", value, step)
                if model.dynamics is not None:
                    writer.add_scalar("losses/dynamics", dynamics_loss.item(), step)

            # SAC in latent space, after the warm-up. `rb.size` above: after a resume without the buffer, refill first.
            if step <= args.warmup_steps:
                continue
            with torch.no_grad():
                # the soft value's bonus: -KL(pi || p) to the prior (--latent-regularizer entropy: the entropy)
                next_latents, next_regularizer, _ = policy.get_action(data.next_observations, kl_to=kl_to)
                next_state_actions = model.decode_mean(data.next_observations, next_latents)
                qf1_next_target = qf1_target(data.next_observations, next_state_actions)
                qf2_next_target = qf2_target(data.next_observations, next_state_actions)
                # soft Bellman backup (Haarnoja et al. 2018, eq. 3): the latent policy's regularizer at its temperature
                next_q_value = soft_bellman_target(
                    data.rewards, data.terminations, qf1_next_target, qf2_next_target, next_regularizer, alpha, args.gamma
                )

            qf1_a_values = qf1(data.observations, data.actions).view(-1)
            qf2_a_values = qf2(data.observations, data.actions).view(-1)
            qf1_loss, qf2_loss = critic_losses(qf1_a_values, qf2_a_values, next_q_value)
            qf_loss = qf1_loss + qf2_loss

            # optimize the model
            q_optimizer.zero_grad()
            qf_loss.backward()
            q_optimizer.step()

            if update_step % args.policy_frequency == 0:  # TD3-style delayed update
                # frozen critics: the actor loss needs dQ/da only, so its backward skips the critics' weight gradients
                qf1.requires_grad_(False)
                qf2.requires_grad_(False)
                # decoder frozen by default (--actor-trains-decoders, CLAS's paper's, trains it); dQ/dv still flows through
                model.decoder.requires_grad_(args.actor_trains_decoders)
                for _ in range(args.policy_frequency):  # compensate for the delay: as many actor updates as steps
                    # the KL to the prior, as SPiRL: stay near where the decoder was trained (or log pi, see Args)
                    latents, regularizer, _ = policy.get_action(data.observations, kl_to=kl_to)
                    pi = model.decode_mean(data.observations, latents)  # differentiable in v (and the flag's decoder)
                    qf1_pi = qf1(data.observations, pi)
                    qf2_pi = qf2(data.observations, pi)
                    # policy loss: E[alpha * KL(pi || p) - Q(o, decode(o, v))] (Haarnoja et al. 2018, eq. 7)
                    actor_loss = policy_loss(regularizer, qf1_pi, qf2_pi, alpha)

                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    actor_optimizer.step()

                    if args.autotune:
                        # temperature loss (Haarnoja et al. 2018, eq. 18), on the actor step's
                        # regularizer (the pre-step actor's, as SB3), not on a second forward pass as CleanRL
                        alpha_loss = temperature_loss(log_alpha, regularizer, target_bonus)

                        a_optimizer.zero_grad()
                        alpha_loss.backward()
                        a_optimizer.step()
                        alpha = log_alpha.exp().detach()
                qf1.requires_grad_(True)
                qf2.requires_grad_(True)
                model.decoder.requires_grad_(True)

            # update the target networks: Polyak averaging, target <- tau * online + (1 - tau) * target
            if update_step % args.target_network_frequency == 0:
                polyak_update(qf1, qf1_target, args.tau)
                polyak_update(qf2, qf2_target, args.tau)

            if update_step % 100 == 0:  # .item() waits for the device: only here
                writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), step)
                writer.add_scalar("losses/qf2_values", qf2_a_values.mean().item(), step)
                writer.add_scalar("losses/qf1_loss", qf1_loss.item(), step)
                writer.add_scalar("losses/qf2_loss", qf2_loss.item(), step)
                writer.add_scalar("losses/qf_loss", qf_loss.item() / 2.0, step)  # mean of the two, as CleanRL
                writer.add_scalar("losses/alpha", alpha.item(), step)
                if update_step % args.policy_frequency == 0:  # the actor was updated at this very step
                    writer.add_scalar("losses/actor_loss", actor_loss.item(), step)
                    if args.autotune:
                        writer.add_scalar("losses/alpha_loss", alpha_loss.item(), step)
        if global_step % 100 < args.num_envs:  # the first iteration at or after each multiple of 100
            sps = int((global_step - start_step) / (time.time() - start_time))
            writer.add_scalar("charts/SPS", sps, global_step)
            progress.set_postfix(SPS=sps, episodic_return=f"{last_return:.1f}", refresh=False)

        if eval_env is not None and global_step % args.eval_frequency < args.num_envs:
            eval_return, success_rate = evaluate(
                eval_policy, eval_env, args.eval_episodes, args.seed, video_name=f"eval-step-{global_step}"
            )
            writer.add_scalar("eval/episodic_return", eval_return, global_step)
            if success_rate is not None:
                writer.add_scalar("eval/success_rate", success_rate, global_step)

        run.save(global_step, episodes, dones, parts, rb, vec_env)  # with --save-model, see Run.save
        progress.update(args.num_envs)

    progress.close()
    run.finish(vec_env, env, eval_env)
    return run.dir


if __name__ == "__main__":
    main(tyro.cli(Args, description=__doc__))
