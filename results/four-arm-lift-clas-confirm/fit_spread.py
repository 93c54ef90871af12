"""One-off reading: diagnose.py's two fits (through a CLAS checkpoint's frozen decoders, and the clone in action space)
repeated over --fit-seed 0-4, each replayed on the diagnosis's 5 episodes; prints return, success and level per seed.
PYTHONPATH=. python results/four-arm-lift-clas-confirm/fit_spread.py CLAS.pt REFERENCE.pt {fit_decoders,clone}"""

import sys

import numpy as np
import torch

import clas_sac
import diagnose
import evaluate
from run_utils import episode_seed

torch.set_num_threads(1)
args = diagnose.Args(sys.argv[1], sys.argv[2])
module, checkpoint = evaluate.load(args.clas)
env = evaluate.make_env(checkpoint["env_id"])
ref_module, ref_checkpoint = evaluate.load(args.reference, checkpoint["env_id"])
_, model = clas_sac.acting_modules(checkpoint, env)
model.requires_grad_(False)
reference = ref_module.deterministic_policy(ref_checkpoint, env)
seeds = [episode_seed(args.seed, diagnose.DIAGNOSIS_STREAM, k) for k in range(args.fit_episodes + 1 + args.episodes)]


def data(seeds):
    traces = [evaluate.run_episode(reference, env, seed) for seed in seeds]
    return tuple(torch.as_tensor(np.concatenate([t[k] for t in traces]), dtype=torch.float32) for k in ("obs", "action"))


train, valid = data(seeds[: args.fit_episodes]), data([seeds[args.fit_episodes]])
latent, layout = model.latent, env.unwrapped.layout
if sys.argv[3] == "fit_decoders":
    make = lambda: diagnose.Fitted(latent.policy_obs, latent.policy_sizes, args.hidden_dim, model.decode_mean)  # noqa: E731
else:
    inputs = [torch.arange(a.obs.start, a.obs.stop) for a in layout.agents]
    sizes = [a.act.stop - a.act.start for a in layout.agents]
    make = lambda: diagnose.Fitted(inputs, sizes, args.hidden_dim)  # noqa: E731
for fit_seed in range(5):
    net, error = diagnose.fit(make, train, valid, args.fit_epochs, seed=fit_seed)
    traces = [evaluate.run_episode(net.policy, env, s) for s in seeds[args.fit_episodes + 1 :]]
    level = np.mean([np.mean(evaluate.tilt_degrees(t["info"]) <= diagnose.envs.MAX_TILT_DEG) for t in traces])
    print(
        sys.argv[3],
        "fit_seed",
        fit_seed,
        "return %.1f" % np.mean([t["return"] for t in traces]),
        "success %.2f" % np.mean([t["success"] for t in traces]),
        "level %.2f" % level,
        "fit_error %.3f" % error,
        flush=True,
    )
