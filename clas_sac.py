"""CLAS: decentralized agents acting in a learned central latent action space, trained with SAC.

"CLAS: Coordinating Multi-Robot Manipulation with Central Latent Action Spaces" (Aljalbout, Karl, van der Smagt,
L4DC 2023), Method. A conditional VAE, the latent action model, is trained on replay data with the ELBO (paper
eq. elbo_posg)

    E_q[log p_theta(u | o, v)] - KL(q_phi(v | o, u) || p_psi(v | o))

with an encoder over every agent's observation and action, one decoder per agent and an observation-conditioned
prior. Under partial observability (default) v = [v_1, ..., v_N, v_c]: decoder i is p(u_i | o_i, o_c, v_i, v_c),
agent i's policy pi_i(v_i | o_i), and all agents share the central pi_c(v_c | o_c); with `--observability full`
v = v_c and one pi(v | o). The first `--warmup-steps` steps take uniform random actions and train only the
latent model; then SAC trains the latent policies against a central twin critic Q(o, u) on the decoded actions.
The buffer stores u, never v. While exploring, every agent's copy of pi_c draws from one identically seeded
stream (`SharedNoise`), so their v_c agree without communication.

Four defaults depart from the paper (docs/algorithms.md, "CLAS"; measured on dual-arm-peg-in-hole, README): the
latent policies are regularized towards the prior (KL(pi_k || p_k), as SPiRL) instead of SAC's entropy bonus, the
ELBO alone trains the decoders, the warm-up is 20k steps instead of 100k, and each v_i has at most 3 entries instead
of u_i's; `--latent-regularizer entropy --actor-trains-decoders --warmup-steps 100000 --latent-agent-dim 7` is the
paper's behaviour on the Panda tasks (7 joints per arm).

    python clas_sac.py --env four-arm-lift --seed 1
    python clas_sac.py --env dual-arm-lift --observability full

The SAC skeleton is sac_single.py's, line for line: `diff sac_single.py clas_sac.py` shows the method.
"""

import os
import random
import time
import warnings
from dataclasses import asdict, dataclass
from typing import Literal, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import envs  # registers the project's tasks (envs.TASK_IDS) as gymnasium ids

ALGORITHM = "clas_sac"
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
    """the task: one of envs.TASK_IDS (a multi-agent task: its layout gives o_i, o_c and u_i)"""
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
    batch_size: int = 256
    """the batch size of samples from the replay memory (Haarnoja et al. 2018, Table 1)"""
    warmup_steps: int = 20_000
    """uniformly random actions for this many steps, training only the latent action model (the paper: 100k, which
    delays CLAS's SAC by 80k steps against the baselines for no gain on dual-arm-peg-in-hole: README)"""
    policy_lr: float = 3e-4
    """the learning rate of the policy network optimizer (Haarnoja et al. 2018, Table 1)"""
    q_lr: float = 3e-4
    """the learning rate of the Q network and temperature optimizers (Haarnoja et al. 2018, Table 1; CleanRL uses 1e-3)"""
    train_frequency: int = 1
    """gradient updates after every this many environment steps (SB3's train_freq; the robosuite benchmark: 5 with
    --gradient-steps 2)"""
    gradient_steps: int = 1
    """gradient updates after every --train-frequency environment steps (SB3's gradient_steps)"""
    policy_frequency: int = 2
    """the frequency of training policy, in gradient updates (delayed, then that many updates at once: CleanRL's default)"""
    target_network_frequency: int = 1
    """the frequency of updates for the target networks, in gradient updates (Haarnoja et al. 2018, Table 1)"""
    alpha: float = 0.2
    """entropy regularization coefficient (used only without --autotune)"""
    autotune: bool = True
    """automatic tuning of the entropy coefficients, one per policy, target entropy -dim(v_k) (Haarnoja et al. 2018, Sec. 5)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of policies, critics and prior (the paper: two hidden layers)"""
    eval_frequency: int = 10_000
    """evaluate the mean action every this many steps (0: never)"""
    eval_episodes: int = 10
    """episodes per evaluation (the paper: 10)"""
    num_envs: int = 1
    """parallel training environments (N > 1: one subprocess each); each iteration takes N steps, then their updates"""

    # CLAS: the latent action model
    observability: Literal["partial", "full"] = "partial"
    """partial: v = [v_1..v_N, v_c], pi_i(v_i | o_i) and a shared pi_c(v_c | o_c); full: v = v_c, one pi(v | o)"""
    latent_agent_dim: int | None = 3
    """size of each agent's latent v_i (partial only), at most that agent's action size; None: the action size, as the
    paper (7 on the Panda tasks), which a long warm-up's uniform actions need; after the short one 3 learned better"""
    latent_shared_dim: int | None = None
    """size of the central latent v_c; None: 6 under partial observability (the paper's example: a wrench on the object), the
    joint action size under full"""
    model_hidden_dim: int = 256
    """units in each of the three hidden layers of encoder and decoders (the paper: three hidden layers)"""
    model_lr: float = 3e-4
    """the learning rate of the latent action model (encoder, decoders, prior)"""
    kl_weight: float = 1.0
    """weight of the KL term of the ELBO (1: the paper's ELBO)"""
    decoder_std: float | None = 0.1
    """fixed std of each decoder's pre-tanh Gaussian (None: learned). Learned, it collapses on the warm-up's uniform actions
    (KL -> 0, v ignored; docs/algorithms.md)"""
    latent_regularizer: Literal["entropy", "prior"] = "prior"
    """what the temperature weighs in the latent policies' loss: "prior", KL(pi_k(. | o_k) || p_k(. | o_k)) in closed form, the
    KL to the latent model's prior (SPiRL), or "entropy", log pi, SAC's own bonus (the paper's; it does not learn the toy
    task: README)"""
    target_kl: float = 0.5
    """with --latent-regularizer prior: the temperature's target for KL(pi_k || p_k), nats per latent dimension"""
    actor_trains_decoders: bool = False
    """whether the actor loss also trains the decoders, through the decoded action (the paper's: "the policy updates also
    affect the decoder"; on dual-arm-peg-in-hole it wiped out the latent model, README); off, the ELBO alone trains them"""
    mask_shared_latent: bool = False
    """replace v_c with zeros when acting in evaluations (the paper's masking ablation); training is unchanged"""
    save_latents: bool = False
    """write the first evaluation episode's observations, latent and decoded actions to `{run_dir}/latents/step_{N}.npz`"""


# Flags that may differ between a run and its resumption: they do not change the numbers.
RESUME_MAY_CHANGE = {
    "exp_name",
    "cuda",
    "torch_threads",
    "track",
    "wandb_project_name",
    "wandb_entity",
    "capture_video",
    "runs_dir",
    "save_model",
    "save_interval",
    "save_buffer",
    "resume",
    "total_timesteps",
    "save_latents",
}


def make_env(env_id, seed, capture_video=False, video_folder=None, max_episode_steps=None):
    """One environment with episode statistics (make_vec_env wraps it for training).

    With `capture_video` the env renders rgb_array frames and is wrapped (outermost) in
    RecordVideo, which `evaluate` starts and stops; if rendering or moviepy is unavailable,
    it warns once and returns the env without video rather than failing mid-run.
    """
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    if capture_video:
        env = None
        try:
            env = gym.wrappers.RecordEpisodeStatistics(gym.make(env_id, render_mode="rgb_array", **kwargs))
            env.reset(seed=seed)
            frame = env.render()  # fail now, not at the first evaluation
            if not isinstance(frame, np.ndarray):
                raise RuntimeError(f"render() returned {type(frame).__name__}, not an rgb_array frame")
            env = gym.wrappers.RecordVideo(env, video_folder, episode_trigger=lambda episode: False)
            env.action_space.seed(seed)
            return env
        except Exception as error:
            warnings.warn(
                f"--capture-video: cannot record videos of {env_id} ({type(error).__name__}: "
                f"{error}); continuing without video"
            )
            if env is not None:
                env.close()
    env = gym.wrappers.RecordEpisodeStatistics(gym.make(env_id, **kwargs))
    env.action_space.seed(seed)
    return env


def make_vec_env(env, env_id, num_envs, seed, max_episode_steps=None):
    """The training environments: `env` itself for one (SyncVectorEnv, in this process), else
    `num_envs` new ones, one subprocess each (AsyncVectorEnv). No autoreset: the loop resets each
    environment itself, with its own episode seeds."""
    mode = gym.vector.AutoresetMode.DISABLED
    if num_envs == 1:
        vec_env = gym.vector.SyncVectorEnv([lambda: env], autoreset_mode=mode)
    else:
        env_fn = lambda: make_env(env_id, seed, max_episode_steps=max_episode_steps)  # noqa: E731
        vec_env = gym.vector.AsyncVectorEnv([env_fn] * num_envs, autoreset_mode=mode)
    vec_env.action_space.seed(seed)
    return vec_env


def scheduled_updates(first_step, last_step, train_frequency, gradient_steps):
    """The gradient updates due after environment steps first_step..last_step, as (step, update number) pairs:
    `gradient_steps` updates after every `train_frequency`-th step (SB3's train_freq and gradient_steps).
    Updates are numbered from 1 as if the schedule ran from step 0, so update n follows step n at F = G = 1;
    --policy-frequency and --target-network-frequency count these numbers."""
    return [
        (step, (step // train_frequency - 1) * gradient_steps + g)
        for step in range(first_step, last_step + 1)
        if step % train_frequency == 0
        for g in range(1, gradient_steps + 1)
    ]


def episode_seed(seed, stream, episode):
    """Reset seed of one episode: a hash of (run seed, stream: 0 train / 1 eval / 2 shared noise / 3 diagnostics, index)."""
    return int(np.random.SeedSequence([seed, stream, episode]).generate_state(1)[0])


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
    """One latent policy pi_k(v_k | o_k): a tanh-Gaussian over (-1, 1)^dim(v_k), the latent's range."""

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

    def get_action(self, x, generator=None):
        """(sampled latent action, its log-probability, mean latent action); the sample is reparameterised.
        `generator`: the random stream of the noise (SharedNoise for pi_c), torch's global one if None."""
        return self.sample(*self(x), generator)

    def sample(self, mean, log_std, generator=None):
        """get_action from the pre-tanh mean and log-std (`forward`'s output)."""
        std = log_std.exp()
        x_t = mean + std * torch.randn(mean.shape, generator=generator, device=mean.device)  # reparameterization
        y_t = torch.tanh(x_t)
        # change of variables through tanh (Haarnoja et al. 2018, Appendix C)
        # validate_args=False: the checks would read the arguments back from the device, a sync per call
        log_prob = torch.distributions.Normal(mean, std, validate_args=False).log_prob(x_t) - torch.log(1 - y_t.pow(2) + 1e-6)
        log_prob = log_prob.sum(1, keepdim=True)
        return y_t, log_prob, torch.tanh(mean)


class Policy(nn.Module):
    """The agents' latent policies, one Actor per latent part (paper fig. policygm).

    Partial observability: pi_i(v_i | o_i) for each agent i, then the central pi_c(v_c | o_c);
    full observability: one pi(v | o). `get_action` returns the latent actions concatenated in
    the latent's order and one log-probability per policy, (batch, n_policies).
    """

    def __init__(self, latent, hidden_dim=256):
        super().__init__()
        self.latent = latent
        self.actors = nn.ModuleList(
            Actor(len(obs), size, hidden_dim) for obs, size in zip(latent.policy_obs, latent.policy_sizes)
        )

    def get_action(self, obs, shared_noise=None, kl_to=None):
        """`shared_noise`: the generator all agents' copies of pi_c draw from while acting (SharedNoise).
        `kl_to` (LatentActionModel.prior_kl): return each policy's KL(pi_k || p_k) in place of its log-probability."""
        mean, log_std = self.gaussians(obs)  # one forward pass of the policies serves the sample and the KL
        sizes = self.latent.policy_sizes
        samples, log_probs, means = [], [], []
        for k, (actor, mean_k, log_std_k) in enumerate(zip(self.actors, mean.split(sizes, 1), log_std.split(sizes, 1))):
            generator = shared_noise if k == self.latent.shared_policy else None
            v, log_prob, tanh_mean = actor.sample(mean_k, log_std_k, generator)
            samples.append(v)
            log_probs.append(log_prob)
            means.append(tanh_mean)
        log_probs = torch.cat(log_probs, 1) if kl_to is None else kl_to(obs, mean, log_std)
        return torch.cat(samples, 1), log_probs, torch.cat(means, 1)

    def get_mean_action(self, obs):
        """The mean latent action of every policy, drawing no noise from any random stream."""
        return torch.cat([torch.tanh(actor(obs[:, index])[0]) for actor, index in zip(self.actors, self.latent.policy_obs)], 1)

    def gaussians(self, obs):
        """Pre-tanh mean and log-std of every policy, concatenated in the latent's order."""
        parts = [actor(obs[:, index]) for actor, index in zip(self.actors, self.latent.policy_obs)]
        return torch.cat([m for m, _ in parts], 1), torch.cat([s for _, s in parts], 1)


class SharedNoise:
    """The random stream every agent's copy of pi_c samples from while exploring: a generator seeded
    alike in all agents, so that their draws of v_c agree without communication."""

    def __init__(self, seed, device="cpu"):
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)


# CLAS: the latent action model (paper Method, "Central Latent Action Spaces")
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


class LatentLayout:
    """Which observation entries and latent entries each policy, prior factor and decoder reads.

    Latent order: [v_1, ..., v_N, v_c] (partial) or [v_c] (full). Built from the task's layout
    (envs.Layout), so nothing here knows a task's dimensions. The index tensors live on `device`:
    a host index into a device tensor would be copied there at every call, a sync.
    """

    def __init__(self, layout, observability, latent_agent_dim=Args.latent_agent_dim, latent_shared_dim=None, device="cpu"):
        obs_i = [torch.arange(a.obs.start, a.obs.stop, device=device) for a in layout.agents]
        obs_c = torch.arange(layout.shared_obs.start, layout.shared_obs.stop, device=device)
        obs_all = torch.arange(0, layout.shared_obs.stop, device=device)
        self.act_slices = [a.act for a in layout.agents]
        act_sizes = [a.act.stop - a.act.start for a in layout.agents]
        if observability == "partial":
            agent_sizes = [size if latent_agent_dim is None else min(latent_agent_dim, size) for size in act_sizes]
            shared_size = latent_shared_dim or 6
            self.policy_obs = obs_i + [obs_c]  # pi_i(v_i | o_i), then pi_c(v_c | o_c); the prior likewise
            self.policy_sizes = agent_sizes + [shared_size]
            starts = np.cumsum([0] + self.policy_sizes)
            lat_c = torch.arange(starts[-2], starts[-1], device=device)
            self.decoder_obs = [torch.cat([o, obs_c]) for o in obs_i]  # decoder i: (o_i, o_c, v_i, v_c)
            self.decoder_latent = [
                torch.cat([torch.arange(starts[i], starts[i + 1], device=device), lat_c]) for i in range(len(obs_i))
            ]
        else:
            shared_size = latent_shared_dim or sum(act_sizes)
            self.policy_obs, self.policy_sizes = [obs_all], [shared_size]  # pi(v | o)
            self.decoder_obs = [obs_all] * len(obs_i)  # decoder i: (o, v)
            self.decoder_latent = [torch.arange(shared_size, device=device)] * len(obs_i)
            lat_c = torch.arange(shared_size, device=device)
        self.shared_policy = len(self.policy_sizes) - 1  # index of pi_c among the policies
        self.shared_latent = lat_c  # v_c's entries of v, zeroed by --mask-shared-latent
        self.latent_dim = sum(self.policy_sizes)


class LatentActionModel(nn.Module):
    """Conditional VAE over the joint action u given the observation o (paper eq. elbo_posg).

    encoder q_phi(v | o, u): all observations and all actions, three hidden layers;
    decoders p_theta_i(u_i | ...): one per agent, inputs as LatentLayout, three hidden layers;
    prior p_psi(v | o): one factor per policy, on that policy's observation, two hidden layers.
    """

    def __init__(self, latent, obs_dim, act_dim, hidden_dim=256, prior_hidden_dim=256, decoder_std=None):
        super().__init__()
        self.latent = latent
        self.decoder_log_std = None if decoder_std is None else float(np.log(decoder_std))
        self.encoder = GaussianMLP(obs_dim + act_dim, latent.latent_dim, hidden_dim, 3)
        self.decoders = nn.ModuleList(
            GaussianMLP(len(o) + len(v), s.stop - s.start, hidden_dim, 3)
            for o, v, s in zip(latent.decoder_obs, latent.decoder_latent, latent.act_slices)
        )
        self.priors = nn.ModuleList(
            GaussianMLP(len(o), size, prior_hidden_dim, 2) for o, size in zip(latent.policy_obs, latent.policy_sizes)
        )

    def decode(self, obs, v):
        """Pre-tanh mean and log-std of the joint action u, agents' parts in action order."""
        parts = [
            decoder(torch.cat([obs[:, o], v[:, lat]], 1))
            for decoder, o, lat in zip(self.decoders, self.latent.decoder_obs, self.latent.decoder_latent)
        ]
        mean, log_std = torch.cat([m for m, _ in parts], 1), torch.cat([s for _, s in parts], 1)
        if self.decoder_log_std is not None:  # --decoder-std: a fixed likelihood width, see Args
            log_std = torch.full_like(mean, self.decoder_log_std)
        return mean, log_std

    def decode_mean(self, obs, v):
        """The action executed for latent action v: each decoder's mean action."""
        return torch.tanh(self.decode(obs, v)[0])

    def prior(self, obs):
        parts = [prior(obs[:, o]) for prior, o in zip(self.priors, self.latent.policy_obs)]
        return torch.cat([m for m, _ in parts], 1), torch.cat([s for _, s in parts], 1)

    def prior_kl(self, obs, mean, log_std):
        """KL(pi_k(. | o_k) || p_k(. | o_k)) of each policy, (batch, n_policies), for policies given by their
        pre-tanh `mean`, `log_std` (Policy.gaussians): the latent policies' regularizer, --latent-regularizer prior.
        In closed form, not log pi(v) - log p(v) at a sample: that needs atanh(v), clamped where tanh saturates,
        and the clamp leaves a saturated policy without the gradient back to the prior. Differentiable in the
        policy, not in the prior, which the ELBO alone trains."""
        with torch.no_grad():
            mean_p, log_std_p = self.prior(obs)
        starts = np.cumsum([0] + self.latent.policy_sizes)
        return torch.stack(
            [
                gaussian_kl(mean[:, a:b], log_std[:, a:b], mean_p[:, a:b], log_std_p[:, a:b])
                for a, b in zip(starts[:-1], starts[1:])
            ],
            1,
        )

    def elbo_terms(self, obs, actions):
        """Per sample: reconstruction log-likelihood E_q[log p(u | o, v)] (one reparameterised sample),
        KL(q(v | o, u) || p(v | o)) in closed form, and the decoded mean action."""
        mean_q, log_std_q = self.encoder(torch.cat([obs, actions], 1))
        v = torch.tanh(mean_q + log_std_q.exp() * torch.randn_like(mean_q))
        mean_u, log_std_u = self.decode(obs, v)
        reconstruction = tanh_gaussian_log_prob(actions, mean_u, log_std_u)
        kl = gaussian_kl(mean_q, log_std_q, *self.prior(obs))
        return reconstruction, kl, torch.tanh(mean_u)


class ReplayBufferSamples(NamedTuple):
    observations: torch.Tensor
    actions: torch.Tensor
    next_observations: torch.Tensor
    terminations: torch.Tensor
    rewards: torch.Tensor


class ReplayBuffer:
    """FIFO of transitions, kept as tensors on `device` so that sampling copies nothing from the host."""

    def __init__(self, buffer_size, obs_dim, act_dim, device):
        self.buffer_size, self.device = buffer_size, device
        self.observations = torch.zeros((buffer_size, obs_dim), dtype=torch.float32, device=device)
        self.next_observations = torch.zeros((buffer_size, obs_dim), dtype=torch.float32, device=device)
        self.actions = torch.zeros((buffer_size, act_dim), dtype=torch.float32, device=device)
        self.rewards = torch.zeros((buffer_size, 1), dtype=torch.float32, device=device)
        # 1 only for a true terminal state; a time-limit truncation stores 0 and is bootstrapped through
        self.terminations = torch.zeros((buffer_size, 1), dtype=torch.float32, device=device)
        self.pos, self.full = 0, False

    @property
    def size(self):
        return self.buffer_size if self.full else self.pos

    def add(self, obs, next_obs, actions, rewards, terminations):
        """One transition per environment: row k of every argument is environment k's."""
        n = len(rewards)
        idx = torch.arange(self.pos, self.pos + n, device=self.device) % self.buffer_size
        self.observations[idx] = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        self.next_observations[idx] = torch.as_tensor(next_obs, dtype=torch.float32, device=self.device)
        self.actions[idx] = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        self.rewards[idx] = torch.as_tensor(rewards, dtype=torch.float32, device=self.device).view(-1, 1)
        self.terminations[idx] = torch.as_tensor(terminations, dtype=torch.float32, device=self.device).view(-1, 1)
        self.full = self.full or self.pos + n >= self.buffer_size
        self.pos = (self.pos + n) % self.buffer_size

    def sample(self, batch_size):
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)  # with replacement, as SB3/CleanRL
        return ReplayBufferSamples(
            self.observations[idx], self.actions[idx], self.next_observations[idx], self.terminations[idx], self.rewards[idx]
        )

    def state_dict(self):
        # clone: torch.save writes a slice's whole storage, all buffer_size rows (0.55 GB on a peg-in-hole run), not n
        n = self.size
        return {
            "pos": self.pos,
            "full": self.full,
            "observations": self.observations[:n].cpu().clone(),
            "next_observations": self.next_observations[:n].cpu().clone(),
            "actions": self.actions[:n].cpu().clone(),
            "rewards": self.rewards[:n].cpu().clone(),
            "terminations": self.terminations[:n].cpu().clone(),
        }

    def load_state_dict(self, state):
        n = state["observations"].shape[0]
        for name in ("observations", "next_observations", "actions", "rewards", "terminations"):
            getattr(self, name)[:n] = state[name].to(self.device)
        self.pos, self.full = state["pos"], state["full"]


# Losses, as the loop below calls them (Haarnoja et al. 2018); tests/test_losses.py checks each on known numbers.
def soft_bellman_target(rewards, terminations, next_q1, next_q2, next_log_pi, alpha, gamma):
    """r + gamma * (1 - terminated) * (min(Q1', Q2') - sum_k alpha_k * log pi_k(v'_k | .)), (batch,): the soft Bellman
    backup (eq. 3) of the central critic, with every latent policy's log-prob (or its KL to the prior) at its own
    temperature (next_log_pi: (batch, n_policies)) and the smaller of the twin target critics against
    overestimation; a truncated episode bootstraps."""
    min_qf_next_target = torch.min(next_q1, next_q2) - (alpha * next_log_pi).sum(1, keepdim=True)
    return rewards.flatten() + (1 - terminations.flatten()) * gamma * min_qf_next_target.view(-1)


def critic_losses(q1, q2, target):
    """Each twin critic's mean squared error to the soft Bellman target."""
    return F.mse_loss(q1, target), F.mse_loss(q2, target)


def policy_loss(log_pi, q1_pi, q2_pi, alpha):
    """E[sum_k alpha_k * log pi_k(v_k | .) - min(Q1, Q2)(o, u)] (eq. 7), at v ~ pi(. | o) reparameterised, u its
    decoded action."""
    return ((alpha * log_pi).sum(1, keepdim=True) - torch.min(q1_pi, q2_pi)).mean()


def temperature_loss(log_alpha, log_pi, target_entropy):
    """sum_i -alpha_i * E[log pi_i + target entropy_i] (eq. 18, one per policy): descending it raises alpha_i while
    policy i's entropy is below its target."""
    return (-log_alpha.exp() * (log_pi.detach() + target_entropy)).mean(0).sum()


def polyak_update(online, target, tau):
    """target <- tau * online + (1 - tau) * target, parameter by parameter (Polyak averaging)."""
    with torch.no_grad():
        for param, target_param in zip(online.parameters(), target.parameters()):
            target_param.lerp_(param, tau)


def elbo_loss(reconstruction, kl, kl_weight):
    """The negative ELBO (paper eq. elbo_posg), batch mean: "
    "-(E_q[log p(u | o, v)] - kl_weight * KL(q(v | o, u) || p(v | o)))."""
    return -(reconstruction - kl_weight * kl).mean()


def buffer_rows(rb, n, newest):
    """Indices of the buffer's `n` newest (or oldest) rows, oldest first."""
    n = min(n, rb.size)
    start = (rb.pos - n) % rb.buffer_size if newest else (rb.pos if rb.full else 0)
    return (torch.arange(n, device=rb.device) + start) % rb.buffer_size


def latent_diagnostics(policy, model, rb, seed, n_obs=64, n_samples=16, n_rows=1024, eps=1e-3):
    """What the latent space does to exploration and control (TensorBoard `diagnostics/*`), from fixed
    buffer rows and a random stream of its own seeded by `seed`: training draws the same numbers with or
    without it, and a resumed run logs the same diagnostics.
    - entropy_policy{k}: each latent policy's entropy, -E[log pi_k(v_k | o_k)] (one sample per observation)
    - action_spread: std of the decoded action u over latent samples at one observation, mean over action
      entries and the newest n_obs observations: the width of exploration in action space
    - decoder_gain_policy, decoder_gain_posterior: ||du/dv_j|| (finite differences), mean over latent entries j
      and samples, at policy samples and at the encoder's posterior means of buffer transitions
    - saturated_fraction: share of the newest n_rows executed action entries with |u| > 0.95
    - reconstruction_mse_recent, reconstruction_mse_old: the decoders' error (posterior mean decoded) on the
      newest and the oldest n_rows transitions (the oldest: the warm-up's, until the buffer wraps)"""
    out, generator = {}, torch.Generator(device=rb.device).manual_seed(seed)
    with torch.no_grad():
        obs = rb.observations[buffer_rows(rb, n_obs, newest=True)].repeat_interleave(n_samples, 0)
        samples = []
        for k, (actor, index) in enumerate(zip(policy.actors, policy.latent.policy_obs)):
            mean, log_std = actor(obs[:, index])
            v_k = torch.tanh(mean + log_std.exp() * torch.randn(mean.shape, generator=generator, device=mean.device))
            out[f"entropy_policy{k}"] = -tanh_gaussian_log_prob(v_k, mean, log_std).mean().item()
            samples.append(v_k)
        v = torch.cat(samples, 1)
        u = model.decode_mean(obs, v)
        out["action_spread"] = u.view(-1, n_samples, u.shape[1]).std(1).mean().item()

        def gain(obs, v):  # mean over j of ||u(v + eps e_j) - u(v)|| / eps
            dim = v.shape[1]
            shifted = v.unsqueeze(1) + eps * torch.eye(dim, device=v.device)  # (batch, dim, dim)
            u0 = model.decode_mean(obs, v)
            u1 = model.decode_mean(obs.repeat_interleave(dim, 0), shifted.reshape(-1, dim)).view(len(v), dim, -1)
            return ((u1 - u0.unsqueeze(1)).norm(dim=2) / eps).mean().item()

        out["decoder_gain_policy"] = gain(obs[:n_obs], v[:n_obs])
        rows = buffer_rows(rb, n_rows, newest=True)
        out["saturated_fraction"] = (rb.actions[rows].abs() > 0.95).float().mean().item()
        for name, newest in (("recent", True), ("old", False)):
            rows = buffer_rows(rb, n_rows, newest)
            obs_b, actions = rb.observations[rows], rb.actions[rows]
            posterior = torch.tanh(model.encoder(torch.cat([obs_b, actions], 1))[0])
            out[f"reconstruction_mse_{name}"] = F.mse_loss(model.decode_mean(obs_b, posterior), actions).item()
            if newest:
                out["decoder_gain_posterior"] = gain(obs_b[:n_obs], posterior[:n_obs])
    return out


def act(policy, model, obs, mask_shared_latent=False, shared_noise=None, deterministic=False):
    """Latent actions of all agents and their decoded joint action u, for a batch of observations.
    With `mask_shared_latent`, v_c is replaced by zeros before decoding (the paper's ablation)."""
    v = policy.get_mean_action(obs) if deterministic else policy.get_action(obs, shared_noise)[0]
    if mask_shared_latent:
        v = v.clone()
        v[:, model.latent.shared_latent] = 0.0
    return v, model.decode_mean(obs, v)


def evaluate(policy, model, env, num_episodes, seed, device, mask_shared_latent=False, video_name=None, record=False):
    """Mean return of the mean latent action over `num_episodes` seeded episodes, and the success rate
    (mean of info["success"] at each episode's last step; None if the env does not report it).
    The same episode seeds are used at every evaluation, so the curve compares like with like.
    With `record`, also the first episode's arrays: observations, latent actions, actions, rewards."""
    returns, successes, trace = [], [], None
    for episode in range(num_episodes):
        obs, info = env.reset(seed=episode_seed(seed, 1, episode))
        recording = video_name is not None and episode == 0 and isinstance(env, gym.wrappers.RecordVideo)
        if recording:
            env.start_recording(video_name)
        steps = {"obs": [], "latent": [], "action": [], "reward": []}
        episodic_return, done = 0.0, False
        while not done:
            with torch.no_grad():
                obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
                v, action = act(policy, model, obs_t, mask_shared_latent, deterministic=True)
            next_obs, reward, terminated, truncated, info = env.step(action[0].cpu().numpy())
            if record and episode == 0:
                for key, value in zip(steps, (obs, v[0].cpu().numpy(), action[0].cpu().numpy(), reward)):
                    steps[key].append(value)
            obs = next_obs
            episodic_return += float(reward)
            done = terminated or truncated
        if recording:
            env.stop_recording()
        if record and episode == 0:
            trace = {key: np.array(value) for key, value in steps.items()}
        returns.append(episodic_return)
        if "success" in info:
            successes.append(float(info["success"]))
    result = float(np.mean(returns)), (float(np.mean(successes)) if successes else None)
    return (*result, trace) if record else result


def deterministic_policy(checkpoint, env, device="cpu", mask_shared_latent=False):
    """The checkpoint's mean-action policy for evaluate.py: obs (numpy) -> (action, latent action v)."""
    args = checkpoint["args"]
    latent = LatentLayout(
        env.unwrapped.layout, args["observability"], args["latent_agent_dim"], args["latent_shared_dim"], device
    )
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    policy, model = (
        Policy(latent, args["hidden_dim"]).to(device),
        LatentActionModel(latent, obs_dim, act_dim, args["model_hidden_dim"], args["hidden_dim"], args["decoder_std"]).to(
            device
        ),
    )
    policy.load_state_dict(checkpoint["policy"])
    model.load_state_dict(checkpoint["model"])

    def step(obs):
        with torch.no_grad():
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
            v, action = act(policy, model, obs_t, mask_shared_latent, deterministic=True)
        return action[0].cpu().numpy(), v[0].cpu().numpy()

    step.shared_latent = latent.shared_latent.cpu().numpy()  # v_c's entries of v, for the latent analysis
    return step


def check_args(args):
    """Raise one ValueError for the first flag that cannot give a run, before anything is created."""
    if args.env not in envs.MULTI_AGENT_IDS:  # CLAS needs the agents' layout (o_i, o_c, u_i) of a project task
        raise ValueError(
            f"--env {args.env!r} has no multi-agent layout: "
            f"CLAS needs one of the project's tasks {', '.join(envs.MULTI_AGENT_IDS)}"
        )
    if args.total_timesteps <= 0:
        raise ValueError(f"--total-timesteps must be positive, got {args.total_timesteps}")
    if not 0 <= args.warmup_steps < args.total_timesteps:
        raise ValueError(
            f"--warmup-steps must be in [0, --total-timesteps={args.total_timesteps}), got {args.warmup_steps}: "
            "otherwise the policies would never be trained"
        )
    if args.batch_size <= 0:
        raise ValueError(f"--batch-size must be positive, got {args.batch_size}")
    if args.buffer_size < args.batch_size:
        raise ValueError(f"--buffer-size must be at least --batch-size={args.batch_size}, got {args.buffer_size}")
    for name in (
        "train_frequency",
        "gradient_steps",
        "policy_frequency",
        "target_network_frequency",
        "hidden_dim",
        "eval_episodes",
        "save_interval",
        "torch_threads",
        "num_envs",
        "model_hidden_dim",
        "latent_agent_dim",
        "latent_shared_dim",
        "decoder_std",
        "target_kl",
    ):
        if getattr(args, name) is not None and getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.total_timesteps % args.num_envs:
        raise ValueError(
            f"--total-timesteps={args.total_timesteps} must be a multiple of --num-envs={args.num_envs}: "
            "every iteration takes one step in each environment"
        )
    if args.eval_frequency < 0:
        raise ValueError(f"--eval-frequency must be >= 0 (0: no evaluation), got {args.eval_frequency}")
    if args.max_episode_steps is not None and args.max_episode_steps <= 0:
        raise ValueError(f"--max-episode-steps must be positive, got {args.max_episode_steps}")
    if not (0.0 <= args.gamma <= 1.0 and 0.0 < args.tau <= 1.0):
        raise ValueError(f"need 0 <= --gamma <= 1 and 0 < --tau <= 1, got gamma={args.gamma}, tau={args.tau}")
    if args.save_buffer and not args.save_model:
        raise ValueError("--save-buffer saves the buffer into checkpoints: it needs --save-model")
    if args.observability == "full" and args.latent_agent_dim != Args.latent_agent_dim:
        raise ValueError(
            f"--latent-agent-dim={args.latent_agent_dim} sizes v_i, which exists only with --observability partial"
        )
    if args.kl_weight < 0 or args.model_lr <= 0:
        raise ValueError(f"need --kl-weight >= 0 and --model-lr > 0, got {args.kl_weight}, {args.model_lr}")


def save_checkpoint(path, checkpoint):
    """Write atomically (temporary file, then rename): a run killed while saving leaves no corrupt checkpoint.
    Weights that are not finite are not saved (FloatingPointError), so the newest checkpoint is a good one."""
    for name, part in checkpoint.items():  # the networks' state dicts and the buffer: flat dicts of tensors
        if isinstance(part, dict):
            for key, value in part.items():
                if torch.is_tensor(value) and value.is_floating_point() and not torch.isfinite(value).all():
                    raise FloatingPointError(
                        f"{path} not saved: {name}.{key} holds values that are not finite (the run diverged)"
                    )
    os.makedirs(os.path.dirname(path), exist_ok=True)
    torch.save(checkpoint, path + ".tmp")
    os.replace(path + ".tmp", path)


class FiniteSummaryWriter(SummaryWriter):
    """A SummaryWriter that ends the run with one clear error when a loss or diagnostic it logs is not finite.
    Those values are read from the device for logging anyway: the check adds no read to the update step."""

    def add_scalar(self, tag, scalar_value, global_step=None, *args, **kwargs):
        if tag.startswith(("losses/", "diagnostics/")) and not np.isfinite(scalar_value):
            self.flush()  # what was logged before stays readable
            raise FloatingPointError(
                f"step {global_step}: {tag} is {scalar_value}: the run diverged; its newest checkpoint is its last good one"
            )
        super().add_scalar(tag, scalar_value, global_step, *args, **kwargs)


def load_checkpoint(path, env_id=None, device="cpu"):
    """Load a clas_sac checkpoint with `weights_only=True`; ValueError if it is not one, or is for another task."""
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:
        raise ValueError(f"cannot read checkpoint {path!r}: {type(error).__name__}: {error}") from error
    if not isinstance(checkpoint, dict) or "algorithm" not in checkpoint:
        raise ValueError(
            f"{path!r} is not a checkpoint of this project (no 'algorithm' entry); expected one written by {ALGORITHM}"
        )
    if checkpoint["algorithm"] != ALGORITHM:
        raise ValueError(f"checkpoint {path!r} was written by {checkpoint['algorithm']!r}, expected {ALGORITHM!r}")
    if checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path!r} has format {checkpoint.get('format')!r}, expected {CHECKPOINT_FORMAT}")
    if env_id is not None and checkpoint["env_id"] != env_id:
        raise ValueError(f"checkpoint {path!r} is for env {checkpoint['env_id']!r}, expected {env_id!r}")
    return checkpoint


def get_rng_state(vec_env, shared_noise):
    """Every RNG the training draws from, as tensors, lists and ints (loadable with weights_only=True).
    Not the environments' own: each episode starts from a seeded reset, which reseeds them."""
    np_state = np.random.get_state()
    return {
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "action_space": vec_env.action_space.np_random.bit_generator.state,
        "shared_noise": shared_noise.generator.get_state(),
    }


def set_rng_state(state, vec_env, shared_noise):
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.array(keys, dtype=np.uint32), *rest))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    vec_env.action_space.np_random.bit_generator.state = state["action_space"]
    shared_noise.generator.set_state(state["shared_noise"])


def main(args: Args) -> str:
    """Train; return the run directory. Every check that can fail runs before that directory exists."""
    check_args(args)
    checkpoint = None
    if args.resume is not None:
        checkpoint = load_checkpoint(args.resume, args.env)
        if checkpoint.get("policy_only"):
            raise ValueError(
                f"--resume {args.resume}: a policy-only export (evaluate.py --export) holds no critic, optimizer or "
                "buffer; resume from a training checkpoint"
            )
        for name, before in (("latent_regularizer", "entropy"), ("actor_trains_decoders", True)):  # flags added later:
            checkpoint["args"].setdefault(name, before)  # a checkpoint without one ran as the flag's value `before`
        changed = {
            k: (v, getattr(args, k))
            for k, v in checkpoint["args"].items()
            if k not in RESUME_MAY_CHANGE and getattr(args, k, v) != v
        }
        if changed:
            raise ValueError(
                f"--resume {args.resume}: flags differ from the checkpoint's run (name: checkpoint, now): {changed}"
            )
        if args.total_timesteps <= checkpoint["global_step"]:
            raise ValueError(
                f"--total-timesteps={args.total_timesteps} must exceed the checkpoint's step {checkpoint['global_step']}"
            )
    if args.track:
        try:
            import wandb
        except ImportError as error:
            raise ImportError("--track logs to Weights & Biases, which is not installed: pip install wandb") from error

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    if args.torch_deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # deterministic cuBLAS, must precede CUDA's init
        torch.backends.cudnn.deterministic = True
        torch.use_deterministic_algorithms(True, warn_only=True)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    # env setup: built before the run directory, so a task that cannot be built leaves nothing behind
    env = make_env(args.env, args.seed, max_episode_steps=args.max_episode_steps)  # its spaces size the networks
    if not isinstance(env.action_space, gym.spaces.Box) or not isinstance(env.observation_space, gym.spaces.Box):
        raise ValueError(
            f"--env {args.env!r}: "
            f"only Box observation and action spaces are supported, got {env.observation_space}, {env.action_space}"
        )
    vec_env = make_vec_env(env, args.env, args.num_envs, args.seed, args.max_episode_steps)

    # CLAS: latent layout, policies, latent action model; central critics on the original actions
    latent = LatentLayout(env.unwrapped.layout, args.observability, args.latent_agent_dim, args.latent_shared_dim, device)
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    policy = Policy(latent, args.hidden_dim).to(device)
    model = LatentActionModel(latent, obs_dim, act_dim, args.model_hidden_dim, args.hidden_dim, args.decoder_std).to(device)
    shared_noise = SharedNoise(episode_seed(args.seed, 2, 0), device)  # stream 2: the agents' common noise
    qf1 = SoftQNetwork(env, args.hidden_dim).to(device)
    qf2 = SoftQNetwork(env, args.hidden_dim).to(device)
    qf1_target = SoftQNetwork(env, args.hidden_dim).to(device)
    qf2_target = SoftQNetwork(env, args.hidden_dim).to(device)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    # fused=True: one Adam kernel per step over all of an optimizer's parameters, not a loop of small ops per tensor
    q_optimizer = optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr, fused=True)
    # the actor loss trains the policies and, through the decoded actions, the decoders (paper Method;
    # --no-actor-trains-decoders: the ELBO alone)
    decoders = list(model.decoders.parameters()) if args.actor_trains_decoders else []
    actor_optimizer = optim.Adam(list(policy.parameters()) + decoders, lr=args.policy_lr, fused=True)
    model_optimizer = optim.Adam(list(model.parameters()), lr=args.model_lr, fused=True)

    # Automatic entropy tuning (Haarnoja et al. 2018, Sec. 5), one temperature per latent policy:
    # keep each policy's entropy near -dim(v_k)
    if args.autotune:
        target_entropy = -torch.tensor(latent.policy_sizes, dtype=torch.float32, device=device)
        if args.latent_regularizer == "prior":  # the target of KL(pi_k || p_k) is target_kl nats per latent entry
            target_entropy = args.target_kl * target_entropy
        log_alpha = torch.zeros(len(latent.policy_sizes), requires_grad=True, device=device)
        alpha = log_alpha.exp().detach()  # a tensor, not .item(): the update step never waits on the device
        a_optimizer = optim.Adam([log_alpha], lr=args.q_lr, fused=True)
    else:
        alpha = torch.full((len(latent.policy_sizes),), args.alpha, device=device)
    kl_to = model.prior_kl if args.latent_regularizer == "prior" else None  # what the temperatures weigh, see Args

    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)  # stores u, not v: latent actions would go stale

    global_step = 0  # environment steps taken, in all environments together
    episodes = [0] * args.num_envs  # index of each environment's current episode among its own
    if checkpoint is not None:
        for name, module in [
            ("policy", policy),
            ("model", model),
            ("qf1", qf1),
            ("qf2", qf2),
            ("qf1_target", qf1_target),
            ("qf2_target", qf2_target),
            ("actor_optimizer", actor_optimizer),
            ("q_optimizer", q_optimizer),
            ("model_optimizer", model_optimizer),
        ]:
            module.load_state_dict(checkpoint[name])
        if args.autotune:
            with torch.no_grad():
                log_alpha.copy_(checkpoint["log_alpha"])
            a_optimizer.load_state_dict(checkpoint["a_optimizer"])
            alpha = log_alpha.exp().detach()
        global_step, episodes = checkpoint["global_step"], checkpoint["episodes"]
        if checkpoint["buffer"] is not None:
            rb.load_state_dict(checkpoint["buffer"])
        else:
            warnings.warn(
                f"{args.resume} holds no replay buffer (--save-buffer): continuing from an empty one, not an exact resume"
            )
        if not checkpoint["episode_boundary"]:
            warnings.warn(f"{args.resume} was taken mid-episode: the episodes under way restart, not an exact resume")
        run_name = checkpoint["run_name"]
    else:
        run_name = f"{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}"

    # From here on the run directory exists; INCOMPLETE marks it until the run finishes.
    run_dir = os.path.join(args.runs_dir, run_name)
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "INCOMPLETE"), "w") as f:
        f.write("this run has not finished (running, crashed or interrupted); continue it with --resume CHECKPOINT\n")
    if args.track:
        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,
            config=vars(args),
            name=run_name,
            save_code=True,
        )
    # purge_step: TensorBoard drops what the interrupted process logged after the checkpoint
    writer = FiniteSummaryWriter(run_dir, purge_step=global_step + 1 if checkpoint is not None else None)
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])),
    )
    eval_env = None
    if args.eval_frequency > 0:
        eval_env = make_env(args.env, args.seed, args.capture_video, os.path.join(run_dir, "videos"), args.max_episode_steps)

    # TRY NOT TO MODIFY: start the game
    # environment k's j-th episode is episode j * N + k of the run: seeded, so reproducible after a resume
    seeds = lambda: [episode_seed(args.seed, 0, j * args.num_envs + k) for k, j in enumerate(episodes)]  # noqa: E731
    obs, _ = vec_env.reset(seed=seeds())
    if checkpoint is not None:
        set_rng_state(checkpoint["rng"], vec_env, shared_noise)  # last: everything above drew from freshly seeded RNGs
    next_save = (global_step // args.save_interval + 1) * args.save_interval
    start_step, start_time, last_return = global_step, time.time(), float("nan")
    progress = tqdm(total=args.total_timesteps, initial=global_step, desc=run_name, dynamic_ncols=True)
    # global_step counts this iteration's steps too: one in each of the N environments
    for global_step in range(global_step + args.num_envs, args.total_timesteps + 1, args.num_envs):
        # ALGO LOGIC: put action logic here
        if global_step <= args.warmup_steps:  # warm-up: uniform actions, the latent model learns from them
            actions = vec_env.action_space.sample()
        else:  # sample v from the latent policies (v_c from the agents' shared stream, a row per env), decode it to u
            with torch.no_grad():
                _, actions = act(
                    policy,
                    model,
                    torch.as_tensor(obs, dtype=torch.float32, device=device),
                    shared_noise=shared_noise.generator,
                )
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
            reconstruction, kl, decoded = model.elbo_terms(data.observations, data.actions)
            model_loss = elbo_loss(reconstruction, kl, args.kl_weight)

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

            # SAC in latent space, after the warm-up. `rb.size` above: after a resume without the buffer, refill first.
            if step <= args.warmup_steps:
                continue
            with torch.no_grad():
                # with --latent-regularizer prior the soft value's bonus is -KL to the prior, not the entropy
                next_latents, next_log_pis, _ = policy.get_action(data.next_observations, kl_to=kl_to)
                next_state_actions = model.decode_mean(data.next_observations, next_latents)
                qf1_next_target = qf1_target(data.next_observations, next_state_actions)
                qf2_next_target = qf2_target(data.next_observations, next_state_actions)
                # soft Bellman backup (Haarnoja et al. 2018, eq. 3): every latent policy's entropy, each with its temperature
                next_q_value = soft_bellman_target(
                    data.rewards, data.terminations, qf1_next_target, qf2_next_target, next_log_pis, alpha, args.gamma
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
                model.decoders.requires_grad_(args.actor_trains_decoders)  # off: dQ/dv still flows through them
                for _ in range(args.policy_frequency):  # compensate for the delay: as many actor updates as steps
                    # with --latent-regularizer prior, SPiRL's KL: stay near where the decoders were trained
                    latents, log_pis, _ = policy.get_action(data.observations, kl_to=kl_to)
                    pi = model.decode_mean(data.observations, latents)  # differentiable: the decoders learn too
                    qf1_pi = qf1(data.observations, pi)
                    qf2_pi = qf2(data.observations, pi)
                    # policy loss: E[sum_k alpha_k * log pi_k(v_k|o_k) - Q(o, decode(o, v))] (Haarnoja et al. 2018, eq. 7)
                    actor_loss = policy_loss(log_pis, qf1_pi, qf2_pi, alpha)

                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    actor_optimizer.step()

                    if args.autotune:
                        # temperature loss (Haarnoja et al. 2018, eq. 18), one per policy
                        # on the actor step's log_pis (the pre-step actor's, as SB3), not on a second forward pass as CleanRL
                        alpha_loss = temperature_loss(log_alpha, log_pis, target_entropy)

                        a_optimizer.zero_grad()
                        alpha_loss.backward()
                        a_optimizer.step()
                        alpha = log_alpha.exp().detach()
                qf1.requires_grad_(True)
                qf2.requires_grad_(True)
                model.decoders.requires_grad_(True)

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
                writer.add_scalar("losses/alpha", alpha.mean().item(), step)  # mean over the policies
                writer.add_scalar("losses/alpha_shared", alpha[latent.shared_policy].item(), step)  # pi_c's
                if update_step % args.policy_frequency == 0:  # the actor was updated at this very step
                    writer.add_scalar("losses/actor_loss", actor_loss.item(), step)
                    if args.autotune:
                        writer.add_scalar("losses/alpha_loss", alpha_loss.item(), step)
        if global_step % 100 < args.num_envs:  # the first iteration at or after each multiple of 100
            sps = int((global_step - start_step) / (time.time() - start_time))
            writer.add_scalar("charts/SPS", sps, global_step)
            progress.set_postfix(SPS=sps, episodic_return=f"{last_return:.1f}", refresh=False)

        if eval_env is not None and global_step % args.eval_frequency < args.num_envs:
            eval_return, success_rate, trace = evaluate(
                policy,
                model,
                eval_env,
                args.eval_episodes,
                args.seed,
                device,
                args.mask_shared_latent,
                video_name=f"eval-step-{global_step}",
                record=True,
            )
            writer.add_scalar("eval/episodic_return", eval_return, global_step)
            if success_rate is not None:
                writer.add_scalar("eval/success_rate", success_rate, global_step)
            if args.save_latents:
                os.makedirs(os.path.join(run_dir, "latents"), exist_ok=True)
                np.savez(os.path.join(run_dir, "latents", f"step_{global_step}.npz"), **trace)

        # checkpoint at the first step at or after each save interval at which every environment's
        # episode ends (exact resume), and at the end
        if args.save_model and ((dones.all() and global_step >= next_save) or global_step == args.total_timesteps):
            save_checkpoint(
                os.path.join(run_dir, "checkpoints", f"step_{global_step}.pt"),
                {
                    "algorithm": ALGORITHM,
                    "format": CHECKPOINT_FORMAT,
                    "env_id": args.env,
                    "args": asdict(args),
                    "run_name": run_name,
                    "global_step": global_step,
                    "episodes": episodes,
                    "episode_boundary": bool(dones.all()),
                    "policy": policy.state_dict(),
                    "model": model.state_dict(),
                    "qf1": qf1.state_dict(),
                    "qf2": qf2.state_dict(),
                    "qf1_target": qf1_target.state_dict(),
                    "qf2_target": qf2_target.state_dict(),
                    "actor_optimizer": actor_optimizer.state_dict(),
                    "q_optimizer": q_optimizer.state_dict(),
                    "model_optimizer": model_optimizer.state_dict(),
                    "a_optimizer": a_optimizer.state_dict() if args.autotune else None,
                    "log_alpha": log_alpha.detach().cpu() if args.autotune else None,
                    "rng": get_rng_state(vec_env, shared_noise),
                    "buffer": rb.state_dict() if args.save_buffer else None,
                },
            )
            next_save = (global_step // args.save_interval + 1) * args.save_interval
        progress.update(args.num_envs)

    progress.close()
    vec_env.close()
    env.close()
    if eval_env is not None:
        eval_env.close()
    writer.close()
    if args.track:
        wandb.finish()
    os.remove(os.path.join(run_dir, "INCOMPLETE"))
    return run_dir


if __name__ == "__main__":
    main(tyro.cli(Args))
