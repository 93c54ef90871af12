"""One-off reading: diagnose.py's fit of one row (through a CLAS checkpoint's frozen decoders, or the clone in action
space) repeated over fit seeds 0-4, each replayed on the diagnosis's episodes; prints return, success and level.
PYTHONPATH=. python results/four-arm-lift-clas-confirm/fit_spread.py CLAS.pt REFERENCE.pt {fit_decoders,clone}"""

import sys

import torch
from tqdm import tqdm

import diagnose

torch.set_num_threads(1)
args = diagnose.Args(sys.argv[1], sys.argv[2])
env, model, reference, train, valid, replay_seeds = diagnose.setup(args, progress := tqdm(disable=True))
make_net = diagnose.fitted_networks(model, env, args.hidden_dim)[sys.argv[3]]
for fit_seed in range(5):
    net, error = diagnose.fit(make_net, train, valid, args.fit_epochs, seed=fit_seed)
    row = diagnose.replay(sys.argv[3], lambda: net.policy, reference, env, replay_seeds, progress, error)
    print(
        sys.argv[3],
        "fit_seed",
        fit_seed,
        "return %.1f" % row["return"],
        "success %.2f" % row["success"],
        "level %.2f" % row["level_fraction"],
        "fit_error %.3f" % error,
        flush=True,
    )
