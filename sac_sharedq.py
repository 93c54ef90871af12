"""SHARED_Q: decentralized SAC actors trained against one central twin critic (MADDPG-style).

The SHARED_Q baseline of "CLAS: Coordinating Multi-Robot Manipulation with Central Latent Action Spaces"
(Aljalbout, Karl, van der Smagt, L4DC 2023), Experiments, "Baselines", after MADDPG (Lowe et al. 2017,
arXiv:1706.02275) with SAC's entropy terms. Agent i acts with its own pi_i(u_i | o_i, o_c); training uses one
central twin critic Q(o, u_1, ..., u_N) and one temperature per agent (target entropy -|u_i|). The others'
actions enter agent i's policy update from their current policies: one joint reparameterised sample, one loss
E[sum_i alpha_i log pi_i - min Q(o, u)], whose gradient reaches pi_i through u_i only (FACMAC's form;
docs/algorithms.md, "The baselines"). `env.unwrapped.layout` names the slices o_i, o_c and u_i.

    python sac_sharedq.py --env four-arm-lift --seed 1

The SAC skeleton is sac_single.py's, line for line: `diff sac_single.py sac_sharedq.py` shows the method.
`losses/alpha` is the mean of the agents' temperatures, `losses/alpha_agent{i}` each one.
"""

import os
import time
from dataclasses import dataclass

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
    mean_action_policy,
    polyak_update,
    restore,
    resume_checkpoint,
    scheduled_updates,
    seed_everything,
    set_rng_state,
)

ALGORITHM = "sac_sharedq"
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
    learning_starts: int = 3_300
    """uniformly random actions for this many steps before learning starts (robosuite's SAC benchmark, as every
    result here; CleanRL: 5000)"""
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
    """entropy regularization coefficient (used only without --autotune)"""
    autotune: bool = True
    """automatic tuning of the entropy coefficients, one per agent, target entropy -|u_i| (Haarnoja et al. 2018, Sec. 5)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of every agent's actor and of the central critics (the paper: two hidden layers;
    256 from Haarnoja et al. 2018)"""
    eval_frequency: int = 5_000
    """evaluate the mean action every this many steps (0: never; the four-arm results: 10000)"""
    eval_episodes: int = 5
    """episodes per evaluation (every result here: 5; the paper: 10)"""
    num_envs: int = 1
    """parallel training environments (N > 1: one subprocess each); each iteration takes N steps, then their updates"""


# ALGO LOGIC: initialize agent here:
def local_obs(obs, layout, agent):
    """What agent i sees, (o_i, o_c): (batch, |o_i| + |o_c|), cut from the flat observation by the layout."""
    return torch.cat([obs[:, agent.obs], obs[:, layout.shared_obs]], 1)


def local_obs_dim(layout, agent):
    return (agent.obs.stop - agent.obs.start) + (layout.shared_obs.stop - layout.shared_obs.start)


def agent_action_space(env, agent):
    """Agent i's own action space: its slice u_i of the joint action box."""
    space = env.action_space
    return gym.spaces.Box(space.low[agent.act], space.high[agent.act], dtype=space.dtype)


class SoftQNetwork(nn.Module):
    """The central soft Q-function Q(o, u_1, ..., u_N): the full observation and every agent's action."""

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
    """One agent's policy pi_i(u_i | o_i, o_c): a tanh-Gaussian over its own action box."""

    def __init__(self, obs_dim, action_space, hidden_dim=256):
        super().__init__()
        act_dim = int(np.prod(action_space.shape))
        self.fc1 = nn.Linear(obs_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc_mean = nn.Linear(hidden_dim, act_dim)
        self.fc_logstd = nn.Linear(hidden_dim, act_dim)
        # action rescaling from tanh's (-1, 1) to the action space's bounds
        high, low = action_space.high, action_space.low
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        mean = self.fc_mean(x)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)  # soft clamp (SpinUp, D. Yarats)
        return mean, log_std

    def get_action(self, x):
        """(sampled action, its log-probability, mean action); the sample is reparameterised."""
        mean, log_std = self(x)
        std = log_std.exp()
        normal = torch.distributions.Normal(mean, std, validate_args=False)  # no checks: they would sync with the device
        x_t = normal.rsample()  # reparameterization trick: mean + std * N(0, 1)
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        # change of variables through tanh and the rescaling (Haarnoja et al. 2018, Appendix C)
        log_prob = normal.log_prob(x_t) - torch.log(self.action_scale * (1 - y_t.pow(2)) + 1e-6)
        log_prob = log_prob.sum(1, keepdim=True)
        mean = torch.tanh(mean) * self.action_scale + self.action_bias
        return action, log_prob, mean

    def get_mean_action(self, x):
        """The deterministic (mean) action of get_action, drawing no noise from torch's RNG."""
        mean, _ = self(x)
        return torch.tanh(mean) * self.action_scale + self.action_bias


class Policy(nn.Module):
    """The agents' policies, one Actor per agent, each on its own (o_i, o_c): decentralized execution.

    Used as one joint policy over u = [u_1, ..., u_N]: `get_action` returns the joint action, one
    log-probability per agent, (batch, n_agents), and the joint mean action; the agents' noise
    comes from torch's one random stream, drawn agent after agent.
    """

    def __init__(self, env, hidden_dim=256):
        super().__init__()
        self.layout = env.unwrapped.layout
        self.actors = nn.ModuleList(
            Actor(local_obs_dim(self.layout, agent), agent_action_space(env, agent), hidden_dim)
            for agent in self.layout.agents
        )

    def get_action(self, x):
        samples, log_probs, means = [], [], []
        for actor, agent in zip(self.actors, self.layout.agents):
            action, log_prob, mean = actor.get_action(local_obs(x, self.layout, agent))
            samples.append(action)
            log_probs.append(log_prob)
            means.append(mean)
        return torch.cat(samples, 1), torch.cat(log_probs, 1), torch.cat(means, 1)

    def get_mean_action(self, x):
        return torch.cat(
            [actor.get_mean_action(local_obs(x, self.layout, agent)) for actor, agent in zip(self.actors, self.layout.agents)],
            1,
        )


# Losses, as the loop below calls them (Haarnoja et al. 2018); tests/test_losses.py checks each on known numbers.
def soft_bellman_target(rewards, terminations, next_q1, next_q2, next_log_pi, alpha, gamma):
    """r + gamma * (1 - terminated) * (min(Q1', Q2') - sum_i alpha_i * log pi_i(u'_i | .)), (batch,): the soft Bellman
    backup (eq. 3) of the central critic, with every agent's entropy at its own temperature (next_log_pi: (batch, n))
    and the smaller of the twin target critics against overestimation; a truncated episode bootstraps."""
    min_qf_next_target = torch.min(next_q1, next_q2) - (alpha * next_log_pi).sum(1, keepdim=True)
    return rewards.flatten() + (1 - terminations.flatten()) * gamma * min_qf_next_target.view(-1)


def critic_losses(q1, q2, target):
    """Each twin critic's mean squared error to the soft Bellman target."""
    return F.mse_loss(q1, target), F.mse_loss(q2, target)


def policy_loss(log_pi, q1_pi, q2_pi, alpha):
    """E[sum_i alpha_i * log pi_i(u_i | .) - min(Q1, Q2)(o, u)] (eq. 7), at u ~ pi(. | o) reparameterised."""
    return ((alpha * log_pi).sum(1, keepdim=True) - torch.min(q1_pi, q2_pi)).mean()


def temperature_loss(log_alpha, log_pi, target_entropy):
    """sum_i -alpha_i * E[log pi_i + target entropy_i] (eq. 18, one per policy): descending it raises alpha_i while
    policy i's entropy is below its target."""
    return (-log_alpha.exp() * (log_pi.detach() + target_entropy)).mean(0).sum()


def policy_diagnostics(policy, rb, seed, n_obs=64, n_samples=16, n_rows=1024):
    """The agents' exploration in action space (TensorBoard `diagnostics/*`, keys as clas_sac.py's), from
    fixed buffer rows and a random stream of its own seeded by `seed`: training draws the same numbers with
    or without it, and a resumed run logs the same diagnostics. Actions are measured in tanh's (-1, 1).
    - entropy_policy{i}: agent i's policy entropy, -E[log pi_i(u_i | o_i, o_c)] (one sample per observation)
    - action_spread: std of the joint action over samples at one observation, mean over action entries and
      the newest n_obs observations: the width of exploration
    - saturated_fraction: share of the newest n_rows executed action entries with |u| > 0.95"""
    out, generator, spread, executed = {}, torch.Generator(device=rb.device).manual_seed(seed), [], []
    with torch.no_grad():
        obs = rb.observations[buffer_rows(rb, n_obs, newest=True)].repeat_interleave(n_samples, 0)
        rows = buffer_rows(rb, n_rows, newest=True)
        for i, (actor, agent) in enumerate(zip(policy.actors, policy.layout.agents)):
            mean, log_std = actor(local_obs(obs, policy.layout, agent))
            x = mean + log_std.exp() * torch.randn(mean.shape, generator=generator, device=mean.device)
            y = torch.tanh(x)
            log_prob = torch.distributions.Normal(mean, log_std.exp(), validate_args=False).log_prob(x) - torch.log(
                1 - y.pow(2) + 1e-6
            )
            out[f"entropy_policy{i}"] = -log_prob.sum(1).mean().item()
            spread.append(y.view(-1, n_samples, y.shape[1]).std(1))
            executed.append((rb.actions[rows][:, agent.act] - actor.action_bias) / actor.action_scale)
        out["action_spread"] = torch.cat(spread, 1).mean().item()
        out["saturated_fraction"] = (torch.cat(executed, 1).abs() > 0.95).float().mean().item()
    return out


def deterministic_policy(checkpoint, env, device="cpu"):
    """The checkpoint's mean-action policy for evaluate.py: obs (numpy) -> (joint action, None: no latent)."""
    policy = Policy(env, checkpoint["args"]["hidden_dim"]).to(device)
    policy.load_state_dict(checkpoint["policy"])
    return mean_action_policy(policy, device)


def check_args(args):
    """Raise one ValueError for the first flag that cannot give a run, before anything is created."""
    if args.env not in envs.MULTI_AGENT_IDS:  # SHARED_Q needs the agents' layout (o_i, o_c, u_i) of a project task
        raise ValueError(
            f"--env {args.env!r} has no multi-agent layout: "
            f"SHARED_Q needs one of the project's tasks {', '.join(envs.MULTI_AGENT_IDS)}"
        )
    check_run_args(args)
    if not 0 <= args.learning_starts < args.total_timesteps:
        raise ValueError(
            f"--learning-starts must be in [0, --total-timesteps={args.total_timesteps}), got {args.learning_starts}: "
            "otherwise no update would happen"
        )
    if args.buffer_size <= args.learning_starts:
        raise ValueError(f"--buffer-size must exceed --learning-starts={args.learning_starts}, got {args.buffer_size}")


def load_checkpoint(path, env_id=None, device="cpu"):
    """Load a sac_sharedq checkpoint with `weights_only=True`; ValueError if it is not one, or is for another task."""
    return run_utils.load_checkpoint(path, ALGORITHM, CHECKPOINT_FORMAT, env_id, device)


def main(args: Args) -> str:
    """Train; return the run directory. Every check that can fail runs before that directory exists."""
    check_args(args)
    checkpoint = resume_checkpoint(args, load_checkpoint)  # None without --resume
    device = seed_everything(args)
    env, vec_env = make_train_envs(args)  # env's spaces size the networks

    # SHARED_Q: per agent i an actor pi_i(u_i | o_i, o_c); one central twin critic Q(o, u), with targets
    layout = env.unwrapped.layout
    n_agents = layout.n_agents
    policy = Policy(env, args.hidden_dim).to(device)
    qf1 = SoftQNetwork(env, args.hidden_dim).to(device)
    qf2 = SoftQNetwork(env, args.hidden_dim).to(device)
    qf1_target = SoftQNetwork(env, args.hidden_dim).to(device)
    qf2_target = SoftQNetwork(env, args.hidden_dim).to(device)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    # fused=True: one Adam kernel per step over all of an optimizer's parameters, not a loop of small ops per tensor
    q_optimizer = optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr, fused=True)
    actor_optimizer = optim.Adam(list(policy.parameters()), lr=args.policy_lr, fused=True)

    # Automatic entropy tuning (Haarnoja et al. 2018, Sec. 5), one temperature per agent:
    # keep each agent's entropy near -|u_i|
    log_alpha = a_optimizer = None
    if args.autotune:
        target_entropy = -torch.tensor(
            [agent.act.stop - agent.act.start for agent in layout.agents], dtype=torch.float32, device=device
        )
        log_alpha = torch.zeros(n_agents, requires_grad=True, device=device)
        a_optimizer = optim.Adam([log_alpha], lr=args.q_lr, fused=True)

    rb = ReplayBuffer(
        args.buffer_size, int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape)), device
    )

    # what a checkpoint holds besides the step, the RNGs and the buffer; --resume loads them in place
    parts = {
        "policy": policy,
        "qf1": qf1,
        "qf2": qf2,
        "qf1_target": qf1_target,
        "qf2_target": qf2_target,
        "actor_optimizer": actor_optimizer,
        "q_optimizer": q_optimizer,
        "a_optimizer": a_optimizer,
        "log_alpha": log_alpha,
    }
    # global_step: environment steps taken, in all environments together; episodes: each environment's own count
    global_step, episodes, run_name = restore(checkpoint, parts, rb, args)
    # a tensor, one temperature per agent: the update never waits on the device
    alpha = log_alpha.exp().detach() if args.autotune else torch.full((n_agents,), args.alpha, device=device)

    # From here on the run directory exists; INCOMPLETE marks it until the run finishes.
    run = Run(args, ALGORITHM, CHECKPOINT_FORMAT, run_name, resumed_at=None if checkpoint is None else global_step)
    writer = run.writer
    eval_env = None
    if args.eval_frequency > 0:
        eval_env = make_env(args.env, args.seed, args.capture_video, os.path.join(run.dir, "videos"), args.max_episode_steps)
    eval_policy = mean_action_policy(policy, device)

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
        if global_step <= args.learning_starts:
            actions = vec_env.action_space.sample()
        else:
            with torch.no_grad():
                actions, _, _ = policy.get_action(torch.as_tensor(obs, dtype=torch.float32, device=device))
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
        # iteration's N steps in order. `rb.size`, not the step: after a resume without the buffer, refill first.
        for step, update_step in scheduled_updates(
            global_step - args.num_envs + 1, global_step, args.train_frequency, args.gradient_steps
        ):
            if not rb.full and rb.size - (global_step - step) <= args.learning_starts:  # the size after step's row
                continue
            data = rb.sample(args.batch_size)
            with torch.no_grad():
                # the agents' next actions u'_i ~ pi_i(. | o'_i, o'_c), jointly: (batch, act_dim), log-probs (batch, n_agents)
                next_state_actions, next_state_log_pi, _ = policy.get_action(data.next_observations)
                qf1_next_target = qf1_target(data.next_observations, next_state_actions)
                qf2_next_target = qf2_target(data.next_observations, next_state_actions)
                # soft Bellman backup (Haarnoja et al. 2018, eq. 3): every agent's entropy, each with its temperature
                next_q_value = soft_bellman_target(
                    data.rewards, data.terminations, qf1_next_target, qf2_next_target, next_state_log_pi, alpha, args.gamma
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
                for _ in range(args.policy_frequency):  # compensate for the delay: as many actor updates as steps
                    # one joint sample of the CURRENT policies: agent i's gradient flows through u_i, the others'
                    # actions u_j are what pi_j does now (not the buffer's, as in MADDPG's eq. 5: FACMAC's form)
                    pi, log_pi, _ = policy.get_action(data.observations)
                    qf1_pi = qf1(data.observations, pi)
                    qf2_pi = qf2(data.observations, pi)
                    # policy loss: E[sum_i alpha_i * log pi_i(u_i|o_i,o_c) - Q(o, u)] (Haarnoja et al. 2018, eq. 7)
                    actor_loss = policy_loss(log_pi, qf1_pi, qf2_pi, alpha)

                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    actor_optimizer.step()

                    if args.autotune:
                        # temperature loss (Haarnoja et al. 2018, eq. 18), one per agent
                        # on the actor step's log_pi (the pre-step actor's, as SB3), not on a second forward pass as CleanRL
                        alpha_loss = temperature_loss(log_alpha, log_pi, target_entropy)

                        a_optimizer.zero_grad()
                        alpha_loss.backward()
                        a_optimizer.step()
                        alpha = log_alpha.exp().detach()
                qf1.requires_grad_(True)
                qf2.requires_grad_(True)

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
                writer.add_scalar("losses/alpha", alpha.mean().item(), step)  # mean over the agents
                for i, agent_alpha in enumerate(alpha.tolist()):
                    writer.add_scalar(f"losses/alpha_agent{i}", agent_alpha, step)
                for name, value in policy_diagnostics(policy, rb, episode_seed(args.seed, 3, step)).items():
                    writer.add_scalar(f"diagnostics/{name}", value, step)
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
