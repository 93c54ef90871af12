"""How much CLAS's executed actions move with the shared latent v_c, against how much they move with the v_i.

A one-off reading for results/four-arm-lift-clas-controls/RULE.md (A8's screen 2), not a tool. For each checkpoint
(saved with its buffer): 1,024 states of its buffer's last 20k transitions, a latent action v drawn from the
checkpoint's policies as in training, and the executed action u = decode_mean(o, v). Then the mean |u' - u| over the
action entries, for u' decoded with (a) v_c drawn again from pi_c, the v_i held; (b) the v_i drawn again, v_c held;
(c) v_c zeroed (as `evaluate.py --mask` zeroes it, there on the mean latent action). If (a) and (c) are near 0, the
decoders ignore v_c: the pot's pose (o_c) reaches the arms' actions only through the decoders' own input, never
through pi_c.

    PYTHONPATH=. python results/dual-arm-lift-clas-controls/vc_reach.py CHECKPOINT... > OUT.txt
"""

import sys

import numpy as np
import torch

import clas_sac
import evaluate


def main(paths, states=1024, last=20_000):
    print("checkpoint | step | v_c redrawn | v_i redrawn | v_c zeroed")
    for path in paths:
        checkpoint = torch.load(path, weights_only=False)
        env = evaluate.make_env(checkpoint["env_id"])
        policy, model = clas_sac.acting_modules(checkpoint, env)
        buffer, pos = checkpoint["buffer"], int(checkpoint["buffer"]["pos"])
        obs = np.asarray(buffer["observations"][pos - last : pos]).reshape(last, -1)
        obs = torch.as_tensor(obs, dtype=torch.float32)[torch.randperm(last, generator=torch.Generator().manual_seed(0))]
        obs, shared = obs[:states], model.latent.shared_latent
        with torch.no_grad():
            torch.manual_seed(1)
            v, again = policy.get_action(obs)[0], policy.get_action(obs)[0]  # two independent draws of every policy
            u = model.decode_mean(obs, v)
            v_c_redrawn, v_i_redrawn, v_c_zeroed = v.clone(), again.clone(), v.clone()
            v_c_redrawn[:, shared] = again[:, shared]
            v_i_redrawn[:, shared] = v[:, shared]
            v_c_zeroed[:, shared] = 0.0
            moved = [(model.decode_mean(obs, w) - u).abs().mean().item() for w in (v_c_redrawn, v_i_redrawn, v_c_zeroed)]
        print(f"{checkpoint['run_name']} | {checkpoint['global_step']} | " + " | ".join(f"{m:.3f}" for m in moved))


if __name__ == "__main__":
    main(sys.argv[1:])
