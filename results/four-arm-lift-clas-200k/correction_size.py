"""How far residual decoders (clas_sac.py --decoder-residual) move u_i from v_i, over one run's checkpoints.

A one-off reading for results/four-arm-lift-clas-controls/RULE.md (A9's amendment), not a tool. For each checkpoint:
1,024 states of the last 20k transitions in the run's final checkpoint's buffer (saved with --save-buffer), latent
actions v sampled from that checkpoint's policies as in training, and the decoders' pre-tanh mean
m_i = atanh(v_i) + f_i(o_i, o_c, v_i, v_c). Columns: the RMS of the correction f_i; the mean |u_i - v_i|; the fraction
of states where the map atanh(v_i) -> m_i folds (Jacobian determinant <= 0); the median smallest singular value of
that Jacobian and the median norm of dm_i / d atanh(v_c); the fractions of v_i and of u_i entries within 0.01 of +-1.
With a REFERENCE agent (any evaluate.py checkpoint), the same fraction for its mean action on the same states.

    PYTHONPATH=. python results/four-arm-lift-clas-200k/correction_size.py RUN_DIR [REFERENCE] > OUT.txt
"""

import glob
import os
import sys

import numpy as np
import torch
from torch.func import jacrev, vmap

import clas_sac
import evaluate

EPS = clas_sac.ATANH_EPS


def step_of(path):
    return int(os.path.basename(path)[len("step_") : -len(".pt")])


def main(run_dir, reference=None, states=1024, last=20_000):
    paths = sorted(glob.glob(os.path.join(run_dir, "checkpoints", "step_*.pt")), key=step_of)
    final = torch.load(paths[-1], weights_only=False)
    env = evaluate.make_env(final["env_id"])
    buffer, pos = final["buffer"], int(final["buffer"]["pos"])
    obs = torch.as_tensor(np.asarray(buffer["observations"][pos - last : pos]).reshape(last, -1), dtype=torch.float32)
    obs = obs[torch.randperm(last, generator=torch.Generator().manual_seed(0))[:states]]
    if reference is not None:
        module, checkpoint = evaluate.load(reference)
        act = module.deterministic_policy(checkpoint, env)
        actions = np.stack([act(o)[0] for o in obs.numpy()])  # every script's policy: obs -> (action, latent or None)
        print(f"{reference}: mean action entries within 0.01 of +-1 on these states {(np.abs(actions) > 0.99).mean():.3f}")
    print(
        "step | RMS f_i | mean abs(u_i - v_i) | folded | min singular value | norm dm_i/dz_c | v_i saturated | u_i saturated"
    )
    for path in paths:
        policy, model = clas_sac.acting_modules(torch.load(path, weights_only=False), env)
        latent, own = model.latent, model.own_latent
        with torch.no_grad():
            torch.manual_seed(1)
            v = policy.get_action(obs)[0]  # the policies' samples, as training executes them
            mean = model.decode(obs, v)[0]
        z = torch.atanh(v.clamp(-1 + EPS, 1 - EPS))  # the whole latent in pre-tanh units
        f, u = mean - z[:, own], torch.tanh(mean)

        def pre_tanh(o, z):  # the decoders' pre-tanh mean as a function of the whole latent in pre-tanh units
            return model.decode(o[None], torch.tanh(z)[None])[0][0]

        jacobian = vmap(jacrev(pre_tanh, argnums=1))(obs, z)  # (states, u, v)
        dets, singular, shared = [], [], []
        for u_i, v_i in zip(latent.act_slices, latent.agent_latent):
            own_block = jacobian[:, u_i][:, :, v_i]
            dets.append(torch.linalg.det(own_block))
            singular.append(torch.linalg.svdvals(own_block)[:, -1])
            shared.append(torch.linalg.matrix_norm(jacobian[:, u_i][:, :, latent.shared_latent]))
        dets, singular, shared = torch.cat(dets), torch.cat(singular), torch.cat(shared)
        print(
            f"{step_of(path)} | {f.pow(2).mean().sqrt():.3f} | {(u - v[:, own]).abs().mean():.3f} | "
            f"{(dets <= 0).float().mean():.3f} | {singular.median():.3f} | {shared.median():.3f} | "
            f"{(v[:, own].abs() > 0.99).float().mean():.3f} | {(u.abs() > 0.99).float().mean():.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main(*sys.argv[1:])
