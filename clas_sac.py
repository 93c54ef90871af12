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
ELBO alone trains the decoders, the warm-up is 5k steps instead of 100k, and each v_i has at most 3 entries instead
of as many as u_i.

    python clas_sac.py --env four-arm-lift --seed 1
    python clas_sac.py --env dual-arm-lift --observability full
    python clas_sac.py --env four-arm-lift --latent-regularizer entropy --actor-trains-decoders --warmup-steps 100000 \
        --latent-agent-dim None

The last is our reading of the paper's configuration: the paper gives no latent sizes, so v_i as large as u_i (7 on
the Panda tasks: one entry per joint) and a 6-entry v_c (its example, a wrench on the object) are this project's
reading, not the paper's numbers; nor does it give an update schedule (the defaults are robosuite's SAC benchmark's,
which every result here ran at).

The SAC skeleton is sac_single.py's, line for line: `diff sac_single.py clas_sac.py` shows the method.
"""

import os
import time
from dataclasses import dataclass
from typing import Literal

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
    batch_size: int = 128
    """the batch size of samples from the replay memory (robosuite's SAC benchmark, as every result here; Haarnoja
    et al. 2018, Table 1: 256)"""
    warmup_steps: int = 5_000
    """uniformly random actions for this many steps, training only the latent action model (the paper: 100k, which
    delays CLAS's SAC against the baselines for no gain on dual-arm-peg-in-hole; 5k picked by dual-arm-lift's
    controls and checked on peg-in-hole: results/dual-arm-lift-controls/RULE.md; on new lift seeds it ties with
    20k: results/dual-arm-lift/RULE.md; the peg comparison ran at 20k)"""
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
    """the temperature of every latent policy's regularizer, see --latent-regularizer (used only without --autotune)"""
    autotune: bool = True
    """automatic tuning of the temperatures, one per policy (Haarnoja et al. 2018, Sec. 5): towards --target-kl (default), or
    towards the target entropy -dim(v_k) with --latent-regularizer entropy"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of policies, critics and prior (the paper: two hidden layers)"""
    eval_frequency: int = 5_000
    """evaluate the mean action every this many steps (0: never; the four-arm results: 10000)"""
    eval_episodes: int = 5
    """episodes per evaluation (every result here: 5; the paper: 10)"""
    num_envs: int = 1
    """parallel training environments (N > 1: one subprocess each); each iteration takes N steps, then their updates"""

    # CLAS: the latent action model
    observability: Literal["partial", "full"] = "partial"
    """partial: v = [v_1..v_N, v_c], pi_i(v_i | o_i) and a shared pi_c(v_c | o_c); full: v = v_c, one pi(v | o)"""
    latent_agent_dim: int | None = 3
    """size of each agent's latent v_i (partial only), at most that agent's action size; None: the action size (this
    project's reading of the paper: 7 on the Panda tasks), which a long warm-up's uniform actions need; after the short
    one 3 learned better"""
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
    decoder_actor_weight: float = 0.0
    """after the warm-up, the decoders descend the negative ELBO plus this weight times the actor's -min Q(o, D(o, v)) at
    the policies' latent samples, in the latent model's optimizer: the paper's "the policy updates also affect the
    decoder" with the ELBO kept (0: the ELBO alone; results/four-arm-lift-clas-controls/RULE.md, A2)"""
    decoder_sample: bool = False
    """while exploring, execute u drawn from the decoders' likelihood p(u | o, v) (a tanh-Gaussian of std --decoder-std),
    not its mean: exploration in u, off the decoders' image (results/four-arm-lift-clas-controls/RULE.md, A3);
    evaluation always decodes the mean"""
    decoder_residual: bool = False
    """each decoder's pre-tanh mean is atanh(v_i) plus its network's output, the network's last layer starting at zero:
    the action space starts as the identity u_i = v_i and the decoders learn a correction from (o_i, o_c, v_i, v_c), a
    better-conditioned decoder (needs v_i as large as u_i: --latent-agent-dim None; results/four-arm-lift-clas-controls/
    RULE.md, A5)"""
    decoder_correction_bound: float | None = None
    """with --decoder-residual: the correction f_i is bounded as c tanh(f_i / c) for this c (pre-tanh units, slope 1 at
    zero), so each decoded u_i stays within c of v_i before the tanh; None: unbounded (results/four-arm-lift-clas-
    controls/RULE.md, A9)"""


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
            self.agent_latent = [torch.arange(starts[i], starts[i + 1], device=device) for i in range(len(obs_i))]  # v_i
            self.decoder_latent = [torch.cat([v_i, lat_c]) for v_i in self.agent_latent]
        else:
            shared_size = latent_shared_dim or sum(act_sizes)
            self.policy_obs, self.policy_sizes = [obs_all], [shared_size]  # pi(v | o)
            self.decoder_obs = [obs_all] * len(obs_i)  # decoder i: (o, v)
            self.decoder_latent = [torch.arange(shared_size, device=device)] * len(obs_i)
            lat_c = torch.arange(shared_size, device=device)
            self.agent_latent = None  # no v_i
        self.shared_policy = len(self.policy_sizes) - 1  # index of pi_c among the policies
        self.shared_latent = lat_c  # v_c's entries of v, zeroed by act's mask_shared_latent (evaluate.py --mask)
        self.latent_dim = sum(self.policy_sizes)


class LatentActionModel(nn.Module):
    """Conditional VAE over the joint action u given the observation o (paper eq. elbo_posg).

    encoder q_phi(v | o, u): all observations and all actions, three hidden layers;
    decoders p_theta_i(u_i | ...): one per agent, inputs as LatentLayout, three hidden layers;
    prior p_psi(v | o): one factor per policy, on that policy's observation, two hidden layers.
    """

    def __init__(
        self,
        latent,
        obs_dim,
        act_dim,
        hidden_dim=256,
        prior_hidden_dim=256,
        decoder_std=None,
        residual=False,
        correction_bound=None,
    ):
        super().__init__()
        self.latent = latent
        self.correction_bound = correction_bound  # --decoder-correction-bound, checked with residual below
        self.decoder_log_std = None if decoder_std is None else float(np.log(decoder_std))
        u_sizes = [s.stop - s.start for s in latent.act_slices]
        v_sizes = None if latent.agent_latent is None else [len(v) for v in latent.agent_latent]
        if residual and v_sizes != u_sizes:  # the one check of --decoder-residual's sizes (full observability: no v_i)
            raise ValueError(
                "--decoder-residual needs each v_i as large as u_i (--observability partial, --latent-agent-dim None or "
                f"at least each agent's action size): got v_i sizes {v_sizes} for u_i sizes {u_sizes}"
            )
        if correction_bound is not None and not residual:
            raise ValueError(f"--decoder-correction-bound={correction_bound} bounds the correction of --decoder-residual")
        self.encoder = GaussianMLP(obs_dim + act_dim, latent.latent_dim, hidden_dim, 3)
        self.decoders = nn.ModuleList(
            GaussianMLP(len(o) + len(v), s.stop - s.start, hidden_dim, 3)
            for o, v, s in zip(latent.decoder_obs, latent.decoder_latent, latent.act_slices)
        )
        # --decoder-residual: [v_1, ..., v_N]'s entries of v, one index for the whole gather at every decode
        self.own_latent = torch.cat(latent.agent_latent) if residual else None
        if residual:  # the correction starts at zero: u_i = v_i before any training
            for decoder in self.decoders:
                nn.init.zeros_(decoder.net[-1].weight)
                nn.init.zeros_(decoder.net[-1].bias)
        self.priors = nn.ModuleList(
            GaussianMLP(len(o), size, prior_hidden_dim, 2) for o, size in zip(latent.policy_obs, latent.policy_sizes)
        )

    @property
    def residual(self):
        """Whether the decoders are residual (--decoder-residual)."""
        return self.own_latent is not None

    def decode(self, obs, v):
        """Pre-tanh mean and log-std of the joint action u, agents' parts in action order."""
        parts = [
            decoder(torch.cat([obs[:, o], v[:, lat]], 1))
            for decoder, o, lat in zip(self.decoders, self.latent.decoder_obs, self.latent.decoder_latent)
        ]
        mean, log_std = torch.cat([m for m, _ in parts], 1), torch.cat([s for _, s in parts], 1)
        if self.correction_bound is not None:  # --decoder-correction-bound: |f_i| < c, the identity path kept dominant
            mean = self.correction_bound * torch.tanh(mean / self.correction_bound)
        if self.residual:  # --decoder-residual: v_i's own pre-tanh value plus the correction (clamped as actions are)
            mean = mean + torch.atanh(v[:, self.own_latent].clamp(-1 + ATANH_EPS, 1 - ATANH_EPS))
        if self.decoder_log_std is not None:  # --decoder-std: a fixed likelihood width, see Args
            log_std = torch.full_like(mean, self.decoder_log_std)
        return mean, log_std

    def decode_mean(self, obs, v):
        """The action executed for latent action v: each decoder's mean action."""
        return torch.tanh(self.decode(obs, v)[0])

    def decode_sample(self, obs, v):
        """An action drawn from the decoders' likelihood p(u | o, v) for latent action v (--decoder-sample)."""
        mean, log_std = self.decode(obs, v)
        return torch.tanh(mean + log_std.exp() * torch.randn_like(mean))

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


# Losses, as the loop below calls them (Haarnoja et al. 2018); tests/test_losses.py checks each on known numbers.
def soft_bellman_target(rewards, terminations, next_q1, next_q2, next_regularizers, alpha, gamma):
    """r + gamma * (1 - terminated) * (min(Q1', Q2') - sum_k alpha_k * KL(pi_k || p_k)(o'_k)), (batch,): the soft
    Bellman backup (eq. 3) of the central critic, with every latent policy's regularizer at its own temperature
    (next_regularizers: (batch, n_policies); its KL to the prior, or log pi_k(v'_k | .) with --latent-regularizer
    entropy) and the smaller of the twin target critics against overestimation; a truncated episode bootstraps."""
    min_qf_next_target = torch.min(next_q1, next_q2) - (alpha * next_regularizers).sum(1, keepdim=True)
    return rewards.flatten() + (1 - terminations.flatten()) * gamma * min_qf_next_target.view(-1)


def critic_losses(q1, q2, target):
    """Each twin critic's mean squared error to the soft Bellman target."""
    return F.mse_loss(q1, target), F.mse_loss(q2, target)


def policy_loss(regularizers, q1_pi, q2_pi, alpha):
    """E[sum_k alpha_k * KL(pi_k || p_k)(o_k) - min(Q1, Q2)(o, u)] (eq. 7; log pi_k(v_k | .) in place of the KL with
    --latent-regularizer entropy), at v ~ pi(. | o) reparameterised, u its decoded action."""
    return ((alpha * regularizers).sum(1, keepdim=True) - torch.min(q1_pi, q2_pi)).mean()


def temperature_loss(log_alpha, regularizers, target_bonus):
    """sum_k -alpha_k * E[regularizer_k + target_bonus_k] (eq. 18, one per policy): descending it raises alpha_k while
    policy k's bonus -E[regularizer_k] is below its target: while its KL to the prior is above -target_bonus_k
    (with --latent-regularizer entropy: while its entropy is below its target entropy)."""
    return (-log_alpha.exp() * (regularizers.detach() + target_bonus)).mean(0).sum()


def decoder_actor_loss(policy, model, qf1, qf2, obs):
    """-E[min(Q1, Q2)(o, D(o, v))] at v ~ pi(. | o) held fixed, differentiable in the decoders only (the critics frozen
    for it): the actor loss's Q term as the decoders see it, --decoder-actor-weight's addition to the negative ELBO."""
    with torch.no_grad():
        latents = policy.get_action(obs)[0]
    qf1.requires_grad_(False)
    qf2.requires_grad_(False)
    pi = model.decode_mean(obs, latents)
    loss = -torch.min(qf1(obs, pi), qf2(obs, pi)).mean()
    qf1.requires_grad_(True)
    qf2.requires_grad_(True)
    return loss


def elbo_loss(reconstruction, kl, kl_weight):
    """The negative ELBO (paper eq. elbo_posg), batch mean: "
    "-(E_q[log p(u | o, v)] - kl_weight * KL(q(v | o, u) || p(v | o)))."""
    return -(reconstruction - kl_weight * kl).mean()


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


def act(policy, model, obs, mask_shared_latent=False, shared_noise=None, deterministic=False, sample_decoder=False):
    """Latent actions of all agents and their decoded joint action u, for a batch of observations.
    With `mask_shared_latent`, v_c is replaced by zeros before decoding (the paper's ablation); with
    `sample_decoder`, u is drawn from the decoders' likelihood instead of being its mean (--decoder-sample)."""
    v = policy.get_mean_action(obs) if deterministic else policy.get_action(obs, shared_noise)[0]
    if mask_shared_latent:
        v = v.clone()
        v[:, model.latent.shared_latent] = 0.0
    return v, model.decode_sample(obs, v) if sample_decoder else model.decode_mean(obs, v)


def mean_latent_policy(policy, model, device, mask_shared_latent=False):
    """obs (numpy) -> (the decoded mean latent action, the latent action v), the policy `evaluate` and evaluate.py
    play. With `mask_shared_latent`, v_c is replaced by zeros before decoding (evaluate.py --mask: the ablation)."""

    def step(obs):
        with torch.no_grad():
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
            v, action = act(policy, model, obs_t, mask_shared_latent, deterministic=True)
        return action[0].cpu().numpy(), v[0].cpu().numpy()

    step.shared_latent = model.latent.shared_latent.cpu().numpy()  # v_c's entries of v, for the latent analysis
    return step


def deterministic_policy(checkpoint, env, device="cpu", mask_shared_latent=False):
    """The checkpoint's mean-action policy for evaluate.py: obs (numpy) -> (action, latent action v)."""
    policy, model = acting_modules(checkpoint, env, device)
    return mean_latent_policy(policy, model, device, mask_shared_latent)


def acting_modules(checkpoint, env, device="cpu"):
    """(latent policies, latent action model with the checkpoint's decoders) of a checkpoint or an export: what acting
    needs (evaluate.py, diagnose.py); the encoder and the prior keep their initial weights."""
    args = checkpoint["args"]
    latent = LatentLayout(
        env.unwrapped.layout, args["observability"], args["latent_agent_dim"], args["latent_shared_dim"], device
    )
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    policy, model = (
        Policy(latent, args["hidden_dim"]).to(device),
        LatentActionModel(
            latent,
            obs_dim,
            act_dim,
            args["model_hidden_dim"],
            args["hidden_dim"],
            args["decoder_std"],
            args.get("decoder_residual", False),  # a checkpoint from before the flag: plain decoders
            args.get("decoder_correction_bound"),  # from before this flag: unbounded
        ).to(device),
    )
    policy.load_state_dict(checkpoint["policy"])
    # acting runs the latent policies and the decoders; the encoder and the prior only train them (--export drops them)
    model.decoders.load_state_dict({key: checkpoint["model"]["decoders." + key] for key in model.decoders.state_dict()})
    return policy, model


def check_args(args):
    """Raise one ValueError for the first flag that cannot give a run, before anything is created."""
    if args.env not in envs.MULTI_AGENT_IDS:  # CLAS needs the agents' layout (o_i, o_c, u_i) of a project task
        raise ValueError(
            f"--env {args.env!r} has no multi-agent layout: "
            f"CLAS needs one of the project's tasks {', '.join(envs.MULTI_AGENT_IDS)}"
        )
    check_run_args(
        args,
        positive=(
            "model_hidden_dim",
            "latent_agent_dim",
            "latent_shared_dim",
            "decoder_std",
            "target_kl",
            "decoder_correction_bound",
        ),
    )
    if not 0 <= args.warmup_steps < args.total_timesteps:
        raise ValueError(
            f"--warmup-steps must be in [0, --total-timesteps={args.total_timesteps}), got {args.warmup_steps}: "
            "otherwise the policies would never be trained"
        )
    if args.buffer_size < args.batch_size:
        raise ValueError(f"--buffer-size must be at least --batch-size={args.batch_size}, got {args.buffer_size}")
    if args.observability == "full" and args.latent_agent_dim != Args.latent_agent_dim:
        raise ValueError(
            f"--latent-agent-dim={args.latent_agent_dim} sizes v_i, which exists only with --observability partial"
        )
    if args.kl_weight < 0 or args.model_lr <= 0:
        raise ValueError(f"need --kl-weight >= 0 and --model-lr > 0, got {args.kl_weight}, {args.model_lr}")
    if args.decoder_actor_weight < 0:
        raise ValueError(f"--decoder-actor-weight must be >= 0, got {args.decoder_actor_weight}")
    if args.decoder_actor_weight > 0 and args.actor_trains_decoders:
        raise ValueError(
            "--decoder-actor-weight and --actor-trains-decoders both send the actor's gradient into the decoders: pick one"
        )


def load_checkpoint(path, env_id=None, device="cpu"):
    """Load a clas_sac checkpoint with `weights_only=True`; ValueError if it is not one, or is for another task."""
    return run_utils.load_checkpoint(path, ALGORITHM, CHECKPOINT_FORMAT, env_id, device)


def main(args: Args) -> str:
    """Train; return the run directory. Every check that can fail runs before that directory exists."""
    check_args(args)
    # None without --resume; a checkpoint from before these flags ran with the entropy bonus, the decoders in the actor
    # loss, and none of --decoder-actor-weight, --decoder-sample, --decoder-residual, --decoder-correction-bound
    checkpoint = resume_checkpoint(
        args,
        load_checkpoint,
        added_flags=(
            ("latent_regularizer", "entropy"),
            ("actor_trains_decoders", True),
            ("decoder_actor_weight", 0.0),
            ("decoder_sample", False),
            ("decoder_residual", False),
            ("decoder_correction_bound", None),
        ),
    )
    device = seed_everything(args)
    env, vec_env = make_train_envs(args)  # env's spaces size the networks

    # CLAS: latent layout, policies, latent action model; central critics on the original actions
    latent = LatentLayout(env.unwrapped.layout, args.observability, args.latent_agent_dim, args.latent_shared_dim, device)
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    policy = Policy(latent, args.hidden_dim).to(device)
    model = LatentActionModel(
        latent,
        obs_dim,
        act_dim,
        args.model_hidden_dim,
        args.hidden_dim,
        args.decoder_std,
        args.decoder_residual,
        args.decoder_correction_bound,
    ).to(device)
    shared_noise = SharedNoise(episode_seed(args.seed, 2, 0), device)  # stream 2: the agents' common noise
    qf1 = SoftQNetwork(env, args.hidden_dim).to(device)
    qf2 = SoftQNetwork(env, args.hidden_dim).to(device)
    qf1_target = SoftQNetwork(env, args.hidden_dim).to(device)
    qf2_target = SoftQNetwork(env, args.hidden_dim).to(device)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    # fused=True: one Adam kernel per step over all of an optimizer's parameters, not a loop of small ops per tensor
    q_optimizer = optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr, fused=True)
    # the actor loss trains the policies; the ELBO alone trains the decoders (--actor-trains-decoders, the paper's
    # Method: the actor loss trains them too, through the decoded actions)
    decoders = list(model.decoders.parameters()) if args.actor_trains_decoders else []
    actor_optimizer = optim.Adam(list(policy.parameters()) + decoders, lr=args.policy_lr, fused=True)
    model_optimizer = optim.Adam(list(model.parameters()), lr=args.model_lr, fused=True)

    # Automatic temperature tuning (Haarnoja et al. 2018, Sec. 5), one temperature per latent policy: keep each
    # policy's KL to the prior near target_kl nats per latent entry (--latent-regularizer entropy: its entropy near
    # -dim(v_k)). target_bonus: the target of each policy's bonus in the soft value, -KL (or the entropy)
    log_alpha = a_optimizer = None
    if args.autotune:
        target_bonus = -torch.tensor(latent.policy_sizes, dtype=torch.float32, device=device)  # SAC's target entropy
        if args.latent_regularizer == "prior":  # the target of KL(pi_k || p_k) is target_kl nats per latent entry
            target_bonus = args.target_kl * target_bonus
        log_alpha = torch.zeros(len(latent.policy_sizes), requires_grad=True, device=device)
        a_optimizer = optim.Adam([log_alpha], lr=args.q_lr, fused=True)
    kl_to = model.prior_kl if args.latent_regularizer == "prior" else None  # what the temperatures weigh, see Args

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
    # a tensor, one temperature per policy: the update never waits on the device
    alpha = log_alpha.exp().detach() if args.autotune else torch.full((len(latent.policy_sizes),), args.alpha, device=device)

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
        # last: everything above drew from freshly seeded RNGs
        set_rng_state(checkpoint["rng"], vec_env, shared_noise=shared_noise.generator)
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
                    sample_decoder=args.decoder_sample,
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
            if args.decoder_actor_weight > 0 and step > args.warmup_steps:
                # the paper's "the policy updates also affect the decoder", beside the ELBO: the decoders move their
                # actions at the policies' latents towards higher Q; frozen critics, the latents held fixed
                model_loss = model_loss + args.decoder_actor_weight * decoder_actor_loss(
                    policy, model, qf1, qf2, data.observations
                )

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
                # the soft value's bonus: -KL(pi_k || p_k) to the prior (--latent-regularizer entropy: the entropy)
                next_latents, next_regularizers, _ = policy.get_action(data.next_observations, kl_to=kl_to)
                next_state_actions = model.decode_mean(data.next_observations, next_latents)
                qf1_next_target = qf1_target(data.next_observations, next_state_actions)
                qf2_next_target = qf2_target(data.next_observations, next_state_actions)
                # soft Bellman backup (Haarnoja et al. 2018, eq. 3): every latent policy's regularizer at its temperature
                next_q_value = soft_bellman_target(
                    data.rewards, data.terminations, qf1_next_target, qf2_next_target, next_regularizers, alpha, args.gamma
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
                # decoders frozen by default (--actor-trains-decoders, the paper's, trains them); dQ/dv still flows through
                model.decoders.requires_grad_(args.actor_trains_decoders)
                for _ in range(args.policy_frequency):  # compensate for the delay: as many actor updates as steps
                    # the KL to the prior, as SPiRL: stay near where the decoders were trained (or log pi_k, see Args)
                    latents, regularizers, _ = policy.get_action(data.observations, kl_to=kl_to)
                    pi = model.decode_mean(data.observations, latents)  # differentiable in v (and the flag's decoders)
                    qf1_pi = qf1(data.observations, pi)
                    qf2_pi = qf2(data.observations, pi)
                    # policy loss: E[sum_k alpha_k * KL(pi_k || p_k) - Q(o, decode(o, v))] (Haarnoja et al. 2018, eq. 7)
                    actor_loss = policy_loss(regularizers, qf1_pi, qf2_pi, alpha)

                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    actor_optimizer.step()

                    if args.autotune:
                        # temperature loss (Haarnoja et al. 2018, eq. 18), one per policy, on the actor step's
                        # regularizers (the pre-step actor's, as SB3), not on a second forward pass as CleanRL
                        alpha_loss = temperature_loss(log_alpha, regularizers, target_bonus)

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
            eval_return, success_rate = evaluate(
                eval_policy, eval_env, args.eval_episodes, args.seed, video_name=f"eval-step-{global_step}"
            )
            writer.add_scalar("eval/episodic_return", eval_return, global_step)
            if success_rate is not None:
                writer.add_scalar("eval/success_rate", success_rate, global_step)

        run.save(global_step, episodes, dones, parts, rb, vec_env, shared_noise=shared_noise.generator)  # see Run.save
        progress.update(args.num_envs)

    progress.close()
    run.finish(vec_env, env, eval_env)
    return run.dir


if __name__ == "__main__":
    main(tyro.cli(Args, description=__doc__))
