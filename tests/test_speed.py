"""Tests of the lean SAC update (issue #7) and of speed.py: each restructuring against the plain, CleanRL-style update.

    pytest tests/test_speed.py

Exact restructurings (frozen critics, the unchecked Normal, fused Adam, the batched critics speed.py measures) are held
to exact or float-tolerance equality with the plain computation; the temperature loss on the actor step's log-probs is
not exact by design, so the formula on the pre-step actor's detached log-probs is pinned.
"""

import copy
import importlib
import tempfile
import types

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import clas_sac
import envs
import sac_single
import speed
from benchmark import available_algorithms


def stub_env(obs_dim=49, act_dim=14):
    """dual-arm-lift's sizes, without the simulator."""
    return types.SimpleNamespace(
        observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
    )


def learner(fused=True, hidden_dim=64):
    return speed.make_learner(stub_env(), seed=0, fused=fused, hidden_dim=hidden_dim, buffer_size=1000)


def flags(settings):
    return {k: v for k, v in settings.items() if k != "fused"}


def parameters(L):
    modules = (L.actor, L.qf1, L.qf2, L.qf1_target, L.qf2_target)
    return [p.detach().clone() for m in modules for p in m.parameters()] + [L.log_alpha.detach().clone()]


class ScalarReads(TorchDispatchMode):
    """Counts reads of a tensor's value back to the host (`.item()`, `bool(t)`): a sync on a GPU."""

    def __init__(self):
        super().__init__()
        self.count, self.armed = 0, True

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._local_scalar_dense.default and self.armed:
            self.count += 1
        return func(*args, **(kwargs or {}))


def test_frozen_critics_change_nothing_but_the_critic_gradients_nobody_used():
    # the actor's gradients through frozen critics are the plain computation's: same parameters, bit for bit
    plain, frozen = learner(fused=False), learner(fused=False)
    for step in range(3):  # the last one, step 2, updates the actor
        torch.manual_seed(step)
        a = speed.sac_update(plain, step, **flags(speed.PLAIN))
        torch.manual_seed(step)
        b = speed.sac_update(frozen, step, **{**flags(speed.PLAIN), "freeze_critics": True})
        assert all(torch.equal(a[k], b[k]) for k in a), step
    assert all(torch.equal(x, y) for x, y in zip(parameters(plain), parameters(frozen)))
    # ... while the plain actor step added critic weight gradients, then thrown away by the next zero_grad
    assert not torch.equal(plain.qf1.fc2.weight.grad, frozen.qf1.fc2.weight.grad)
    assert all(p.requires_grad for p in list(frozen.qf1.parameters()) + list(frozen.qf2.parameters()))


def test_frozen_critics_compute_no_critic_weight_gradient_in_the_actor_step():
    L = learner()
    obs = L.rb.sample(32).observations
    L.qf1.requires_grad_(False)
    pi, log_pi, _ = L.actor.get_action(obs)
    (L.alpha * log_pi - L.qf1(obs, pi)).mean().backward()
    assert all(p.grad is None for p in L.qf1.parameters())
    assert all(p.grad is not None for p in L.actor.parameters())


def test_the_temperature_loss_is_the_formula_on_the_pre_step_actors_detached_log_probs():
    L = learner()
    before, rng = copy.deepcopy(L), torch.get_rng_state()
    out = speed.sac_update(L, 0, policy_frequency=1)  # one actor step, then one temperature step
    # replay the update's draws on the pre-step copy: the batch, the target's next actions, the actor's
    torch.set_rng_state(rng)
    data = before.rb.sample(256)
    before.actor.get_action(data.next_observations)
    _, log_pi, _ = before.actor.get_action(data.observations)
    assert torch.equal(out["alpha_log_pi"], log_pi.detach()) and not out["alpha_log_pi"].requires_grad
    expected = (-before.log_alpha.exp() * (log_pi.detach() + before.target_entropy)).mean()
    torch.testing.assert_close(out["alpha_loss"], expected.detach(), rtol=0, atol=0)
    # d(alpha_loss)/d(log_alpha) = -exp(log_alpha) * mean(log_pi + target_entropy)
    torch.testing.assert_close(L.log_alpha.grad, expected.detach().view(1))


def test_unchecked_normal_draws_and_scores_exactly_as_the_checked_one():
    actor = sac_single.Actor(stub_env(), 64)
    obs = torch.randn(32, 49)
    torch.manual_seed(3)
    checked = speed.validated_get_action(actor, obs)
    torch.manual_seed(3)
    unchecked = actor.get_action(obs)
    assert all(torch.equal(a, b) for a, b in zip(checked, unchecked))


def test_the_lean_update_reads_nothing_back_from_the_device_the_plain_one_does():
    counts = {}
    for name, settings in (("plain", speed.PLAIN), ("lean", speed.LEAN)):
        L = learner(settings["fused"])
        with ScalarReads() as reads:
            for step in range(2):
                speed.sac_update(L, step, **flags(settings))
        counts[name] = reads.count
    assert counts["lean"] == 0 and counts["plain"] > 0, counts  # the checked Normal's `if not valid.all()`


def test_fused_adam_matches_the_for_loop_adam_to_float_tolerance():
    loop, fused = learner(fused=False), learner(fused=True)
    for step in range(6):
        torch.manual_seed(step)
        a = speed.sac_update(loop, step, **flags(speed.LEAN))
        torch.manual_seed(step)
        b = speed.sac_update(fused, step, **flags(speed.LEAN))
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    for x, y in zip(parameters(loop), parameters(fused)):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-6)


def test_lean_and_plain_update_give_the_same_losses_on_the_same_batch():
    plain, lean = learner(fused=False), learner(fused=True)
    torch.manual_seed(0)
    a = speed.sac_update(plain, 0, policy_frequency=1, **flags(speed.PLAIN))
    torch.manual_seed(0)
    b = speed.sac_update(lean, 0, policy_frequency=1, **flags(speed.LEAN))
    assert torch.equal(a["qf_loss"], b["qf_loss"])  # the same batch, targets and critics
    torch.testing.assert_close(a["actor_loss"], b["actor_loss"], rtol=1e-5, atol=1e-6)  # after one (fused) Adam step


@pytest.mark.parametrize("batched", [speed.VmapCritics, speed.StackedCritics])
def test_batched_critics_give_the_two_critics_q_values_and_gradients(batched):
    L = learner()
    qf1, qf2 = L.qf1, L.qf2
    both = batched(qf1, qf2)
    data = L.rb.sample(64)
    target = torch.randn(64)
    separate = torch.stack([qf1(data.observations, data.actions), qf2(data.observations, data.actions)])
    q = both(data.observations, data.actions)
    torch.testing.assert_close(q, separate)
    speed.critic_loss(separate, target).backward()
    speed.critic_loss(q, target).backward()
    if batched is speed.VmapCritics:
        grads = {name: p.grad for name, p in both.params.items()}
        for name, p in qf1.named_parameters():
            torch.testing.assert_close(grads[name][0], p.grad)
            torch.testing.assert_close(grads[name][1], dict(qf2.named_parameters())[name].grad)
    else:
        for i, layer in enumerate(("fc1", "fc2", "fc3")):
            for k, qf in enumerate((qf1, qf2)):
                torch.testing.assert_close(both.weights[i].grad[k], getattr(qf, layer).weight.grad.t())
                torch.testing.assert_close(both.biases[i].grad[k, 0], getattr(qf, layer).bias.grad)


@pytest.mark.parametrize("algorithm", available_algorithms())
def test_every_script_runs_the_lean_update(tmp_path, algorithm, monkeypatch):
    """Six update steps (61..66, no logging step among them) of a tiny run, instrumented: frozen
    critics in the actor loss only, one actor pass per actor step, fused Adam, and no value read
    back from the device once the updates run."""
    module = importlib.import_module(algorithm)
    starts = "warmup_steps" if "warmup_steps" in module.Args.__dataclass_fields__ else "learning_starts"
    extra = {"model_hidden_dim": 32} if "model_hidden_dim" in module.Args.__dataclass_fields__ else {}
    args = module.Args(
        env="dual-arm-lift",
        seed=1,
        total_timesteps=66,
        batch_size=16,
        hidden_dim=32,
        buffer_size=1000,
        max_episode_steps=30,
        eval_frequency=0,
        runs_dir=str(tmp_path / "runs"),
        **{starts: 60},
        **extra,
    )
    reads, critic_calls, actor_passes, fused = ScalarReads(), [], [0], []

    forward = module.SoftQNetwork.forward

    def watched_forward(self, x, a):
        if torch.is_grad_enabled():
            trainable = [p.requires_grad for p in self.parameters()]
            critic_calls.append((a.requires_grad, all(trainable), any(trainable)))
            reads.armed = True  # from the first critic loss on, every read is in the update's hot path
        return forward(self, x, a)

    policy_class = getattr(module, "Policy", module.Actor)
    get_action = policy_class.get_action

    def counted_get_action(self, x, *rest, **kwargs):
        actor_passes[0] += x.shape[0] == args.batch_size  # the update's passes, not acting's batch of 1
        return get_action(self, x, *rest, **kwargs)

    adam = module.optim.Adam

    def recorded_adam(params, *rest, **kwargs):
        fused.append(kwargs.get("fused"))
        return adam(params, *rest, **kwargs)

    monkeypatch.setattr(module.SoftQNetwork, "forward", watched_forward)
    monkeypatch.setattr(policy_class, "get_action", counted_get_action)
    monkeypatch.setattr(module.optim, "Adam", recorded_adam)
    reads.armed = False
    with reads:
        module.main(args)

    assert fused and all(fused), fused
    assert reads.count == 0, f"{reads.count} reads from the device in the update steps"
    actor_loss_calls = [c for c in critic_calls if c[0]]
    critic_loss_calls = [c for c in critic_calls if not c[0]]
    assert actor_loss_calls and not any(any_trainable for _, _, any_trainable in actor_loss_calls)
    assert critic_loss_calls and all(all_trainable for _, all_trainable, _ in critic_loss_calls)
    # 6 update steps: 6 target passes, and at the 3 policy steps 2 actor steps of one pass each
    assert actor_passes[0] == 6 + 3 * 2


def test_the_algorithm_list_is_the_scripts_that_define_one_and_an_unknown_name_is_refused():
    assert sorted(speed.ALGORITHMS) == ["clas_sac", "laser_sac", "sac_fulldec", "sac_sharedq", "sac_single"]
    with pytest.raises(SystemExit, match=r"unknown --algorithms value 'sac'; valid: clas_sac, laser_sac, "):
        speed.defaults(speed.Args(algorithms=("sac_single", "sac")))
    with pytest.raises(SystemExit, match=r"unknown --train-task 'Pendulum-v1'; valid: dual-arm-peg-in-hole, "):
        speed.defaults(speed.Args(train_task="Pendulum-v1"))


def test_steps_per_second_is_the_median_blocks_rate_with_the_resets_untimed(monkeypatch):
    clock, costs = [0.0], iter([1.0, 3.0, 2.0])  # seconds per step in each block
    cost = [0.0]

    def reset():
        clock[0] += 100.0  # never timed
        cost[0] = next(costs)

    def step():
        clock[0] += cost[0]

    monkeypatch.setattr(speed.time, "perf_counter", lambda: clock[0])
    assert speed.steps_per_second(step, reset, steps=4, blocks=3) == 0.5  # rates 1, 1/3, 1/2 steps/s


@pytest.mark.parametrize("observability", ["partial", "full"])
def test_clas_latent_layout_keeps_its_index_tensors_on_the_device(observability):
    # a host index into a device tensor is copied to the device at every call: a sync on a GPU
    agents = (envs.Agent("A", slice(0, 5), slice(0, 3)), envs.Agent("B", slice(5, 10), slice(3, 5)))
    layout = envs.Layout(agents, slice(10, 14))
    latent = clas_sac.LatentLayout(layout, observability, device="meta")
    indices = latent.policy_obs + latent.decoder_obs + latent.decoder_latent + [latent.shared_latent]
    assert all(index.device.type == "meta" for index in indices)


def test_train_table_times_each_script_at_one_and_two_envs_and_the_benchmark_schedule():
    args = speed.defaults(
        speed.Args(tables=("train",), algorithms=("sac_single",), num_envs=(1, 2), train_steps=100, learning_starts=100)
    )
    table = speed.train_table(args)
    header, _, row = table.splitlines()[-3:]
    assert header.startswith(
        "| script | steps/s, 1 env | steps/s, 2 envs | 2 vs 1 | steps/s, benchmark schedule | benchmark vs 1 env |"
    )
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[0] == "`sac_single.py`"
    assert float(cells[1]) > 0 and float(cells[2]) > 0 and float(cells[4]) > 0
    # the ratios are of the unrounded rates
    assert cells[3].endswith("x") and abs(float(cells[3][:-1]) - float(cells[2]) / float(cells[1])) < 0.02
    assert cells[5].endswith("x") and abs(float(cells[5][:-1]) - float(cells[4]) / float(cells[1])) < 0.02
    assert 0 < float(cells[7]) < float(cells[6])  # the update: part of the step
    # sac_single at dual-arm-lift's sizes, batch 256: 0.66 GFLOP per update step (counted in issue #11)
    assert 0.5 < float(cells[8]) < 0.8 and float(cells[9]) > 0


def test_flop_count_of_an_update_step_grows_with_the_batch():
    args = speed.defaults(speed.Args())
    with tempfile.TemporaryDirectory() as runs_dir:
        one = speed.flops_per_update_step("sac_single", args, runs_dir, starts=100, steps=20)
    # sac_single.py's update at batch 256 (obs 49, action 14, 256x256): critic step (forward both critics on the batch
    # and on next states, backward), actor step (forward + backward through both critics): counted, not modelled
    hidden, obs, act, batch = 256, 49, 14, 256
    mlp = lambda n_in, n_out: 2 * (n_in * hidden + hidden * hidden + hidden * n_out)  # noqa: E731  FLOP per sample, forward
    critic, actor = mlp(obs + act, 1), mlp(obs, 2 * act)
    # forward: actor twice (next state, actor step), target critics twice, critics 2 + 2; backward ~2x forward
    # of what is trained: critics (critic step), actor and the critics' input gradient (actor step)
    lower = batch * (2 * actor + 6 * critic)
    assert lower < one < 4 * lower
