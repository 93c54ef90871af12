"""Diagnose a CLAS checkpoint's learned action space against a reference agent that solves the task.

    python diagnose.py CLAS.pt REFERENCE.pt --out diagnosis          # e.g. REFERENCE: a SINGLE agent
    python diagnose.py results/four-arm-lift/agents/clas_sac_warmup5k_seed1_step200000.pt \
        results/four-arm-lift/agents/sac_single_seed2_step180000.pt --out results/four-arm-lift/diagnosis

Does the decoders' image hold the actions that solve the task, and can a policy reach them through the decoders?
Every row replays --episodes fresh episodes closed loop (reset seeds on a stream no training run uses) and reports the
mean return, success, the share of steps the pot is level (lift tasks: r_dir = 1, tilt at most envs.MAX_TILT_DEG) and
the action error, the mean squared difference per action entry between the executed action and the reference's mean
action at the same observation:

- reference: the reference's mean action (action error 0 by definition);
- projection: each step the reference's action u* projected onto the decoders' image at the current observation,
  v = argmin ||D(o, v) - u*||^2 (Levenberg-Marquardt over v = tanh(z): the first step the best of --starts random
  starts, then --iterations warm-started from the last step's z, jumping to a fresh multi-start optimum only where it is
  --jump better), and D(o, v) executed. A good action space gives the reference's return here;
- fit_decoders: latent policies with CLAS's own inputs (v_i from o_i and v_c from o_c; under full observability v from
  o), fitted through the frozen decoders to the reference's actions on --fit-episodes episodes (one more for early
  stopping), min ||D(o, f(o)) - u*||^2, then replayed: what gradient-based policy learning through the decoders can do;
- clone: the same networks fitted in action space, u_i from o_i (full observability: u from o), no decoders: that
  the fit's inputs and data suffice.
"""

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import tyro
from tqdm import tqdm

import clas_sac
import envs
import evaluate
from run_utils import episode_seed

DIAGNOSIS_STREAM = 4  # reset seeds of the diagnosis' episodes: a stream of its own (run_utils's are 0-3)


@dataclass
class Args:
    clas: tyro.conf.Positional[str]
    """a clas_sac checkpoint or export (its decoders are diagnosed)"""
    reference: tyro.conf.Positional[str]
    """a checkpoint or export of any algorithm on the same task, whose mean actions are the targets"""
    episodes: int = 5
    """episodes replayed per row"""
    fit_episodes: int = 4
    """the reference's episodes the fits train on (one more picks each fit's best epoch)"""
    seed: int = 1
    """episode k resets with episode_seed(seed, 4, k): the fit's episodes first, then the replayed ones"""
    starts: int = 32
    """random starts of the projection's multi-start (v = tanh(z), z ~ N(0, 1))"""
    iterations: int = 5
    """Levenberg-Marquardt iterations per step (the first step: 4 x as many)"""
    jump: float = 0.3
    """the projection leaves its warm start for the multi-start optimum only where that error is this much lower"""
    hidden_dim: int = 128
    """units in each of the two hidden layers of the fitted networks"""
    fit_seed: int = 0
    """seed of the fits' initial weights and batch order (a fit is one draw of them: vary it to see the spread)"""
    fit_epochs: int = 300
    """most passes over the fit data (Adam 1e-3, batch 256); the epoch with the lowest early-stopping error is kept"""
    max_episode_steps: int | None = None
    """shorter episodes than the task's (quick checks)"""
    out: str = "diagnosis"
    """output folder: diagnosis.csv, diagnosis.md"""
    torch_threads: int = 1
    """CPU threads for torch"""


def project(decode, obs, target, z, iterations, damping=1e-2):
    """Levenberg-Marquardt on z for min_z ||decode(obs, tanh(z)) - target||^2, each row of z its own problem.
    obs (K, obs_dim) and target (K, act_dim) per row, z (K, latent_dim) the starts; returns (z, squared error (K,))."""

    def residual(z):
        return decode(obs, torch.tanh(z)) - target

    damping = torch.full((len(z),), damping)
    eye = torch.eye(z.shape[1])
    error = residual(z).pow(2).sum(1)
    for _ in range(iterations):
        # rows are independent: the Jacobian of the rows' sum holds each row's own Jacobian, (act_dim, K, latent_dim)
        jacobian = torch.autograd.functional.jacobian(lambda z: residual(z).sum(0), z, vectorize=True).permute(1, 0, 2)
        r = residual(z).unsqueeze(2)
        jtj = jacobian.transpose(1, 2) @ jacobian
        step = -torch.linalg.solve(jtj + damping[:, None, None] * eye, jacobian.transpose(1, 2) @ r).squeeze(2)
        new_error = residual(z + step).pow(2).sum(1)
        better = new_error < error
        z = torch.where(better[:, None], z + step, z)
        error = torch.where(better, new_error, error)
        damping = torch.where(better, damping * 0.3, damping * 10.0)  # trust the Gauss-Newton step more, or less
    return z, error


class Projection:
    """The reference's action projected onto the decoders' image, step by step along one episode (see `project`)."""

    def __init__(self, model, reference, args, generator):
        self.model, self.reference, self.args, self.generator = model, reference, args, generator
        self.z = None  # the last step's solution: the warm start

    def __call__(self, obs):
        target = torch.as_tensor(self.reference(obs)[0], dtype=torch.float32)
        obs_t = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
        fresh = torch.randn(self.args.starts, self.model.latent.latent_dim, generator=self.generator)
        starts = fresh if self.z is None else torch.cat([self.z, fresh])
        iterations = self.args.iterations * (4 if self.z is None else 1)
        z, error = project(
            self.model.decode_mean, obs_t.expand(len(starts), -1), target.expand(len(starts), -1), starts, iterations
        )
        best = int(error.argmin())
        if self.z is not None and error[best] > (1 - self.args.jump) * error[0]:
            best = 0  # the warm start, unless a fresh start is clearly better
        self.z = z[best : best + 1]
        with torch.no_grad():
            v = torch.tanh(self.z)
            return self.model.decode_mean(obs_t, v)[0].numpy(), v[0].numpy()


def tanh_mlp(in_dim, out_dim, hidden_dim):
    return nn.Sequential(clas_sac.mlp(in_dim, out_dim, hidden_dim, 2), nn.Tanh())


class Fitted(nn.Module):
    """Networks on index sets of the observation, their outputs concatenated; then through `decode` (or not)."""

    def __init__(self, inputs, sizes, hidden_dim, decode=None):
        super().__init__()
        self.inputs, self.decode = inputs, decode
        self.nets = nn.ModuleList(tanh_mlp(len(index), size, hidden_dim) for index, size in zip(inputs, sizes))

    def outputs(self, obs):
        return torch.cat([net(obs[:, index]) for net, index in zip(self.nets, self.inputs)], 1)

    def forward(self, obs):
        out = self.outputs(obs)
        return out if self.decode is None else self.decode(obs, out)

    def policy(self, obs):
        """obs (numpy) -> (action, the networks' outputs: v through the decoders, u for the clone)."""
        with torch.no_grad():
            obs_t = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
            out = self.outputs(obs_t)
            action = out if self.decode is None else self.decode(obs_t, out)
        return action[0].numpy(), out[0].numpy()


def fit(make_net, train, valid, epochs, batch_size=256, lr=1e-3, seed=0):
    """Adam on the mean squared action error over `train` = (obs, actions); returns the net `make_net()` builds, at its
    best epoch on `valid`, and that validation error (per action entry). `seed` sets the initial weights as well as the
    batches: torch seeds its global generator afresh in every process, so a net built before it would not repeat."""
    torch.manual_seed(seed)
    net = make_net()
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    best, best_state = float("inf"), None
    for _ in range(epochs):
        for rows in torch.randperm(len(train[0])).split(batch_size):
            loss = (net(train[0][rows]) - train[1][rows]).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            error = (net(valid[0]) - valid[1]).pow(2).mean().item()
        if error < best:
            best, best_state = error, {k: t.clone() for k, t in net.state_dict().items()}
    net.load_state_dict(best_state)
    return net, best


def replay(name, make_policy, reference, env, seeds, progress, fit_error=float("nan")):
    """One row: a fresh `make_policy()` played on each episode of `seeds`, its actions compared with the reference's at
    each state it visits; `fit_error`: the fit's early-stopping error, for the fitted rows."""
    returns, successes, levels, errors = [], [], [], []
    for seed in seeds:
        trace = evaluate.run_episode(make_policy(), env, seed)
        targets = np.array([reference(o)[0] for o in trace["obs"]])
        errors.append(np.mean((np.array(trace["action"]) - targets) ** 2))
        returns.append(trace["return"])
        successes.append(trace["success"])
        if "cos_tilt" in trace["info"][0]:  # lift tasks: r_dir = 1 where the pot's tilt is within MAX_TILT_DEG
            levels.append(np.mean(evaluate.tilt_degrees(trace["info"]) <= envs.MAX_TILT_DEG))
        progress.update(1)
    return {
        "row": name,
        "episodes": len(seeds),
        "return": float(np.mean(returns)),
        "success": float(np.mean(successes)),
        "level_fraction": float(np.mean(levels)) if levels else float("nan"),
        "action_error": float(np.mean(errors)),
        "fit_error": fit_error,
    }


def setup(args: Args, progress):
    """The task's env, the CLAS checkpoint's frozen decoders, the reference's mean-action policy, the fit data (train,
    valid: observations and the reference's actions on its own episodes) and the replayed episodes' reset seeds."""
    module, checkpoint = evaluate.load(args.clas)
    if module is not clas_sac:
        raise ValueError(f"{args.clas!r} is a {module.__name__} checkpoint: the first argument must be a clas_sac one")
    ref_module, ref_checkpoint = evaluate.load(args.reference, checkpoint["env_id"])  # ValueError if another task's
    env = evaluate.make_env(checkpoint["env_id"], args.max_episode_steps)
    _, model = clas_sac.acting_modules(checkpoint, env)  # the decoders; CLAS's own policies play no part
    model.requires_grad_(False)  # frozen decoders: the projection and the fit move v, never the decoders
    reference = ref_module.deterministic_policy(ref_checkpoint, env)
    seeds = [episode_seed(args.seed, DIAGNOSIS_STREAM, k) for k in range(args.fit_episodes + 1 + args.episodes)]
    fit_seeds, valid_seed, replay_seeds = seeds[: args.fit_episodes], seeds[args.fit_episodes], seeds[args.fit_episodes + 1 :]

    def data(seeds):  # the reference's own episodes: observations and its mean actions
        traces = [evaluate.run_episode(reference, env, seed) for seed in seeds]
        progress.update(len(seeds))
        as_tensor = lambda key: torch.as_tensor(np.concatenate([t[key] for t in traces]), dtype=torch.float32)  # noqa: E731
        return as_tensor("obs"), as_tensor("action")

    return env, model, reference, data(fit_seeds), data([valid_seed]), replay_seeds


def fitted_networks(model, env, hidden_dim):
    """Builders of the fitted rows' networks: latent policies with CLAS's inputs (v_i from o_i, v_c from o_c) through
    the frozen decoders, and the same networks in action space (under partial observability u_i from o_i)."""
    latent, layout = model.latent, env.unwrapped.layout
    if len(latent.policy_obs) > 1:
        inputs = [torch.arange(a.obs.start, a.obs.stop) for a in layout.agents]
        sizes = [a.act.stop - a.act.start for a in layout.agents]
    else:
        inputs, sizes = latent.policy_obs, [env.action_space.shape[0]]
    return {
        "fit_decoders": lambda: Fitted(latent.policy_obs, latent.policy_sizes, hidden_dim, model.decode_mean),
        "clone": lambda: Fitted(inputs, sizes, hidden_dim),
    }


def main(args: Args):
    torch.set_num_threads(args.torch_threads)
    progress = tqdm(total=args.fit_episodes + 1 + 5 * args.episodes, desc="diagnose", dynamic_ncols=True)
    env, model, reference, train, valid, replay_seeds = setup(args, progress)
    rows = [replay("reference", lambda: reference, reference, env, replay_seeds, progress)]
    generator = torch.Generator().manual_seed(args.seed)  # the projection's random starts
    rows.append(
        replay("projection", lambda: Projection(model, reference, args, generator), reference, env, replay_seeds, progress)
    )
    for name, make_net in fitted_networks(model, env, args.hidden_dim).items():
        net, error = fit(make_net, train, valid, args.fit_epochs, seed=args.fit_seed)
        rows.append(replay(name, lambda: net.policy, reference, env, replay_seeds, progress, error))
    progress.close()
    os.makedirs(args.out, exist_ok=True)
    label = f"{os.path.basename(args.clas)} against {os.path.basename(args.reference)}, {env.spec.id}"
    evaluate.write_table(os.path.join(args.out, "diagnosis"), [{"decoders": label, **row} for row in rows])
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args, description=__doc__))
