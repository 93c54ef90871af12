"""The run plumbing every algorithm script shares: environments, the replay buffer, the update schedule,
evaluation, checkpoints, exact resume and the run directory.

The algorithm scripts (sac_single.py, sac_sharedq.py, sac_fulldec.py, clas_sac.py, laser_sac.py) import it as
CleanRL's scripts import their replay buffer from stable-baselines3: what is not the algorithm lives here, once.
Each script keeps its networks, its losses, its update and what its checkpoint holds; `main` calls
`resume_checkpoint` (read and check --resume), `restore` (load the parts and the buffer) and `Run.save`.

Conventions (docs/algorithms.md, "SAC"): environments without autoreset, reset by the script with seeds from
(--seed, stream, episode index); stable-baselines3's update schedule (--train-frequency, --gradient-steps); time
limits bootstrapped, never stored as terminations; evaluation with the mean action; checkpoints at episode
boundaries from which --resume continues with identical numbers. A run directory holding a file `INCOMPLETE` is
not a finished result.
"""

import importlib.util
import os
import random
import time
import warnings
from dataclasses import asdict
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter

# Flags that may differ between a run and its resumption: they do not change the numbers.
RESUME_MAY_CHANGE = frozenset(
    {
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
    }
)

# Reset-seed streams of episode_seed: training episodes, evaluation episodes, CLAS's shared noise, diagnostics.
TRAIN_STREAM, EVAL_STREAM, SHARED_NOISE_STREAM, DIAGNOSTICS_STREAM = 0, 1, 2, 3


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


def polyak_update(online, target, tau):
    """target <- tau * online + (1 - tau) * target, parameter by parameter (Polyak averaging)."""
    with torch.no_grad():
        for param, target_param in zip(online.parameters(), target.parameters()):
            target_param.lerp_(param, tau)


def buffer_rows(rb, n, newest):
    """Indices of the buffer's `n` newest (or oldest) rows, oldest first."""
    n = min(n, rb.size)
    start = (rb.pos - n) % rb.buffer_size if newest else (rb.pos if rb.full else 0)
    return (torch.arange(n, device=rb.device) + start) % rb.buffer_size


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


def evaluate(policy, env, num_episodes, seed, video_name=None):
    """Mean return of `policy` (obs -> (action, latent or None), numpy) over `num_episodes` seeded episodes, and
    the success rate (mean of info["success"] at each episode's last step; None if the env does not report it).
    The same episode seeds are used at every evaluation, so the curve compares like with like."""
    returns, successes = [], []
    for episode in range(num_episodes):
        obs, info = env.reset(seed=episode_seed(seed, EVAL_STREAM, episode))
        recording = video_name is not None and episode == 0 and isinstance(env, gym.wrappers.RecordVideo)
        if recording:
            env.start_recording(video_name)
        episodic_return, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs)[0])
            episodic_return += float(reward)
            done = terminated or truncated
        if recording:
            env.stop_recording()
        returns.append(episodic_return)
        if "success" in info:
            successes.append(float(info["success"]))
    return float(np.mean(returns)), (float(np.mean(successes)) if successes else None)


def mean_action_policy(actor, device):
    """obs (numpy) -> (the actor's mean action, None: no latent), the policy `evaluate` and evaluate.py play."""

    def policy(obs):
        with torch.no_grad():
            action = actor.get_mean_action(torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0))
        return action[0].cpu().numpy(), None

    return policy


POSITIVE_FLAGS = (
    "train_frequency",
    "gradient_steps",
    "policy_frequency",
    "target_network_frequency",
    "hidden_dim",
    "eval_episodes",
    "save_interval",
    "torch_threads",
    "num_envs",
)


def check_run_args(args, positive=()):
    """Raise one ValueError for the first flag every script shares that cannot give a run (`positive`: the
    script's own flags that must be > 0 when set). Each script's check_args calls it, then checks its own."""
    if args.total_timesteps <= 0:
        raise ValueError(f"--total-timesteps must be positive, got {args.total_timesteps}")
    if args.batch_size <= 0:
        raise ValueError(f"--batch-size must be positive, got {args.batch_size}")
    for name in POSITIVE_FLAGS + tuple(positive):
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
    if args.track and importlib.util.find_spec("wandb") is None:
        raise ImportError("--track logs to Weights & Biases, which is not installed: pip install wandb")


def load_checkpoint(path, algorithm, checkpoint_format, env_id=None, device="cpu"):
    """Load a checkpoint of `algorithm` with `weights_only=True`; ValueError if it is not one, or is for another task."""
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:
        raise ValueError(f"cannot read checkpoint {path!r}: {type(error).__name__}: {error}") from error
    if not isinstance(checkpoint, dict) or "algorithm" not in checkpoint:
        raise ValueError(
            f"{path!r} is not a checkpoint of this project (no 'algorithm' entry); expected one written by {algorithm}"
        )
    if checkpoint["algorithm"] != algorithm:
        raise ValueError(f"checkpoint {path!r} was written by {checkpoint['algorithm']!r}, expected {algorithm!r}")
    if checkpoint.get("format") != checkpoint_format:
        raise ValueError(f"checkpoint {path!r} has format {checkpoint.get('format')!r}, expected {checkpoint_format}")
    if env_id is not None and checkpoint["env_id"] != env_id:
        raise ValueError(f"checkpoint {path!r} is for env {checkpoint['env_id']!r}, expected {env_id!r}")
    return checkpoint


def resume_checkpoint(args, load, may_change=RESUME_MAY_CHANGE, added_flags=()):
    """The checkpoint --resume names, read by `load(path, env_id)` and checked against the flags (None without
    --resume). `added_flags`: (name, value) of flags added after checkpoints were written, as those runs ran."""
    if args.resume is None:
        return None
    checkpoint = load(args.resume, args.env)
    if checkpoint.get("policy_only"):
        raise ValueError(
            f"--resume {args.resume}: a policy-only export (evaluate.py --export) holds no critic, optimizer or "
            "buffer; resume from a training checkpoint"
        )
    for name, before in added_flags:
        checkpoint["args"].setdefault(name, before)  # a checkpoint without one ran as the flag's value `before`
    changed = {
        k: (v, getattr(args, k)) for k, v in checkpoint["args"].items() if k not in may_change and getattr(args, k, v) != v
    }
    if changed:
        raise ValueError(f"--resume {args.resume}: flags differ from the checkpoint's run (name: checkpoint, now): {changed}")
    if args.total_timesteps <= checkpoint["global_step"]:
        raise ValueError(
            f"--total-timesteps={args.total_timesteps} must exceed the checkpoint's step {checkpoint['global_step']}"
        )
    return checkpoint


def seed_everything(args):
    """Seed Python's, NumPy's and torch's RNGs from --seed, set torch's threads and determinism; the device."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    if args.torch_deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # deterministic cuBLAS, must precede CUDA's init
        torch.backends.cudnn.deterministic = True
        torch.use_deterministic_algorithms(True, warn_only=True)
    return torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")


def make_train_envs(args):
    """(env, vec_env): one environment whose spaces size the networks, and the training environments around it.
    Built before the run directory, so a task that cannot be built leaves nothing behind."""
    env = make_env(args.env, args.seed, max_episode_steps=args.max_episode_steps)
    if not isinstance(env.action_space, gym.spaces.Box) or not isinstance(env.observation_space, gym.spaces.Box):
        raise ValueError(
            f"--env {args.env!r}: "
            f"only Box observation and action spaces are supported, got {env.observation_space}, {env.action_space}"
        )
    return env, make_vec_env(env, args.env, args.num_envs, args.seed, args.max_episode_steps)


def restore(checkpoint, parts, rb, args):
    """(global_step, episodes, run_name) of the run to continue: with a checkpoint, its `parts` (name -> module,
    optimizer or tensor; None: not in this run) and buffer loaded in place; without one, a fresh run's."""
    if checkpoint is None:
        return 0, [0] * args.num_envs, f"{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}"
    for name, part in parts.items():
        if torch.is_tensor(part):
            with torch.no_grad():
                part.copy_(checkpoint[name])
        elif part is not None:
            part.load_state_dict(checkpoint[name])
    if checkpoint["buffer"] is not None:
        rb.load_state_dict(checkpoint["buffer"])
    else:
        warnings.warn(
            f"{args.resume} holds no replay buffer (--save-buffer): continuing from an empty one, not an exact resume"
        )
    if not checkpoint["episode_boundary"]:
        warnings.warn(f"{args.resume} was taken mid-episode: the episodes under way restart, not an exact resume")
    return checkpoint["global_step"], checkpoint["episodes"], checkpoint["run_name"]


class Run:
    """The run directory `{runs_dir}/{run_name}`: its TensorBoard writer, its checkpoints and the file INCOMPLETE,
    which marks it from creation until `finish`. `resumed_at`: the checkpoint's step when continuing a run."""

    def __init__(self, args, algorithm, checkpoint_format, run_name, resumed_at=None):
        self.args, self.algorithm, self.checkpoint_format, self.name = args, algorithm, checkpoint_format, run_name
        self.dir = os.path.join(args.runs_dir, run_name)
        os.makedirs(self.dir, exist_ok=True)
        with open(os.path.join(self.dir, "INCOMPLETE"), "w") as f:
            f.write("this run has not finished (running, crashed or interrupted); continue it with --resume CHECKPOINT\n")
        if args.track:
            import wandb

            wandb.init(
                project=args.wandb_project_name,
                entity=args.wandb_entity,
                sync_tensorboard=True,
                config=vars(args),
                name=run_name,
                save_code=True,
            )
        # purge_step: TensorBoard drops what the interrupted process logged after the checkpoint
        self.writer = FiniteSummaryWriter(self.dir, purge_step=None if resumed_at is None else resumed_at + 1)
        self.writer.add_text(
            "hyperparameters",
            "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])),
        )
        self.next_save = ((resumed_at or 0) // args.save_interval + 1) * args.save_interval

    def save(self, global_step, episodes, dones, parts, rb, vec_env, **generators):
        """With --save-model, a checkpoint at the first step at or after each save interval at which every
        environment's episode ends (exact resume), and at the end: every part's state, the RNGs (get_rng_state's,
        with the named torch generators: read only when a checkpoint is written), the buffer."""
        args = self.args
        if not args.save_model or not ((dones.all() and global_step >= self.next_save) or global_step == args.total_timesteps):
            return
        state = {
            name: (part.detach().cpu() if torch.is_tensor(part) else None if part is None else part.state_dict())
            for name, part in parts.items()
        }
        save_checkpoint(
            os.path.join(self.dir, "checkpoints", f"step_{global_step}.pt"),
            {
                "algorithm": self.algorithm,
                "format": self.checkpoint_format,
                "env_id": args.env,
                "args": asdict(args),
                "run_name": self.name,
                "global_step": global_step,
                "episodes": episodes,
                "episode_boundary": bool(dones.all()),
                **state,
                "rng": get_rng_state(vec_env, **generators),
                "buffer": rb.state_dict() if args.save_buffer else None,
            },
        )
        self.next_save = (global_step // args.save_interval + 1) * args.save_interval

    def finish(self, *envs):
        """Close the environments and the writer; the run is complete: INCOMPLETE goes."""
        for env in envs:
            if env is not None:
                env.close()
        self.writer.close()
        if self.args.track:
            import wandb

            wandb.finish()
        os.remove(os.path.join(self.dir, "INCOMPLETE"))


def get_rng_state(vec_env, **generators):
    """Every RNG the training draws from, as tensors, lists and ints (loadable with weights_only=True), and the
    named torch generators. Not the environments' own: each episode starts from a seeded reset, which reseeds them."""
    np_state = np.random.get_state()
    return {
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "action_space": vec_env.action_space.np_random.bit_generator.state,
        **{name: generator.get_state() for name, generator in generators.items()},
    }


def set_rng_state(state, vec_env, **generators):
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.array(keys, dtype=np.uint32), *rest))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    vec_env.action_space.np_random.bit_generator.state = state["action_space"]
    for name, generator in generators.items():
        generator.set_state(state[name])
